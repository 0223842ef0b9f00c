"""``stlstm-replay LOG.mcap [--model M]``: the model and the control step again over a run's log.

Replay streams the log (``log_reader.LogReader``: one chunk in memory at a time, so an
hours-long log replays in bounded memory) and drives **the loop's own steps** with it: the
logged **lossless** model-input frames (``/model/input``) through a fresh
:class:`~stlstm.runtime.perception.Perception` (the same window, runner and reset policy as the
run: frame gaps, and the inference failures the run logged, applied where it met them), and
every logged command's tick (why it was due, its bus time, its frame's capture time, the
faults perception or the deadline gave) through a fresh
:class:`~stlstm.runtime.control.Controller` configured as in the run. It then compares, in
order:

- the raw model outputs with ``/model/output`` (and their validity), and the faults perception
  gives with the logged ones,
- the commands (angle, active, state) and what the envelope was given with
  ``/control/command``,
- the steering frames on ``/can/tx``: checksum, counter continuity, and decoded angle / active
  against the recomputed commands (the DBC's 0.01 deg scale allowed for), decoded with the DBC
  the run used (its logged ``can.dbc_path``; ``--dbc`` to give another).

Replay starts from the model input, so it checks the model, the runner and the control step;
preprocessing (one shared function, ``stlstm.runtime.core.preprocess``) is not re-run, since the
source frame is only logged as JPEG (lossy, for people).

A log that ends early (a killed run, a full disk) is replayed as far as it goes and said to be
truncated; one that misses steps (the writer dropped them, or a rotated file that starts
mid-run) resumes from the controller state logged with each command, the first window's
outputs after the gap not compared. A damaged chunk is one line (exit 1).

It prints the largest differences and exits 3 when one exceeds ``--tol-deg`` (or anything
else mismatches), 0 when all match, 1 on bad input (a log or model missing or refused), 2 on
a usage error; several logs: 1 when one could not be replayed, else 3 when one differs. The
model defaults to the one the log names (``stlstm.model`` metadata); a different file (sha256)
is reported.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from .can_tx import COUNTER_MODULO, ChecksumError, LateNews, SteeringDbc
from .control import TICK_FRAME, Controller, Decision, Tick
from .core.angle import AngleError, bus_conversion_for_signal
from .core.cliargs import (
    EXIT_CHECK_FAILED,
    EXIT_FAILURE,
    EXIT_USAGE,
    OneLineParser,
    add_session_args,
    add_version,
    entry_point,
    fail,
    ranged,
    session_config_from_args,
)
from .core.config import (
    DEFAULT_DBC_PATH,
    LoopConfig,
    Range,
    from_flat,
)
from .core.dbc_names import ACTIVE_SIGNAL, ANGLE_SIGNAL, COUNTER_SIGNAL
from .core.errors import StlstmError, exit_with
from .envelope import Fault
from .log.candump import export_candump
from .log.reader import LogMessage, LogReader, raw_image_array, read_metadata
from .log.writer import (
    METADATA_CONFIG,
    METADATA_LOOP,
    METADATA_MODEL,
    TOPIC_CAN_TX,
    TOPIC_COMMAND,
    TOPIC_IMAGE,
    TOPIC_MODEL_INPUT,
    TOPIC_MODEL_OUTPUT,
)
from .model_file import LoadedModel, load_model
from .perception import Percept, Perception
from .runner import InferenceError
from .selftest import self_tested

PROG = "stlstm-replay"
DEFAULT_TOL_DEG = 1e-3
MAX_MISMATCHES_KEPT = 100
MAX_PENDING_KEPT = 256  # commands awaiting a late report (the owner reports within 0.5 s)
REPORTED_LATE_MATCH_DEG = 0.01  # a late frame is the pending command it matches this closely
_PERCEPTION_FAULTS = (
    Fault.FRAME_GAP | Fault.FRAMES_DROPPED | Fault.STALE_INPUT | Fault.INFERENCE_ERROR
)


class ReplayError(StlstmError, ValueError):
    """A log that cannot be replayed (missing metadata or topics)."""


@dataclass
class ReplayResult:
    """Largest differences (deg) and anything that did not match."""

    frames: int = 0
    commands: int = 0
    can_frames: int = 0
    owner_frames: int = 0  # of can_frames: the bus owner's own (checked inactive) and late ones
    max_output_diff_deg: float = 0.0
    max_command_diff_deg: float = 0.0
    max_can_diff_deg: float = 0.0  # beyond the DBC's quantisation (half a scale step)
    mismatches: list[str] = field(default_factory=list)
    mismatch_count: int = 0
    truncated: bool = False
    resumed: list[str] = field(default_factory=list)  # where replay resumed after missing steps
    # (seq, live, replayed) per command and per compared frame, NaN where none: --plot draws them
    command_trace: list[tuple[int, float, float]] = field(default_factory=list)
    output_trace: list[tuple[int, float, float]] = field(default_factory=list)

    def ok(self, tol_deg: float) -> bool:
        worst = max(self.max_output_diff_deg, self.max_command_diff_deg, self.max_can_diff_deg)
        return not self.mismatch_count and worst <= tol_deg

    def mismatch(self, text: str) -> None:
        self.mismatch_count += 1
        if len(self.mismatches) < MAX_MISMATCHES_KEPT:  # bounded: a long log may differ a lot
            self.mismatches.append(text)

    def format(self) -> str:
        text = (
            f"frames {self.frames}, commands {self.commands}, CAN frames {self.can_frames} "
            f"({self.owner_frames} the bus owner's own); "
            f"largest difference: model output {self.max_output_diff_deg:.3g} deg, "
            f"command {self.max_command_diff_deg:.3g} deg, CAN {self.max_can_diff_deg:.3g} "
            f"deg (beyond quantisation); mismatches {self.mismatch_count}"
        )
        if self.resumed:
            text += f"; resumed after missing steps {len(self.resumed)}x ({self.resumed[0]})"
        if self.truncated:
            text += (
                "; the log is truncated (the run was killed or its disk filled): replayed "
                "up to its last complete chunk"
            )
        return text


def model_path_from_log(metadata: dict[str, dict[str, str]]) -> str:
    meta = metadata.get(METADATA_MODEL)
    if not meta or "path" not in meta:
        raise ReplayError(f"log has no {METADATA_MODEL} metadata naming the model; pass --model")
    return meta["path"]


def dbc_path_from_log(metadata: dict[str, dict[str, str]]) -> str | None:
    """The DBC the run used (``stlstm.run_config`` ``can.dbc_path``), if logged."""
    raw = metadata.get(METADATA_CONFIG, {}).get("can.dbc_path")
    return json.loads(raw) if raw else None


class _Replayer:
    """Feeds one log's messages through a fresh Perception and Controller."""

    def __init__(
        self, metadata: dict[str, dict[str, str]], model: LoadedModel, dbc: SteeringDbc
    ) -> None:
        if METADATA_LOOP not in metadata:
            raise ReplayError(f"log has no {METADATA_LOOP} metadata (the loop's configuration)")
        self.config = from_flat(LoopConfig, metadata[METADATA_LOOP])
        self.model, self.dbc = model, dbc
        self.perception = Perception(model)
        # the run's model -> bus conversion (a road-wheel model x the run's steering ratio)
        try:
            to_bus = bus_conversion_for_signal(
                model.contract.steering_convention,
                dbc.angle_signal,
                self.config.steering_ratio,
                f"model {model.unrolled.path}",
                str(dbc.path),
            )
        except AngleError as exc:
            raise ReplayError(str(exc)) from None
        self.controller = Controller(self.config, 1.0 / model.contract.frame_rate_hz, to_bus=to_bus)
        self.result = ReplayResult()
        self.inputs: deque = deque()  # /model/input and /model/output of the coming command
        self.outputs: deque = deque()
        self.sent: deque = deque()  # recomputed commands put on the bus, awaiting /can/tx
        # recomputed commands not known sent (pending with the bus owner, or given up on),
        # awaiting a "late" frame (in order; the owner may have sent its own instead, or none)
        self.pending: deque = deque(maxlen=MAX_PENDING_KEPT)
        self.last_seq: int | None = None
        self.warmup = 0  # frames after a resume whose outputs are not compared
        self.previous_counter: int | None = None
        self.half_lsb = dbc.command.get_signal_by_name(ANGLE_SIGNAL).scale / 2

    def feed(self, message: LogMessage) -> None:
        if message.topic == TOPIC_MODEL_INPUT:
            self.inputs.append(message.value)
        elif message.topic == TOPIC_MODEL_OUTPUT:
            self.outputs.append(message.value)
        elif message.topic == TOPIC_COMMAND:
            self._command(message.value)
        elif message.topic == TOPIC_CAN_TX and message.value["id"] == self.dbc.command.frame_id:
            self._can(message.value)

    def _command(self, rec: dict) -> None:
        if self.last_seq is None or rec["seq"] != self.last_seq + 1:
            self._resume(rec)  # its snapshot has the late reports' news in it
        else:
            self.controller.late(_late_news(rec))
        self.last_seq = rec["seq"]
        percept, tick_faults = None, Fault(rec["tick_faults"])
        angle = None
        if rec["kind"] == TICK_FRAME:
            percept, angle, tick_faults = self._frame(rec)
        tick = Tick(rec["kind"], rec["t_mono_ns"], angle, rec["capture_ns"], tick_faults)
        decision = self.controller.decide(tick)
        self.controller.sent(*_outcome(rec))
        if percept is not None:
            try:
                self.perception.replay_after_send(percept)
            except InferenceError as exc:
                self.result.mismatch(
                    f"frame {rec['frame_index']}: after-send raised on replay: {exc}"
                )
        self.result.commands += 1
        self._compare_command(decision, rec)
        if rec["can_sent"]:
            self.sent.append(decision.command)
        else:  # with the bus owner: its report may come late (also after the link gave up)
            self.pending.append(decision.command)

    def _resume(self, rec: dict) -> None:
        """The first command, or one after missing steps: start from its logged state."""
        if self.last_seq is not None or rec["seq"] != 0:
            where = f"seq {rec['seq']}" + (
                f" after {self.last_seq}"
                if self.last_seq is not None
                else " (the log starts mid-run)"
            )
            self.result.resumed.append(where)
            self.perception = Perception(self.model)
            self.warmup = self.model.contract.clip_len - 1
            self.previous_counter = None  # the missing steps' frames advanced the counter
        self.controller.restore(rec["before"])

    def _frame(self, rec: dict) -> tuple[Percept | None, float | None, Fault]:
        try:
            frame_msg, logged = self.inputs.popleft(), self.outputs.popleft()
        except IndexError:
            raise ReplayError(f"log: command {rec['seq']} has no logged frame") from None
        self.result.frames += 1
        try:
            percept = self.perception.replay(
                raw_image_array(frame_msg),
                rec["frame_index"],
                rec["frame_t_ns"],
                rec.get("starts_sequence", False),
                rec["dropped_since_last"],
                rec["inference_error"],
                rec["tail_failed_before"],
            )
        except InferenceError as exc:
            self.result.mismatch(f"frame {rec['frame_index']}: inference raised on replay: {exc}")
            return None, None, Fault(rec["tick_faults"])
        if self.warmup:  # the window is not what the run's was: trust the log for now
            self.warmup -= 1
            valid = logged["valid"] and logged["steering_deg"] is not None
            return percept, logged["steering_deg"] if valid else None, Fault(rec["tick_faults"])
        if percept.valid != logged["valid"]:
            self.result.mismatch(
                f"frame {rec['frame_index']}: valid {percept.valid}, logged {logged['valid']}"
            )
        diff = _diff(percept.angle_deg, logged["steering_deg"])
        self.result.max_output_diff_deg = max(self.result.max_output_diff_deg, diff)
        self.result.output_trace.append(
            (rec["seq"], _nan(logged["steering_deg"]), _nan(percept.angle_deg))
        )
        logged_faults = Fault(rec["tick_faults"]) & _PERCEPTION_FAULTS
        if percept.faults & _PERCEPTION_FAULTS != logged_faults:
            self.result.mismatch(
                f"frame {rec['frame_index']}: perception faults "
                f"{percept.faults!r}, logged {logged_faults!r}"
            )
        return percept, percept.angle_deg if percept.valid else None, percept.faults

    def _compare_command(self, decision: Decision, rec: dict) -> None:
        command = decision.command
        diff = _diff(command.angle_deg, rec["angle_deg"])
        self.result.max_command_diff_deg = max(self.result.max_command_diff_deg, diff)
        self.result.command_trace.append(
            (rec["seq"], _nan(rec["angle_deg"]), _nan(command.angle_deg))
        )
        if int(command.active) != rec["active"] or int(command.state) != rec["state"]:
            self.result.mismatch(
                f"command {rec['seq']}: active {int(command.active)} state "
                f"{command.state.name}, logged active {rec['active']} state {rec['state_name']}"
            )
        if int(decision.input_faults) != rec["input_faults"]:
            self.result.mismatch(
                f"command {rec['seq']}: envelope input faults "
                f"{int(decision.input_faults)}, logged {rec['input_faults']}"
            )

    def _can(self, frame: dict) -> None:
        """A command frame: checksum and counter; a decided command's (origin "command") is
        the recomputed command; the bus owner's own ("owner") must be inactive; a decided
        command's reported late ("late") is one of the recomputed commands the log does not
        have as sent, the next in order that it matches (the ones before it: the owner sent
        its own instead, or nothing)."""
        i = self.result.can_frames
        self.result.can_frames += 1
        origin = frame.get("origin", "command")
        if origin == "command" and not self.sent:
            self.result.mismatch(f"/can/tx frame {i}: no command logged as sent before it")
            return
        command = self.sent.popleft() if origin == "command" else None
        try:
            signals = self.dbc.decode(frame["id"], bytes(frame["data"]))
        except ChecksumError as exc:
            self.result.mismatch(f"/can/tx frame {i}: {exc}")
            return
        counter = int(signals[COUNTER_SIGNAL])
        previous, self.previous_counter = self.previous_counter, counter
        if previous is not None and counter != (previous + 1) % COUNTER_MODULO:
            self.result.mismatch(f"/can/tx frame {i}: counter {counter} after {previous}")
        if origin == "late":
            self._late(i, signals)
            return
        if command is None:
            self.result.owner_frames += 1
            if int(signals[ACTIVE_SIGNAL]):
                self.result.mismatch(f"/can/tx frame {i}: the bus owner's own frame is active")
            return
        diff = max(abs(signals[ANGLE_SIGNAL] - command.angle_deg) - self.half_lsb, 0.0)
        self.result.max_can_diff_deg = max(self.result.max_can_diff_deg, diff)
        if int(signals[ACTIVE_SIGNAL]) != int(command.active):
            self.result.mismatch(
                f"/can/tx frame {i}: active {int(signals[ACTIVE_SIGNAL])}, "
                f"recomputed {int(command.active)}"
            )

    def _late(self, i: int, signals: dict) -> None:
        self.result.owner_frames += 1
        active = int(signals[ACTIVE_SIGNAL])
        while self.pending:
            command = self.pending.popleft()
            diff = max(abs(signals[ANGLE_SIGNAL] - command.angle_deg) - self.half_lsb, 0.0)
            if int(command.active) == active and diff <= REPORTED_LATE_MATCH_DEG:
                self.result.max_can_diff_deg = max(self.result.max_can_diff_deg, diff)
                return
        self.result.mismatch(
            f"/can/tx frame {i}: reported late, but no command logged as with the bus owner "
            f"matches it (active {active}, {signals[ANGLE_SIGNAL]:.3f} deg)"
        )

    def finish(self, truncated: bool) -> ReplayResult:
        self.result.truncated = truncated
        if self.sent and not truncated:
            self.result.mismatch(f"{len(self.sent)} commands logged as sent have no /can/tx frame")
        return self.result


