"""``stlstm-models``: size and cost of every model preset (parameters, MACs, fp32 weight MB).

Multiply-accumulates are counted with forward hooks on every Conv2d, Conv3d and Linear during one
forward pass at batch 1 on the ``meta`` device (shapes only: no memory, no arithmetic), so the
count follows the code rather than a formula that could drift from it. Element-wise work (the
gates' sigmoids and Hadamard products, BatchNorm, activations) is not counted: it is a few per
cent of the convolutions'.

For the ST-LSTM the streaming split (docs/design.md, "Streaming") is costed too, from the same
per-call counts: the *head* (critical path, per frame) is one ConvLSTM step with state on each
layer plus the Conv3D and dense head; the *tail* (after the command) is one zero-state step
(input convolutions only) plus one step with state on each layer.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass

import torch
from torch import nn

from ..runtime.core.cliargs import (
    OneLineParser,
    OutputPathError,
    add_version,
    check_writable_file,
    entry_point,
)
from ..runtime.core.errors import StlstmError, exit_with
from .registry import (
    PRESETS,
    build_model,
    model_config,
    model_spec,
)
from .stlstm import STLSTM

BYTES_PER_FP32 = 4


@dataclass(frozen=True)
class ModelCost:
    """Size and arithmetic of one (model, preset); MACs at batch 1."""

    model: str
    preset: str
    height_px: int
    width_px: int
    clip_len: int
    params: int
    weights_fp32_mb: float  # parameters x 4 bytes, in 10^6 bytes
    macs_per_clip: int  # one unrolled inference
    stream_head_macs: int  # streaming split, critical path per frame (= macs_per_clip if none)
    stream_tail_macs: int  # streaming split, after the command, per frame (0 if none)


def _layer_macs(module: nn.Module, out: torch.Tensor) -> int:
    """MACs of one call at batch 1: output elements x (inputs per output element)."""
    per_sample_out = out[0].numel()
    if isinstance(module, (nn.Conv2d, nn.Conv3d)):
        k = 1
        for s in module.kernel_size:
            k *= s
        return per_sample_out * (module.in_channels // module.groups) * k
    if isinstance(module, nn.Linear):
        return per_sample_out * module.in_features
    raise TypeError(type(module).__name__)


def count_macs(net: nn.Module, clip: torch.Tensor) -> dict[str, list[int]]:
    """{module name: MACs of each call} during ``net(clip)``; ``clip`` must have batch 1."""
    calls: dict[str, list[int]] = {}
    handles = []
    for name, module in net.named_modules():
        if isinstance(module, (nn.Conv2d, nn.Conv3d, nn.Linear)):

            def hook(mod: nn.Module, _inp: object, out: torch.Tensor, name: str = name) -> None:
                calls.setdefault(name, []).append(_layer_macs(mod, out))

            handles.append(module.register_forward_hook(hook))
    try:
        with torch.no_grad():
            net(clip)
    finally:
        for h in handles:
            h.remove()
    return calls


def _stream_costs(net: STLSTM, calls: dict[str, list[int]]) -> tuple[int, int]:
    """(head, tail) MACs per frame of the ST-LSTM's streaming split."""
    head = tail = 0
    for name, per_call in calls.items():
        one = per_call[0]
        if name.endswith("conv_x"):  # input convolutions: one per step, three steps per frame
            head += one
            tail += 2 * one
        elif name.endswith("conv_h"):  # recurrent: the steps with state (2 per frame)
            head += one
            tail += one
        else:  # Conv3D and dense head: critical path only
            head += sum(per_call)
    return head, tail


def model_cost(model: str, preset: str) -> ModelCost:
    """Cost of one (model, preset); raises UnknownModelError."""
    spec = model_spec(model, preset)
    with torch.device("meta"):
        net = build_model(model, preset)
    net = net.to("meta").eval()
    clip = torch.zeros(
        (1, spec.clip_len, spec.height_px, spec.width_px, 3), dtype=torch.uint8, device="meta"
    )
    calls = count_macs(net, clip)
    per_clip = sum(sum(v) for v in calls.values())
    if isinstance(net, STLSTM):
        head, tail = _stream_costs(net, calls)
    else:
        head, tail = per_clip, 0
    params = sum(p.numel() for p in net.parameters())
    return ModelCost(
        model=model,
        preset=spec.preset,
        height_px=spec.height_px,
        width_px=spec.width_px,
        clip_len=spec.clip_len,
        params=params,
        weights_fp32_mb=params * BYTES_PER_FP32 / 1e6,
        macs_per_clip=per_clip,
        stream_head_macs=head,
        stream_tail_macs=tail,
    )


def all_costs(models: list[str] | None = None) -> list[ModelCost]:
    """Costs of every preset of ``models`` (default: all). Raises UnknownModelError."""
    names = models or list(PRESETS)
    for m in names:
        model_config(m)  # UnknownModelError naming the accepted models
    return [model_cost(m, p) for m in names for p in PRESETS[m]]


def _millions(n: int) -> str:
    return f"{n / 1e6:,.2f} M"


def markdown_table(costs: list[ModelCost]) -> str:
    head = (
        "| model | preset | input (H×W×T) | parameters | fp32 weights | MACs / clip "
        "| stream head MACs / frame | stream tail MACs / frame |\n"
        "|---|---|---|---:|---:|---:|---:|---:|"
    )
    rows = [head]
    for c in costs:
        stream = (
            (_millions(c.stream_head_macs), _millions(c.stream_tail_macs))
            if c.stream_tail_macs
            else ("–", "–")
        )
        rows.append(
            f"| {c.model} | {c.preset} | {c.height_px}×{c.width_px}×{c.clip_len} "
            f"| {c.params:,} | {c.weights_fp32_mb:,.1f} MB | {_millions(c.macs_per_clip)} "
            f"| {stream[0]} | {stream[1]} |"
        )
    return "\n".join(rows)


@entry_point("stlstm-models")
def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(
        prog="stlstm-models",
        description="Parameters, MACs per clip (and per frame of the streaming split) and fp32 "
        "weight size of every model preset.",
    )
    add_version(parser)
    parser.add_argument("--model", action="append", help="only this model (repeatable)")
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # a bad flag (one line said) or --help
        return int(exc.code or 0)
    try:
        if args.json:
            check_writable_file(args.json, "--json file")
        costs = all_costs(args.model)
    except StlstmError as e:
        return exit_with("stlstm-models", e)
    print(markdown_table(costs))
    print(
        "\nMACs: Conv2d/Conv3d/Linear multiply-accumulates at batch 1 (element-wise ops excluded). "
        "Streaming split: head = critical path per frame, tail = work after the command."
    )
    if args.json:
        try:
            with open(args.json, "w") as f:
                json.dump([asdict(c) for c in costs], f, indent=2)
        except OSError as e:  # the disk filled up while writing it
            return exit_with("stlstm-models", OutputPathError(f"{args.json}: {e.strerror or e}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
