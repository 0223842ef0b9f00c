"""What reaches the bus when the model process is frozen, killed, starved or signalled.

    .venv/bin/python tools/owner_faults.py                 # every fault, a table (20 Hz test model)
    python -m stlstm.runtime.hil.owner_faults --model M.onnx freeze kill

The real ``stlstm-run`` (a 20 Hz test model, the synthetic drive) with its bus owner on
python-can's ``udp_multicast`` (a bus between processes on one host), and an independent
listener in a third process that records each frame's arrival on its own monotonic clock (the
same clock as the fault's). Once the listener hears ACTIVE commands, the fault:

- ``freeze``: SIGSTOP of the model process, 1 s, SIGCONT; ``kill``: SIGKILL of it;
- ``gil``: a C call that holds its GIL 300 ms (``runtime.hil.faults``, ``--gil-hold-at-frame``);
- ``block``: one ``bus.send`` in the owner blocks 1 s, then the frame goes out; ``raise``: one
  raises ValueError (``runtime.hil.faultbus``, the ``stlstm_faulty`` interface);
- ``hup``, ``quit``, ``usr1``: that signal to the model process.

Judged on the listener's arrivals: the first inactive command after the fault (ms), the longest
silence between command frames (ms), ACTIVE frames heard while the model process could not have
decided them (frozen, holding its GIL, killed), whether the last two status frames say STOPPED,
whether the stream was ACTIVE when the fault began (the faults that start inside a process,
``gil``, ``block``, ``raise``, start once the caller has heard it steer: a trigger file); and,
from the MCAP log when one is left, the oldest decision among the ACTIVE frames sent (send -
decision, ms) and the ACTIVE frames reported late (a send that blocked: the frame left when the
driver let it).
For ``block`` the first inactive command is counted from the blocked send's return.

``--rate`` (:func:`run_rate`): also the shipped model paced and ``--fast``, and the largest
change of the angle over any 250 ms span of ACTIVE frames on the listener's clock.

``--channel vcan0`` (the HIL VM, or any kernel with SocketCAN): the same faults on a real
``vcan0`` (``socketcan``), heard by can-utils' ``candump -L`` in its own process (the kernel's
receive time of each frame, on the wall clock; the faults' times are taken on both clocks).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from ..can_tx import SteeringDbc
from ..core.config import DEFAULT_DBC_PATH, DEFAULT_MODEL_PATH, EnvelopeConfig
from ..core.dbc_names import ACTIVE_SIGNAL, ANGLE_SIGNAL, FAULTS_SIGNAL, STATE_SIGNAL
from ..envelope import Fault, State

FAULTS = ("freeze", "kill", "gil", "block", "raise", "hup", "quit", "usr1")
SIGNALS = {"hup": signal.SIGHUP, "quit": signal.SIGQUIT, "usr1": signal.SIGUSR1}
PERIOD_MS = 50.0  # the model's rate (20 Hz), unless run_fault is given another
GIL_HOLD_PERIODS = 6  # the GIL hold: 300 ms at 20 Hz
GROUP = "239.74.163.2"  # udp_multicast's IPv4 default group

LISTENER = r"""
import json, os, sys, time, signal, can
try:  # the observer's arrival times are its own clock's: a loaded machine must not delay them
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
except (OSError, AttributeError):
    pass
out = open(sys.argv[2], "w", buffering=1)
bus = can.Bus(interface="udp_multicast", channel=sys.argv[1], port=int(sys.argv[3]))
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
print("ready", flush=True)
while not stop:
    m = bus.recv(0.05)
    if m is not None:
        out.write(json.dumps([time.monotonic_ns(), m.arbitration_id, bytes(m.data).hex()]) + "\n")