def _outcome(rec: dict) -> tuple[bool, bool, int]:
    """The logged send outcome as the controller took it: (command sent or with the bus owner,
    status the same, the time the envelope counted). Logs before late reports lack the
    pending fields: nothing was pending then."""
    command_ok = rec["can_sent"] or rec.get("can_pending", False)
    status_ok = rec["status_sent"] or rec.get("status_pending", False)
    return command_ok, status_ok, rec.get("sent_mono_ns") or rec.get("pending_mono_ns") or 0


def _late_news(rec: dict) -> LateNews:
    """The late reports' news the live loop applied before this decision (none in old logs)."""
    return LateNews(
        rec.get("owner_refused", False),
        rec.get("reported_mono_ns") or 0,
        rec.get("bus_angle_deg"),
        rec.get("bus_angle_mono_ns") or 0,
    )


def replay(
    log: Iterable[LogMessage],
    model: LoadedModel,
    dbc: SteeringDbc,
    metadata: dict[str, dict[str, str]] | None = None,
) -> ReplayResult:
    """Recompute outputs, commands and CAN frames from ``log`` (a ``LogReader`` being read, or
    a ``LogContents``) with ``model``. ``metadata``: the log's (default: ``log.metadata``)."""
    meta = metadata if metadata is not None else getattr(log, "metadata", {})
    replayer = _Replayer(meta, model, dbc)
    for message in log:
        replayer.feed(message)
    return replayer.finish(bool(getattr(log, "truncated", False)))


