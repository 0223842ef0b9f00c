"""``stlstm-replay LOG.mcap [--model M]``: run the model again over a run's logged frames.

Replay feeds the logged **lossless** model-input frames (``/model/input``) through a fresh
window and runner (streaming or unrolled, as in the run), and the logged envelope inputs
(``/control/command``: faults seen outside the envelope, which runner stage failed) through a
fresh safety envelope configured as in the run. It then compares, in order:

- the raw model outputs with ``/model/output`` (and their validity),
- the commands (angle, active, state) with ``/control/command``,
- the steering frames on ``/can/tx``: checksum, counter continuity, and decoded angle / active
  against the recomputed commands (the DBC's 0.01 deg scale allowed for).

Replay starts from the model input, so it checks the model, the runner and the envelope;
preprocessing (one shared function, ``stlstm.runtime.preprocess``) is not re-run, since the
source frame is only logged as JPEG (lossy, for people).

It prints the largest differences and exits 1 when one exceeds ``--tol-deg`` (or anything
else mismatches), 0 when all match, 2 on bad input. The model defaults to the one the log
names (``stlstm.model`` metadata); a different file (sha256) is reported.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stlstm.runtime.angle import AngleError, bus_conversion_for_signal
from stlstm.runtime.can_tx import COUNTER_MODULO, ChecksumError, SteeringDbc
from stlstm.runtime.config import DEFAULT_DBC_PATH, SessionConfig, envelope_from_flat
from stlstm.runtime.envelope import Command, EnvelopeInput, Fault, SafetyEnvelope
from stlstm.runtime.errors import StlstmError, exit_with
from stlstm.runtime.log_reader import LogContents, LogReadError, raw_image_array, read_log
from stlstm.runtime.loop import STAGE_AFTER_SEND, STAGE_INFER
from stlstm.runtime.mcap_log import (
    METADATA_LOOP,
    METADATA_MODEL,
    TOPIC_CAN_TX,
    TOPIC_COMMAND,
    TOPIC_IMAGE,
    TOPIC_MODEL_INPUT,
    TOPIC_MODEL_OUTPUT,
)
from stlstm.runtime.model_file import LoadedModel, load_model
from stlstm.runtime.preprocess import FrameGeometry
from stlstm.runtime.runner import InferenceError, Runner, make_runner
from stlstm.runtime.window import FrameWindow

PROG = "stlstm-replay"
DEFAULT_TOL_DEG = 1e-3


class ReplayError(StlstmError, ValueError):
    """A log that cannot be replayed (missing metadata or topics)."""


@dataclass
class ReplayResult:
    """Largest differences (deg) and anything that did not match."""

    frames: int = 0
    commands: int = 0
    can_frames: int = 0
    max_output_diff_deg: float = 0.0
    max_command_diff_deg: float = 0.0
    max_can_diff_deg: float = 0.0  # beyond the DBC's quantisation (half a scale step)
    mismatches: list[str] = field(default_factory=list)

    def ok(self, tol_deg: float) -> bool:
        worst = max(self.max_output_diff_deg, self.max_command_diff_deg, self.max_can_diff_deg)
        return not self.mismatches and worst <= tol_deg

    def format(self) -> str:
        return (f"frames {self.frames}, commands {self.commands}, CAN frames {self.can_frames}; "
                f"largest difference: model output {self.max_output_diff_deg:.3g} deg, "
                f"command {self.max_command_diff_deg:.3g} deg, CAN {self.max_can_diff_deg:.3g} "
                f"deg (beyond quantisation); mismatches {len(self.mismatches)}")


def model_path_from_log(log: LogContents) -> str:
    meta = log.metadata.get(METADATA_MODEL)
    if not meta or "path" not in meta:
        raise ReplayError(f"log has no {METADATA_MODEL} metadata naming the model; pass --model")
    return meta["path"]


def replay(log: LogContents, model: LoadedModel, dbc: SteeringDbc) -> ReplayResult:
    """Recompute outputs, commands and CAN frames from ``log`` with ``model``."""
    if METADATA_LOOP not in log.metadata:
        raise ReplayError(f"log has no {METADATA_LOOP} metadata (envelope configuration)")
    contract = model.contract
    loop_flat = log.metadata[METADATA_LOOP]
    envelope_config = envelope_from_flat(loop_flat)
    ratio = json.loads(loop_flat.get("steering_ratio", "null"))  # absent in older logs
    # The run's model -> bus conversion (a road-wheel model x the run's steering ratio).
    try:
        to_bus = bus_conversion_for_signal(contract.steering_convention, dbc.angle_signal, ratio,
                                           f"model {model.unrolled.path}", str(dbc.path))
    except AngleError as exc:
        raise ReplayError(str(exc)) from None
    envelope = SafetyEnvelope(envelope_config, 1.0 / contract.frame_rate_hz)
    window = FrameWindow(contract.clip_len, FrameGeometry.from_contract(contract))
    runner = make_runner(model)
    inputs, outputs = iter(log.topic(TOPIC_MODEL_INPUT)), iter(log.topic(TOPIC_MODEL_OUTPUT))
    result = ReplayResult()
    sent: list[Command] = []  # recomputed commands that the run put on the bus
    for rec in log.topic(TOPIC_COMMAND):
        input_deg = None
        if rec["kind"] == "frame":
            try:
                frame_msg, logged = next(inputs), next(outputs)
            except StopIteration:
                raise ReplayError(f"log: command {rec['seq']} has no logged frame") from None
            window.push_preprocessed(raw_image_array(frame_msg))
            input_deg = _rerun(runner, window, rec, logged, result)
            input_deg = None if input_deg is None else to_bus.to_bus(input_deg)
            result.frames += 1
        command = envelope.step(EnvelopeInput(rec["frame_t_ns"], input_deg,
                                              Fault(rec["input_faults"])))
        result.commands += 1
        _compare_command(command, rec, result)
        if rec["can_sent"]:
            sent.append(command)
    _compare_can(log, dbc, sent, result)
    return result


def _rerun(runner: Runner, window: FrameWindow, rec: dict[str, Any], logged: dict[str, Any],
           result: ReplayResult) -> float | None:
    """Run the model on the window as the run did; compare with the logged output."""
    if rec["inference_error"] == STAGE_INFER:
        runner.reset()  # as the loop did
        return None
    try:
        inference = runner.infer(window)
        if rec["inference_error"] == STAGE_AFTER_SEND:
            runner.reset()
        else:
            runner.after_send(window)
    except InferenceError as exc:
        result.mismatches.append(f"frame {rec['frame_index']}: inference raised on replay: {exc}")
        runner.reset()
        return None
    if inference.valid != logged["valid"]:
        result.mismatches.append(f"frame {rec['frame_index']}: valid {inference.valid}, "
                                 f"logged {logged['valid']}")
    diff = _diff(inference.angle_deg, logged["steering_deg"])
    result.max_output_diff_deg = max(result.max_output_diff_deg, diff)
    return inference.angle_deg if inference.valid else None


def _compare_command(command: Command, rec: dict[str, Any], result: ReplayResult) -> None:
    diff = _diff(command.angle_deg, rec["angle_deg"])
    result.max_command_diff_deg = max(result.max_command_diff_deg, diff)
    if int(command.active) != rec["active"] or int(command.state) != rec["state"]:
        result.mismatches.append(
            f"command {rec['seq']}: active {int(command.active)} state {command.state.name}, "
            f"logged active {rec['active']} state {rec['state_name']}")


def _compare_can(log: LogContents, dbc: SteeringDbc, sent: list[Command],
                 result: ReplayResult) -> None:
    frames = [f for f in log.topic(TOPIC_CAN_TX) if f["id"] == dbc.command.frame_id]
    result.can_frames = len(frames)
    if len(frames) != len(sent):
        result.mismatches.append(f"{len(frames)} steering frames on /can/tx, "
                                 f"{len(sent)} commands logged as sent")
    half_lsb = dbc.command.get_signal_by_name("STEER_ANGLE_CMD").scale / 2
    previous = None
    for i, (frame, command) in enumerate(zip(frames, sent)):
        try:
            signals = dbc.decode(frame["id"], bytes(frame["data"]))
        except ChecksumError as exc:
            result.mismatches.append(f"/can/tx frame {i}: {exc}")
            continue
        counter = int(signals["COUNTER"])
        if previous is not None and counter != (previous + 1) % COUNTER_MODULO:
            result.mismatches.append(f"/can/tx frame {i}: counter {counter} after {previous}")
        previous = counter
        diff = max(abs(signals["STEER_ANGLE_CMD"] - command.angle_deg) - half_lsb, 0.0)
        result.max_can_diff_deg = max(result.max_can_diff_deg, diff)
        if int(signals["STEER_ACTIVE"]) != int(command.active):
            result.mismatches.append(f"/can/tx frame {i}: active {int(signals['STEER_ACTIVE'])}, "
                                     f"recomputed {int(command.active)}")


def _diff(a: float | None, b: float | None) -> float:
    """|a - b|, 0 when both are missing / NaN, inf when only one is."""
    a_nan = a is None or not math.isfinite(a)
    b_nan = b is None or not math.isfinite(b)
    if a is None or b is None or a_nan or b_nan:
        return 0.0 if a_nan and b_nan else math.inf
    return abs(a - b)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("log", help="an MCAP file written by stlstm-run")
    p.add_argument("--model", help="model to replay with (default: the one the log names)")
    p.add_argument("--tol-deg", type=float, default=DEFAULT_TOL_DEG,
                   help=f"largest allowed difference in degrees (default {DEFAULT_TOL_DEG})")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        log = read_log(args.log, skip_topics=frozenset({TOPIC_IMAGE}))
        path = args.model or model_path_from_log(log)
        logged_meta = log.metadata.get(METADATA_MODEL, {})
        stream = logged_meta.get("runner", "unrolled") == "streaming"
        model = load_model(path, SessionConfig(intra_op_threads=args.threads), stream=stream)
        result = replay(log, model, SteeringDbc(DEFAULT_DBC_PATH))
    except StlstmError as exc:
        return exit_with(PROG, exc)
    if logged_meta.get("sha256") not in (None, model.unrolled.sha256):
        print(f"{PROG}: note: {Path(path).name} (sha256 {model.unrolled.sha256[:12]}) is not "
              f"the logged model (sha256 {logged_meta['sha256'][:12]})")
    print(f"{PROG}: {result.format()}")
    for line in result.mismatches[:10]:
        print(f"{PROG}: mismatch: {line}")
    if not result.ok(args.tol_deg):
        print(f"{PROG}: FAIL: beyond --tol-deg {args.tol_deg}", file=sys.stderr)
        return 1
    print(f"{PROG}: OK within {args.tol_deg} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
