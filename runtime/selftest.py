"""The start-up numeric self-test: the model reproduces its exporter's reference outputs here.

The contract carries a seed, a clip count, the fp32 graph's outputs on those clips and a
tolerance (``selftest_*``; written by ``stlstm-export`` or ``tools/stamp_selftest.py``). On load,
``check_model`` regenerates the clips (``reference_clips``: integer arithmetic on uint32, the same
bytes on every machine), runs them through the graphs the loop will run (the streaming split
frame by frame, or the unrolled graph), and refuses the model in one line (``SelfTestError``)
naming the deviation and the CPU's instruction sets when any output is further than the
tolerance from the reference. It also refuses, before running anything, an INT8 model with
8-bit weights on a CPU whose u8 x s8 kernels saturate (``runtime/core/cpu.py``).

``stlstm-run``, ``stlstm-replay`` and ``stlstm-bench`` call ``check_model`` once after loading;
the result (``SelfTest.metadata``) goes into the MCAP metadata and the bench report.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from .core.contract import ModelContract
from .core.cpu import CpuInfo, read_cpu
from .core.errors import StlstmError
from .model_file import LoadedModel
from .runner import StreamingRunner

METADATA_SELFTEST = "stlstm.selftest"  # the MCAP metadata record's name
FP32_TOL_DEG = 1e-3  # an fp32 graph on another CPU: float rounding only


class SelfTestError(StlstmError, RuntimeError):
    """The model does not reproduce its reference outputs on this CPU (or cannot run exactly)."""

    exit_status = 1


@dataclass(frozen=True)
class SelfTest:
    """What the self-test found: the largest deviation (deg) over the clips, on this CPU."""

    clips: int
    max_dev_deg: float
    tol_deg: float
    cpu: CpuInfo

    def metadata(self) -> dict[str, str]:
        out = {
            "clips": str(self.clips),
            "max_dev_deg": f"{self.max_dev_deg:.6g}",
            "tol_deg": f"{self.tol_deg:.6g}",
        }
        out.update({f"cpu.{k}": v for k, v in self.cpu.to_metadata().items()})
        return out

    def line(self) -> str:
        if not self.clips:
            return f"self-test: none in the model's contract; CPU {self.cpu.describe()}"
        return (
            f"self-test: {self.clips} reference clips, largest deviation "
            f"{self.max_dev_deg:.3g} deg (tolerance {self.tol_deg:.3g}); "
            f"CPU {self.cpu.describe()}"
        )


def reference_clips(seed: int, n: int, clip_len: int, height_px: int, width_px: int) -> np.ndarray:
    """(n, clip_len, H, W, 3) uint8: a vertical gradient (sky to road) plus hashed noise that
    moves between frames; only uint32 arithmetic, so every machine makes the same bytes."""
    shape = (n, clip_len, height_px, width_px, 3)
    idx = np.arange(int(np.prod(shape)), dtype=np.uint64).reshape(shape)
    x = ((idx + np.uint64(seed) * np.uint64(0x9E3779B1)) & np.uint64(0xFFFFFFFF)).astype(np.uint32)
    with np.errstate(over="ignore"):
        x = x * np.uint32(2654435761)
        x ^= x >> np.uint32(15)
        x = x * np.uint32(2246822519)
        x ^= x >> np.uint32(13)
    noise = (x >> np.uint32(24)).astype(np.uint16)
    rows = np.arange(height_px, dtype=np.uint16) * 255 // max(height_px - 1, 1)
    gradient = np.broadcast_to(rows[None, None, :, None, None], shape)
    return ((gradient + noise) // 2).astype(np.uint8)


def reference_outputs(contract: ModelContract) -> np.ndarray:
    """The contract's reference outputs (deg); refuses a malformed list in one line."""
    try:
        ref = np.array([float(v) for v in contract.selftest_ref_deg.split(",") if v.strip()])
    except ValueError:
        raise SelfTestError(
            f"contract stlstm.selftest_ref_deg is not a list of numbers: "
            f"{contract.selftest_ref_deg[:40]!r}"
        ) from None
    if len(ref) != contract.selftest_clips or not np.all(np.isfinite(ref)):
        raise SelfTestError(
            f"contract stlstm.selftest_ref_deg has {len(ref)} values, "
            f"stlstm.selftest_clips says {contract.selftest_clips}"
        )
    return ref