def _diff(a: float | None, b: float | None) -> float:
    """|a - b|, 0 when both are missing / NaN, inf when only one is."""
    a_nan = a is None or not math.isfinite(a)
    b_nan = b is None or not math.isfinite(b)
    if a is None or b is None or a_nan or b_nan:
        return 0.0 if a_nan and b_nan else math.inf
    return abs(a - b)


def _nan(x: float | None) -> float:
    return math.nan if x is None else float(x)


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0], exit_statuses=EXIT_MEANINGS)
    add_version(p)
    p.add_argument(
        "log",
        nargs="+",
        help="MCAP file(s) written by stlstm-run (several: each "
        "replayed on its own, in the order given; a rotated run's files too)",
    )
    p.add_argument("--model", help="model to replay with (default: the one the log names)")
    p.add_argument("--dbc", help="DBC to decode /can/tx with (default: the one the run used)")
    p.add_argument(
        "--tol-deg",
        type=ranged(Range(0, 360)),
        default=DEFAULT_TOL_DEG,
        help=f"largest allowed difference in degrees (default {DEFAULT_TOL_DEG})",
    )
    add_session_args(p)
    p.add_argument(
        "--candump",
        metavar="OUT.log",
        help="instead of replaying, write the run's CAN frames as a candump -L log "
        "(for canplayer / python -m can.player; = stlstm-log candump LOG OUT.log)",
    )
    p.add_argument(
        "--plot",
        metavar="FILE.png",
        help="also draw the live and replayed output and command and their "
        "difference (one log; needs matplotlib, the train extra)",
    )
    return p