bus.shutdown()
"""


@dataclass
class FaultResult:
    fault: str
    first_inactive_ms: float  # after the fault's start; inf: none heard
    max_silence_ms: float  # the longest gap between two command frames, from 1 s before it
    stale_active: int  # ACTIVE frames heard while the model process could not decide them
    # (frozen, holding its GIL, or killed: from one period into the fault to its end)
    oldest_active_ms: float | None  # the log's largest send - decision of an ACTIVE frame
    late_active: int  # ACTIVE command frames the log has as reported late (origin "late")
    stopped_last: bool  # the last two status frames: STOPPED
    frames: int
    exit_status: int | None
    active_before: bool = False  # the last command frame heard before the fault: ACTIVE


def _wait_for(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise TimeoutError(what)
        time.sleep(0.02)


def _heard(path: Path) -> list[tuple[int, int, bytes]]:
    rows = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                t, frame_id, data = json.loads(line)
            except ValueError:
                continue  # a line being written
            rows.append((int(t), int(frame_id), bytes.fromhex(data)))
    return rows


def _heard_candump(path: Path, wall_minus_mono_ns: int) -> list[tuple[int, int, bytes]]:
    """``candump -L`` lines (``(1766534400.123456) vcan0 2E4#0011...``), on the monotonic clock."""
    rows = []
    if path.exists():
        for line in path.read_text().split("\n")[:-1]:  # complete lines: the last is being written
            try:
                stamp, _iface, frame = line.split()
                frame_id, data = frame.split("#", 1)
                sec, usec = stamp.strip("()").split(".")
                t_ns = int(sec) * 1_000_000_000 + int(usec) * 1_000
                rows.append((t_ns - wall_minus_mono_ns, int(frame_id, 16), bytes.fromhex(data)))
            except ValueError:
                continue  # a line being written
    return rows


def _udp_channel(port: int) -> list[str]:
    """stlstm-run's bus arguments for the listener's udp_multicast group and port."""
    return ["--can-channel", GROUP, "--can-arg", f"port={port}"]


def candump_missing() -> str | None:
    """Why ``candump`` cannot observe here (None: it can)."""
    if shutil.which("candump") is None:
        return "no candump (Debian: apt-get install can-utils)"
    return None


def _start_listener(channel: str | None, heard_path: Path, port: int) -> subprocess.Popen:
    """The independent observer, in its own process: candump on a SocketCAN ``channel``, else
    the python-can listener on udp_multicast."""
    if channel is not None:
        why = candump_missing()
        if why:
            raise FileNotFoundError(why)
        err_path = heard_path.with_suffix(".candump-err")
        with heard_path.open("w") as out, err_path.open("w") as err:
            # line-buffered: each frame reaches the file as it is heard
            proc = subprocess.Popen(
                ["stdbuf", "-oL", "candump", "-L", channel], stdout=out, stderr=err
            )
        time.sleep(0.2)  # its socket bound before the run starts (early frames are not judged)
        if proc.poll() is not None:
            why = err_path.read_text().strip()
            raise RuntimeError(f"candump -L {channel} exited {proc.returncode}: {why}")
        return proc
    listener = subprocess.Popen(
        [sys.executable, "-c", LISTENER, GROUP, str(heard_path), str(port)],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert listener.stdout is not None
    listener.stdout.readline()
    return listener


def run_fault(
    fault: str,
    model: Path,
    work: Path,
    port: int,
    rt_priority: int | None = None,
    channel: str | None = None,
    startup_s: float = 60.0,
    period_ms: float = PERIOD_MS,
) -> FaultResult:
    """One fault, measured (see the module doc). ``rt_priority``: ``stlstm-run
    --rt-priority`` (its threads and its bus owner under SCHED_FIFO, as on a car).
    ``channel``: a SocketCAN channel (``vcan0``) heard by candump, in place of udp_multicast.
    ``startup_s``: how long the run may take to its first ACTIVE command (an emulated CPU's
    imports take minutes). ``period_ms``: the model's frame period (its contract's rate); the
    faults are placed and the GIL held in periods (6: 300 ms at 20 Hz)."""
    dbc = SteeringDbc(DEFAULT_DBC_PATH)
    heard_path, record, mcap = (
        work / f"{fault}.heard",
        work / f"{fault}.record",
        work / f"{fault}.mcap",
    )
    for p in (heard_path, record, mcap):
        p.unlink(missing_ok=True)
    wall_minus_mono_ns = time.time_ns() - time.monotonic_ns()

    def heard() -> list[tuple[int, int, bytes]]:
        if channel is not None:
            return _heard_candump(heard_path, wall_minus_mono_ns)
        return _heard(heard_path)

    listener = _start_listener(channel, heard_path, port)
    inner = "socketcan" if channel is not None else "udp_multicast"
    bus = ["--can-channel", channel] if channel is not None else _udp_channel(port)
    trigger = work / f"{fault}.go"  # created once the run steers: the fault starts then
    trigger.unlink(missing_ok=True)
    if fault in ("block", "raise"):
        bus += [
            "--can-interface",
            "stlstm_faulty",
            "--can-arg",
            f"inner={inner}",
            "--can-arg",
            f"when={trigger}",
            "--can-arg",
            "block_s=1.0" if fault == "block" else "raise_at=when",
            "--can-arg",
            f"record={record}",
        ]
    else:
        bus += ["--can-interface", inner]
    args = [
        "--model",
        str(model),
        "--synthetic-frames",
        "4000",
        "--mcap",
        str(mcap),
        "--no-images",
        *(["--rt-priority", str(rt_priority)] if rt_priority is not None else []),
        *bus,
    ]
    if fault == "gil":
        cmd = [
            sys.executable,
            "-m",
            "stlstm.runtime.hil.faults",
            "--gil-hold-when",
            str(trigger),
            "--gil-hold-s",
            str(GIL_HOLD_PERIODS * period_ms / 1000.0),
            "--record",
            str(record),
            "--",
            *args,
        ]
    else:
        cmd = [sys.executable, "-m", "stlstm.runtime.cli", *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    frozen: tuple[int, int] | None = None  # when nothing the model process decided is fresh
    t_start = 0
    try:

        def active_flags() -> list[bool]:
            if proc.poll() is not None:  # ended before the fault: say why, not a timeout
                _out, err = proc.communicate()
                raise RuntimeError(
                    f"{fault}: stlstm-run exited {proc.returncode} before the fault: "
                    + " | ".join(err.strip().splitlines()[-3:])
                )
            return [
                bool(dbc.decode(fid, d)[ACTIVE_SIGNAL])
                for _, fid, d in heard()
                if fid == dbc.command.frame_id
            ]

        _wait_for(lambda: any(active_flags()), startup_s, "no ACTIVE command heard")
        time.sleep(0.3)  # past the first: a stream, not one frame
        # a slow machine's stream may go inactive between (a late result): the fault is placed
        # while it steers (the last command frame heard ACTIVE), or it tests nothing
        _wait_for(lambda: active_flags()[-1], startup_s, "the stream did not stay ACTIVE")
        t_fault = t_start = time.monotonic_ns()
        if fault == "freeze":
            proc.send_signal(signal.SIGSTOP)
            time.sleep(1.0)
            proc.send_signal(signal.SIGCONT)
            frozen = (t_fault, time.monotonic_ns())
            time.sleep(1.0)
            proc.send_signal(signal.SIGTERM)
        elif fault == "kill":
            proc.send_signal(signal.SIGKILL)
            time.sleep(0.5)
            frozen = (t_fault, sys.maxsize)  # dead: nothing after it is fresh
        elif fault in SIGNALS:
            proc.send_signal(SIGNALS[fault])
        else:  # the fault starts at its next inference / send: its record says when
            trigger.touch()
            _wait_for(record.exists, 20, f"{fault}: the fault did not start")
            time.sleep(0.05)
            t_fault = (
                int(json.loads(record.read_text())["gil_hold"][0])
                if fault == "gil"
                else int(record.read_text())
            )
            t_start = t_fault
            if fault == "gil":
                frozen = (t_fault, t_fault + int(GIL_HOLD_PERIODS * period_ms * 1e6))
            if fault == "block":
                t_fault += 1_000_000_000  # judged from the blocked send's return
            time.sleep(max(1.5, (GIL_HOLD_PERIODS + 10) * period_ms / 1000.0))
            proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
        # the owner's STOPPED x2 (a period apart), then the listener stops
        time.sleep(max(0.3, 3 * period_ms / 1000.0))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        listener.send_signal(signal.SIGTERM)
        listener.wait(10)
    return _judge(fault, heard(), dbc, t_start, t_fault, frozen, mcap, proc.returncode, period_ms)


def _judge(
    fault: str,
    heard: list[tuple[int, int, bytes]],
    dbc: SteeringDbc,
    t_start: int,
    t_fault: int,
    frozen: tuple[int, int] | None,
    mcap: Path,
    code: int | None,
    period_ms: float = PERIOD_MS,
) -> FaultResult:
    """``t_start``: when the fault began (the silence is measured from 1 s before it);
    ``t_fault``: what the first inactive command is counted from."""
    cmds = [(t, dbc.decode(fid, d)) for t, fid, d in heard if fid == dbc.command.frame_id]
    status = [dbc.decode(fid, d) for _, fid, d in heard if fid == dbc.status.frame_id]
    after = [(t, s) for t, s in cmds if t >= t_fault]
    first = next((t for t, s in after if not s[ACTIVE_SIGNAL]), None)
    window = [t for t, _ in cmds if t >= t_start - 1_000_000_000]
    silence = max((b - a for a, b in itertools.pairwise(window)), default=0) / 1e6
    before = [s for t, s in cmds if t < t_start]
    active_before = bool(before) and bool(before[-1][ACTIVE_SIGNAL])
    stale = 0
    if frozen is not None:  # frozen: nothing it decided can be fresh a period into the freeze
        lo, hi = frozen[0] + int(period_ms * 1e6), frozen[1]
        stale = sum(1 for t, s in cmds if lo <= t <= hi and s[ACTIVE_SIGNAL])
    stopped = (
        len(status) >= 2
        and all(s[STATE_SIGNAL] == State.STOPPED for s in status[-2:])
        and not any(s[ACTIVE_SIGNAL] for _, s in cmds[-2:])
    )
    oldest, late = _from_log(mcap, dbc)
    return FaultResult(
        fault,
        (first - t_fault) / 1e6 if first is not None else float("inf"),
        silence,
        stale,
        oldest,
        late,
        stopped,
        len(cmds),
        code,
        active_before,
    )


def _from_log(mcap: Path, dbc: SteeringDbc) -> tuple[float | None, int]:
    """From the log: the largest (send - decision) of an ACTIVE command sent (None: no log),
    and the ACTIVE command frames reported late."""
    if not mcap.exists():
        return None, 0
    from ..log.reader import read_log  # the log's reader (mcap)

    try:
        log = read_log(mcap)
    except Exception:
        return None, 0
    sent = [c for c in log.topic("/control/command") if c["active"] and c["can_sent"]]
    ages = [(c["sent_mono_ns"] - c["t_mono_ns"]) / 1e6 for c in sent]
    late = sum(
        1
        for f in log.topic("/can/tx")
        if f["id"] == dbc.command.frame_id
        and f.get("origin") == "late"
        and dbc.decode(f["id"], bytes(f["data"]))[ACTIVE_SIGNAL]
    )
    return (max(ages) if ages else None), late  # None: no ACTIVE command in what was read


RATE_SPAN_S = 0.25  # a receiver's rate check: the angle's change over any 250 ms span


@dataclass
class RateResult:
    mode: str  # "20 Hz" (paced) or "--fast"
    max_rate_deg_s: float  # the largest |change| over a span, per span, on the listener's clock
    limit_deg_s: float  # --max-rate-deg-s
    rate_limited: int  # status frames saying RATE_LIMITED: the limiter was binding
    active: int  # ACTIVE command frames heard
    frames: int
    exit_status: int | None


def span_rate(cmds: list[tuple[int, bool, float]], span_s: float = RATE_SPAN_S) -> float:
    """The largest change of the angle between two ACTIVE frames at most ``span_s`` apart (with
    no inactive frame between them), divided by ``span_s`` (deg/s): a receiver that checks the
    rate over any such span on its arrival times (``cmds``: time ns, active, angle deg)."""
    span_ns, worst = int(span_s * 1e9), 0.0
    for i, (t_i, active_i, a_i) in enumerate(cmds):
        if not active_i:
            continue
        for t_j, active_j, a_j in cmds[i + 1 :]:
            if t_j - t_i > span_ns or not active_j:
                break
            worst = max(worst, abs(a_j - a_i) / span_s)
    return worst


def run_rate(
    fast: bool | int,
    work: Path,
    port: int,
    rt_priority: int | None = None,
    model: Path = DEFAULT_MODEL_PATH,
    frames: int = 300,
) -> RateResult:
    """``stlstm-run`` (the shipped model, whose output moves enough on the synthetic drive for
    the limiter to bind) paced at its 20 Hz or ``--fast``, through its bus owner process on
    udp_multicast; the rate as a receiver in a third process sees it (:func:`span_rate`)."""
    dbc = SteeringDbc(DEFAULT_DBC_PATH)
    mode = "--fast" if fast else "paced (20 Hz)"
    heard_path = work / f"rate{'-fast' if fast else ''}.heard"
    heard_path.unlink(missing_ok=True)
    listener = _start_listener(None, heard_path, port)
    limit = EnvelopeConfig().max_rate_deg_per_s
    cmd = [
        sys.executable,
        "-m",
        "stlstm.runtime.cli",
        "--model",
        str(model),
        "--synthetic-frames",
        str(frames),
        "--no-mcap",
        "--max-rate-deg-s",
        f"{limit:g}",
        *(["--fast"] if fast else []),
        *(["--rt-priority", str(rt_priority)] if rt_priority is not None else []),
        "--can-interface",
        "udp_multicast",
        *_udp_channel(port),
    ]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        time.sleep(0.3)  # the owner's STOPPED x2 reach the listener
    finally:
        listener.send_signal(signal.SIGTERM)
        listener.wait(10)
    heard = _heard(heard_path)
    cmds = [
        (t, bool(s[ACTIVE_SIGNAL]), float(s[ANGLE_SIGNAL]))
        for t, fid, d in heard
        if fid == dbc.command.frame_id
        for s in [dbc.decode(fid, d)]
    ]
    limited = sum(
        1
        for _, fid, d in heard
        if fid == dbc.status.frame_id
        and int(dbc.decode(fid, d)[FAULTS_SIGNAL]) & Fault.RATE_LIMITED
    )
    return RateResult(
        mode,
        span_rate(cmds),
        limit,
        limited,
        sum(1 for _, active, _ in cmds if active),
        len(cmds),
        proc.returncode,
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("faults", nargs="*", default=list(FAULTS), help=f"of {', '.join(FAULTS)}")
    p.add_argument("--model", type=Path, required=True, help="an stlstm ONNX model (20 Hz)")
    p.add_argument("--port", type=int, default=43000 + os.getpid() % 2000)
    p.add_argument("--json", type=Path, help="write the results here too")
    p.add_argument("--rt-priority", type=int, help="stlstm-run --rt-priority (SCHED_FIFO)")
    p.add_argument(
        "--channel", help="a SocketCAN channel (vcan0), heard by candump, not udp_multicast"
    )
    p.add_argument(
        "--rate",
        action="store_true",
        help="also the rate a receiver sees over 250 ms spans, at 20 Hz and --fast "
        "(the shipped model)",
    )
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        model = args.model
        results = [
            run_fault(f, model, work, args.port + i, args.rt_priority, args.channel)
            for i, f in enumerate(args.faults)
        ]
        rates = (
            [run_rate(fast, work, args.port + 50 + fast, args.rt_priority) for fast in (0, 1)]
            if args.rate
            else []
        )
    print(
        "| fault | first inactive after it (ms) | longest silence (ms) | stale ACTIVE heard "
        "| oldest ACTIVE sent (send - decision, ms) | late ACTIVE | STOPPED x2 last | exit |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in results:
        oldest = "-" if r.oldest_active_ms is None else f"{r.oldest_active_ms:.1f}"
        print(
            f"| {r.fault} | {r.first_inactive_ms:.1f} | {r.max_silence_ms:.1f} | "
            f"{r.stale_active} | {oldest} | {r.late_active} | "
            f"{'yes' if r.stopped_last else 'no'} | {r.exit_status} |"
        )
    if rates:
        print()
        print(
            "| run | largest change over any 250 ms span (deg/s) | limit (deg/s) "
            "| RATE_LIMITED status frames | ACTIVE / command frames | exit |"
        )
        print("|---|---|---|---|---|---|")
        for q in rates:
            print(
                f"| {q.mode} | {q.max_rate_deg_s:.1f} | {q.limit_deg_s:g} | {q.rate_limited} | "
                f"{q.active} / {q.frames} | {q.exit_status} |"
            )
    if args.json is not None:
        records = [asdict(r) for r in results] + [asdict(q) for q in rates]
        args.json.write_text(json.dumps(records, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
