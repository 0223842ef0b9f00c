"""onnxruntime's per-operator profile (``SessionOptions.enable_profiling``), read and summed up.

The profile is a Chrome-trace JSON list; each executed node is one ``"cat": "Node"`` event named
``<node>_kernel_time`` with its duration (microseconds), its op type, the shapes of its inputs
and outputs and the bytes of its initializer inputs (``parameter_size``). From those shapes
``flops.node_flops`` prices every node, so the summary says, per operator, how long it took
and how close it came to the machine's GEMM rate.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from ..core.errors import StlstmError
from .flops import node_flops

_KERNEL_SUFFIX = "_kernel_time"


class ProfileError(StlstmError, ValueError):
    """A file that is not an onnxruntime profile."""


@dataclass(frozen=True)
class NodeEvent:
    """One execution of one node."""

    name: str
    op_type: str
    dur_us: int
    input_shapes: tuple[tuple[int, ...] | None, ...]
    output_shapes: tuple[tuple[int, ...] | None, ...]
    parameter_bytes: int
    flops: int
    category: str  # "mac" | "elementwise" | "none" (see flops.node_flops)
    tensor_bytes: int  # bytes of every input and output tensor the profile lists (read + written)

    @property
    def flops_known(self) -> bool:
        """False for a Conv/Gemm-like node whose weight shape the profile omits (prepacked)."""
        return not (self.category == "mac" and self.flops == 0)


@dataclass(frozen=True)
class OpSummary:
    """One node (or one op type) over all profiled runs: mean time per run and its FLOP rate."""

    name: str
    op_type: str
    category: str
    calls_per_run: float
    mean_us_per_run: float
    share: float  # of the summed node time
    flops_per_run: int | None  # None: a prepacked weight hides the shape
    gflops: float | None  # achieved FLOP rate while this node ran
    gb_s: float  # tensor bytes read + written per second while it ran (vs the copy bandwidth)

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


_DTYPE_BYTES = {
    "float": 4,
    "uint8": 1,
    "int8": 1,
    "int32": 4,
    "int64": 8,
    "float16": 2,
    "double": 8,
    "bool": 1,
    "int16": 2,
    "uint16": 2,
}


def _tensor_bytes(entries: object) -> int:
    total = 0
    for entry in entries if isinstance(entries, list) else []:
        if isinstance(entry, dict) and entry:
            dtype, dims = next(iter(entry.items()))
            if isinstance(dims, list):
                count = 1
                for d in dims:
                    count *= int(d)
                total += count * _DTYPE_BYTES.get(str(dtype), 4)
    return total


def _shapes(entries: object) -> tuple[tuple[int, ...] | None, ...]:
    out: list[tuple[int, ...] | None] = []
    for entry in entries if isinstance(entries, list) else []:
        if isinstance(entry, dict) and entry:
            dims = next(iter(entry.values()))
            out.append(tuple(int(d) for d in dims) if isinstance(dims, list) else None)
        else:
            out.append(None)
    return tuple(out)


@dataclass(frozen=True)
class Profile:
    """A profile file's node events and its number of ``model_run`` events."""

    path: str
    nodes: list[NodeEvent]
    runs: int


def read_profile(path: str | Path) -> Profile:
    """The node events and run count of a profile file; raises ProfileError if it is not one."""
    path = Path(path)
    try:
        events = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ProfileError(f"{path}: not an onnxruntime profile ({e})") from None
    if not isinstance(events, list):
        raise ProfileError(f"{path}: not an onnxruntime profile (expected a JSON list)")
    return Profile(str(path), parse_events(events), model_runs(events))


def parse_events(events: list) -> list[NodeEvent]:
    """Node events of an already-parsed profile."""
    nodes: list[NodeEvent] = []
    for ev in events:
        if not isinstance(ev, dict) or ev.get("cat") != "Node":
            continue
        name = str(ev.get("name", ""))
        if not name.endswith(_KERNEL_SUFFIX):
            continue
        args = ev.get("args", {}) or {}
        op = str(args.get("op_name", "?"))
        ins = _shapes(args.get("input_type_shape"))
        outs = _shapes(args.get("output_type_shape"))
        flops, category = node_flops(op, ins, outs)
        nodes.append(
            NodeEvent(
                name=name[: -len(_KERNEL_SUFFIX)],
                op_type=op,
                dur_us=int(ev.get("dur", 0)),
                input_shapes=ins,
                output_shapes=outs,
                parameter_bytes=int(args.get("parameter_size", 0) or 0),
                flops=flops,
                category=category,
                tensor_bytes=_tensor_bytes(args.get("input_type_shape"))
                + _tensor_bytes(args.get("output_type_shape")),
            )
        )
    return nodes


def model_runs(events: list) -> int:
    """Number of ``model_run`` events in a parsed profile."""
    return sum(1 for ev in events if isinstance(ev, dict) and ev.get("name") == "model_run")


def summarize(nodes: list[NodeEvent], runs: int, by: str = "op_type") -> list[OpSummary]:
    """Costliest first, grouped ``by`` "op_type" or "name"; times are mean microseconds per run."""
    if by not in ("op_type", "name"):
        raise ValueError(f"by must be 'op_type' or 'name', found {by!r}")
    runs = max(runs, 1)
    groups: dict[str, list[NodeEvent]] = {}
    for n in nodes:
        groups.setdefault(getattr(n, by), []).append(n)
    total_us = sum(n.dur_us for n in nodes) or 1
    out = []
    for key, evs in groups.items():
        dur = sum(e.dur_us for e in evs)
        known = all(e.flops_known for e in evs)
        flops = sum(e.flops for e in evs)
        out.append(
            OpSummary(
                name=key,
                op_type=evs[0].op_type if by == "name" else key,
                category=evs[0].category,
                calls_per_run=len(evs) / runs,
                mean_us_per_run=dur / runs,
                share=dur / total_us,
                flops_per_run=flops // runs if known else None,
                gflops=(flops / (dur * 1e-6) / 1e9 if dur else 0.0) if known else None,
                gb_s=sum(e.tensor_bytes for e in evs) / (dur * 1e-6) / 1e9 if dur else 0.0,
            )
        )
    return sorted(out, key=lambda s: -s.mean_us_per_run)


def time_by_category(nodes: list[NodeEvent], runs: int) -> dict[str, float]:
    """Mean microseconds per run spent in "mac", "elementwise" and "none" (data movement) nodes."""
    runs = max(runs, 1)
    out = {"mac": 0.0, "elementwise": 0.0, "none": 0.0}
    for n in nodes:
        out[n.category] = out.get(n.category, 0.0) + n.dur_us / runs
    return out