def _dbc_for(args: argparse.Namespace, metadata: dict) -> tuple[SteeringDbc, str | None]:
    """The DBC to use, and a note when the run's one is not there."""
    if args.dbc:
        return SteeringDbc(args.dbc), None
    logged = dbc_path_from_log(metadata)
    if logged is None or Path(logged).is_file():
        return SteeringDbc(logged or DEFAULT_DBC_PATH), None
    return SteeringDbc(DEFAULT_DBC_PATH), (
        f"the run's DBC {logged} is not here; using {DEFAULT_DBC_PATH}"
    )


EXIT_MEANINGS = {
    0: "every log replayed matches",
    1: "a log could not be replayed (missing, damaged, its model refused)",
    EXIT_CHECK_FAILED: "a log differs beyond --tol-deg (or in anything else)",
}


@entry_point(PROG)
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.candump is not None:
        if len(args.log) != 1:
            return fail(
                PROG, f"--candump writes one log's frames; {len(args.log)} logs given", EXIT_USAGE
            )
        print(f"{PROG}: {export_candump(args.log[0], args.candump).format()}")
        return 0
    if args.plot is not None and len(args.log) != 1:
        return fail(PROG, f"--plot draws one log's replay; {len(args.log)} logs given", EXIT_USAGE)
    statuses = [
        _replay_one(args, log, f"{PROG}: {log}" if len(args.log) > 1 else PROG) for log in args.log
    ]
    return EXIT_FAILURE if EXIT_FAILURE in statuses else max(statuses)


