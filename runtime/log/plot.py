"""Pictures of a run log and of its replay, as PNG (matplotlib's Agg canvas, headless).

``stlstm-log plot RUN.mcap [-o FILE.png]`` (:func:`plot_run`) draws, on one time axis (seconds
of log time since the run's first command):

1. steering: the model's raw output (``/model/output``), the command the envelope gave
   (``/control/command``'s ``angle_deg``, with its clamp as dashed lines) and the angle decoded
   off the bus (``/can/STEERING_CMD``'s ``STEER_ANGLE_CMD``), inactive commands marked;
2. latency per frame (``/timing``: capture to command sent, and inference), in ms;
3. the envelope state (``/status``) as a step line with its names;
4. the fault timeline: one row per fault bit (``envelope.Fault``), a mark at every command
   that had it.

``stlstm-replay --plot FILE.png`` (:func:`plot_replay`) draws the live and the replayed model
output and command, and their difference.

matplotlib belongs to the training side (the ``train`` extra): an edge install has none, and
:func:`figure` then raises :class:`PlotError`, one line saying so. It is imported only here,
inside the functions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..core.dbc_names import ANGLE_SIGNAL, COMMAND_MESSAGE
from ..core.errors import StlstmError
from ..envelope import Fault, State
from .reader import LogReader

if TYPE_CHECKING:
    from matplotlib.figure import Figure

TOPICS = ("/model/output", "/control/command", "/can/STEERING_CMD", "/timing", "/status")
MISSING = (
    "matplotlib is not installed (it comes with the train extra: pip install "
    "'stlstm[train]' or pip install matplotlib): no plot"
)


class PlotError(StlstmError, RuntimeError):
    """A picture that cannot be made (no matplotlib, nothing to draw, an unwritable file)."""


def figure(
    rows: int, height_in: float, ratios: Sequence[float] | None = None
) -> tuple[Figure, Any]:
    """A headless figure with ``rows`` stacked axes sharing x (raises PlotError without
    matplotlib)."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise PlotError(MISSING) from None
    fig = Figure(figsize=(10, height_in), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(
        rows,
        1,
        sharex=True,
        squeeze=False,
        gridspec_kw={"height_ratios": list(ratios)} if ratios else None,
    )
    return fig, axes[:, 0]


def save(fig: Figure, path: str | Path) -> Path:
    out = Path(path)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.tight_layout()
        fig.savefig(out, format="png")
    except OSError as exc:
        raise PlotError(f"{out}: cannot write the picture: {exc.strerror or exc}") from None
    return out


@dataclass
class RunSeries:
    """What :func:`plot_run` draws, read from one log (times in s since the first command)."""

    output_t: list[float]
    output_deg: list[float]
    command_t: list[float]
    command_deg: list[float]
    command_active: list[bool]
    bus_t: list[float]
    bus_deg: list[float]
    latency_t: list[float]
    latency_ms: list[float]
    infer_ms: list[float]
    state_t: list[float]
    state: list[int]
    fault_t: list[float]
    faults: list[int]
    clamp_deg: float = math.nan


def read_series(path: str | Path) -> RunSeries:
    """The plotted series of a run log (streamed; the images are never decoded)."""
    s = RunSeries(*([] for _ in range(14)))  # type: ignore[arg-type]
    t0: int | None = None
    with LogReader(path, topics=TOPICS) as reader:
        for m in reader:
            if t0 is None:
                t0 = m.log_time_ns
            t, v = (m.log_time_ns - t0) / 1e9, m.value
            if m.topic == "/model/output" and v["steering_deg"] is not None:
                s.output_t.append(t)
                s.output_deg.append(v["steering_deg"])
            elif m.topic == "/control/command":
                s.command_t.append(t)
                s.command_deg.append(math.nan if v["angle_deg"] is None else v["angle_deg"])
                s.command_active.append(bool(v["active"]))
                s.fault_t.append(t)
                s.faults.append(int(v["faults"]) | int(v["tick_faults"]))
                if v["clamp_max_deg"] is not None:
                    s.clamp_deg = v["clamp_max_deg"]
            elif m.topic == f"/can/{COMMAND_MESSAGE}":
                s.bus_t.append(t)
                s.bus_deg.append(v[ANGLE_SIGNAL])
            elif m.topic == "/timing" and v["latency_ms"] is not None:
                s.latency_t.append(t)
                s.latency_ms.append(v["latency_ms"])
                infer = v.get("infer_ms")
                s.infer_ms.append(infer if infer is not None else v["infer_ns"] / 1e6)
            elif m.topic == "/status":
                s.state_t.append(t)
                s.state.append(int(v["state"]))
    return s


def plot_run(path: str | Path, out: str | Path | None = None) -> tuple[Path, RunSeries]:
    """Draw a run log (see the module doc) into ``out`` (default: ``<log>.png``)."""
    series = read_series(path)
    if not series.command_t:
        raise PlotError(f"{path}: no /control/command messages: nothing to draw")
    out = Path(out) if out is not None else Path(path).with_suffix(".png")
    fig, (steer, latency, state, faults) = figure(4, 9.0, (3, 1.6, 1.1, 1.8))
    fig.suptitle(
        f"{Path(path).name}: {len(series.command_t)} commands, {series.command_t[-1]:.1f} s",
        fontsize=11,
    )
    _steering(steer, series)
    latency.plot(
        series.latency_t,
        series.latency_ms,
        ".",
        ms=2.5,
        color="tab:purple",
        label="capture to command sent",
    )
    latency.plot(
        series.latency_t, series.infer_ms, ".", ms=2.0, color="tab:gray", label="inference"
    )
    latency.set_ylabel("latency (ms)")
    latency.set_ylim(bottom=0)
    latency.legend(loc="upper right", fontsize=8)
    state.step(series.state_t, series.state, where="post", color="tab:green")
    state.set_yticks([s.value for s in State], [s.name for s in State], fontsize=7)
    state.set_ylim(-0.5, max(State).value + 0.5)
    state.set_ylabel("state")
    _fault_rows(faults, series)
    faults.set_xlabel("log time since the first command (s)")
    for ax in (steer, latency, state, faults):
        ax.grid(True, alpha=0.3)
    return save(fig, out), series


def _steering(ax: Any, s: RunSeries) -> None:
    ax.plot(s.output_t, s.output_deg, ".", ms=3, color="tab:blue", label="model output")
    ax.step(
        s.command_t,
        s.command_deg,
        where="post",
        color="tab:orange",
        lw=1.2,
        label="envelope command",
    )
    ax.plot(
        s.bus_t,
        s.bus_deg,
        "-",
        lw=0.8,
        color="black",
        alpha=0.7,
        label="bus (STEER_ANGLE_CMD decoded)",
    )
    off = [t for t, a in zip(s.command_t, s.command_active, strict=False) if not a]
    if off:
        lo = ax.get_ylim()[0]
        ax.plot(off, [lo] * len(off), "|", color="tab:red", ms=6, label="inactive command")
    if math.isfinite(s.clamp_deg) and s.output_deg:
        span = max(abs(v) for v in [*s.output_deg, 1.0])
        if s.clamp_deg <= 3 * span:  # a clamp far outside the data would flatten the plot
            for y in (-s.clamp_deg, s.clamp_deg):
                ax.axhline(y, ls="--", lw=0.8, color="tab:orange", alpha=0.6)
    ax.set_ylabel("steering (deg)")
    ax.legend(loc="upper right", fontsize=8, ncol=2)


def _fault_rows(ax: Any, s: RunSeries) -> None:
    bits = [f for f in Fault if f.value and f.name]
    seen = [f for f in bits if any(x & f.value for x in s.faults)]
    rows = seen or bits[:1]
    for row, flag in enumerate(rows):
        ts = [t for t, x in zip(s.fault_t, s.faults, strict=False) if x & flag.value]
        ax.plot(ts, [row] * len(ts), "|", ms=7, color="tab:red")
    ax.set_yticks(range(len(rows)), [f.name or "" for f in rows], fontsize=7)
    ax.set_ylim(-0.7, len(rows) - 0.3)
    ax.set_ylabel("faults")
    if not seen:
        ax.text(0.5, 0.5, "no faults", transform=ax.transAxes, ha="center", va="center")


def plot_replay(
    out: str | Path,
    trace: Sequence[tuple[int, float, float]],
    outputs: Sequence[tuple[int, float, float]],
    title: str,
) -> Path:
    """Live against replayed: the model output per frame and the command per step, and their
    differences (``trace``: (seq, live command, replayed command); ``outputs``: (the seq of
    the frame's command, live output, replayed output); NaN where one has none)."""
    if not trace:
        raise PlotError(f"{title}: no commands were replayed: nothing to draw")
    fig, (values, diff) = figure(2, 6.0, (2, 1.2))
    fig.suptitle(title, fontsize=11)
    seq = [r[0] for r in trace]
    frames = [r[0] for r in outputs]
    values.plot(
        frames, [r[1] for r in outputs], ".", ms=4, color="tab:blue", label="model output, live"
    )
    values.plot(
        frames, [r[2] for r in outputs], "x", ms=3, color="tab:cyan", label="model output, replayed"
    )
    values.step(seq, [r[1] for r in trace], where="post", color="tab:orange", label="command, live")
    values.step(
        seq,
        [r[2] for r in trace],
        where="post",
        ls="--",
        color="black",
        lw=0.9,
        label="command, replayed",
    )
    values.set_ylabel("steering (deg)")
    values.legend(loc="upper right", fontsize=8, ncol=2)
    diff.plot(
        seq,
        [_abs_diff(r[1], r[2]) for r in trace],
        ".",
        ms=3,
        color="tab:orange",
        label="|command difference|",
    )
    diff.plot(
        frames,
        [_abs_diff(r[1], r[2]) for r in outputs],
        ".",
        ms=3,
        color="tab:blue",
        label="|output difference|",
    )
    diff.set_ylabel("|live - replay| (deg)")
    diff.set_xlabel("step (command seq)")
    diff.legend(loc="upper right", fontsize=8)
    for ax in (values, diff):
        ax.grid(True, alpha=0.3)
    return save(fig, out)


def _abs_diff(a: float, b: float) -> float:
    if math.isnan(a) and math.isnan(b):
        return 0.0
    return abs(a - b)