def run_clips(model: LoadedModel, clips: np.ndarray) -> np.ndarray:
    """The model's outputs on ``clips`` through the graphs the loop runs."""
    c = model.contract
    out = np.empty(len(clips))
    if model.streaming:
        runner = StreamingRunner(model)
        try:
            for i, clip in enumerate(clips):
                runner.reset()
                for frame in clip[:-1]:
                    runner.advance(frame)
                out[i] = runner.steer(clip[-1]).angle_deg
        finally:
            runner.close()
        return out
    session = model.unrolled.live_session()
    for i, clip in enumerate(clips):
        out[i] = float(session.run([c.output_name], {c.input_name: clip[None]})[0].reshape(-1)[0])
    return out


def check_int8_kernels(contract: ModelContract, cpu: CpuInfo, source: str) -> None:
    """Refuse an INT8 model with 8-bit weights where the u8 x s8 kernels saturate."""
    if not contract.quantization.startswith("int8") or cpu.u8s8_exact:
        return
    if contract.int8_weight_bits in (0, 8):
        raise SelfTestError(
            f"{source}: INT8 with 8-bit weights is exact only on CPUs that add u8xs8 products "
            f"in int32 (VNNI, AMX, ARM dot product); this CPU: {cpu.describe()}; use a 7-bit "
            f"export (stlstm-export --int8-weight-bits 7) or the fp32 model"
        )


def check_model(model: LoadedModel, cpu: CpuInfo | None = None) -> SelfTest:
    """The self-test on ``model`` (loaded with the sessions the loop will use); raises
    SelfTestError in one line when it fails."""
    cpu = cpu or read_cpu()
    c, source = model.contract, str(model.unrolled.path)
    check_int8_kernels(c, cpu, source)
    if c.selftest_clips <= 0:
        return SelfTest(0, float("nan"), float("nan"), cpu)
    ref = reference_outputs(c)
    clips = reference_clips(
        c.selftest_seed, c.selftest_clips, c.clip_len, c.input_height_px, c.input_width_px
    )
    got = run_clips(model, clips)
    dev = float(np.max(np.abs(got - ref))) if np.all(np.isfinite(got)) else float("inf")
    result = SelfTest(len(ref), dev, c.selftest_tol_deg, cpu)
    if not dev <= c.selftest_tol_deg:
        raise SelfTestError(
            f"{source}: self-test failed: output deviates {dev:.3g} deg from the exporter's "
            f"reference (tolerance {c.selftest_tol_deg:.3g} deg, {len(ref)} clips) on this CPU: "
            f"{cpu.describe()}"
        )
    return result


def self_tested(model: LoadedModel, note: Callable[[str], None] | None = None) -> LoadedModel:
    """``model`` with its self-test result (``LoadedModel.selftest``, which its MCAP metadata
    record carries); raises SelfTestError (exit status 1) when the test fails. What the
    commands call once after ``load_model``; ``note`` gets the one-line summary (none for a
    model without references)."""
    result = check_model(model)
    if note is not None and result.clips:  # a model without references: its metadata says so
        note(result.line())
    return replace(model, selftest=result.metadata())


def main(argv: list[str] | None = None) -> int:
    """``python -m stlstm.runtime.selftest MODEL.onnx ...``: each model's self-test line here
    (the streaming split where it has one; ``--unrolled`` for the unrolled graph); exit 1 when
    one fails."""
    import sys

    from .core.config import SessionConfig
    from .core.errors import exit_with
    from .model_file import load_model

    args = sys.argv[1:] if argv is None else argv
    stream = "--unrolled" not in args
    rc = 0
    for path in (a for a in args if a != "--unrolled"):
        try:
            result = check_model(load_model(path, SessionConfig(), stream=stream))
            print(f"{path}: {result.line()}")
        except StlstmError as exc:
            rc = max(rc, exit_with("stlstm-selftest", exc, sys.stdout))
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