def _replay_one(args: argparse.Namespace, log: str, prefix: str) -> int:
    """Replay one log; its exit status (0 OK, 3 a mismatch, 1 it could not be replayed)."""
    try:
        metadata = read_metadata(log)
        path = args.model or model_path_from_log(metadata)
        logged_meta = metadata.get(METADATA_MODEL, {})
        stream = logged_meta.get("runner", "unrolled") == "streaming"
        model = self_tested(
            load_model(path, session_config_from_args(args), stream=stream),
            lambda line: print(f"{prefix}: {line}"),
        )
        dbc, note = _dbc_for(args, metadata)
        with LogReader(log, skip_topics={TOPIC_IMAGE}) as reader:
            result = replay(reader, model, dbc, metadata)
    except StlstmError as exc:  # what the log holds is input, not flags: 1 whatever its kind
        exit_with(prefix, exc)
        return EXIT_FAILURE
    if note:
        print(f"{prefix}: note: {note}")
    if logged_meta.get("sha256") not in (None, model.unrolled.sha256):
        print(
            f"{prefix}: note: {Path(path).name} (sha256 {model.unrolled.sha256[:12]}) is not "
            f"the logged model (sha256 {logged_meta['sha256'][:12]})"
        )
    print(f"{prefix}: {result.format()}")
    if args.plot is not None:
        from .log.plot import plot_replay

        try:
            out = plot_replay(
                args.plot,
                result.command_trace,
                result.output_trace,
                f"{Path(log).name}: live vs replay ({result.commands} commands)",
            )
        except StlstmError as exc:
            return exit_with(prefix, exc)
        print(f"{prefix}: wrote {out}")
    for line in result.mismatches[:10]:
        print(f"{prefix}: mismatch: {line}")
    if not result.ok(args.tol_deg):
        print(f"{prefix}: FAIL: beyond --tol-deg {args.tol_deg}", file=sys.stderr)
        return EXIT_CHECK_FAILED
    print(f"{prefix}: OK within {args.tol_deg} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
