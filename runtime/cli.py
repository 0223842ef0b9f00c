"""``stlstm-run``: steer from a camera or a recording, commands on CAN, everything into MCAP.

    stlstm-run                                   # synthetic drive, shipped model, socketcan vcan0
    stlstm-run -i virtual -c test --max-frames 200
    stlstm-run --video drive.avi --fast --mcap logs/drive.mcap --model m.onnx
    stlstm-run --camera /dev/video0 --duration 60
    stlstm-run --list-cameras
    stlstm-run --udacity-ch2 ../shared/data/udacity-ch2 --model runs/ch2/stlstm-ch2.onnx

Set-up (``run``: load, open, check) and the run itself (``loop.run_loop``) are separate;
``main`` only parses, runs and prints the summary; the one entry-point wrapper
(``cliargs.entry_point``) turns what stops it into one line ``stlstm-run: error: ...`` and the
status its kind carries. Every numeric flag is checked against its
range before anything starts (``config.Range``). SIGINT / SIGTERM end the run cleanly:
inactive commands on the bus, the MCAP file finished, the summary printed.

The CAN flags are python-can's (``python -m can.logger``, ``can.player``:
``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``; ``stlstm.runtime.core.canargs``): the
bus is what python-can's configuration says (``~/.canrc``, ``CAN_INTERFACE``...;
``--can-context`` picks a section), the flags given win over it, ``--can-arg KEY=VALUE`` passes
a backend option. An interface python-can does not know, or a context section it has nowhere,
is a usage error at parse time.

Exit status (``stlstm.runtime.core.errors``): 0 the run ended as asked (max frames,
duration, end of the recording, a first SIGINT/SIGTERM); 1 it could not start (model refused,
source or bus not there) or failed while running; 2 a usage error (a bad flag or value, flags
that do not fit the model or the DBC); 130 interrupted (a second signal).
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import can

from .can_tx import SteeringDbc, bus_config_for, open_bus
from .core import config as cfg
from .core.canargs import add_can_args
from .core.cliargs import (
    EXIT_FAILURE,
    OneLineParser,
    add_session_args,
    add_version,
    entry_point,
    fail,
    help_formatter,
    ranged,
    session_config_from_args,
)
from .core.config import (
    DEFAULT_DBC_PATH,
    DEFAULT_MODEL_PATH,
    CanConfig,
    ConfigError,
    EnvelopeConfig,
    LogConfig,
    LoopConfig,
    RunConfig,
    SourceConfig,
)
from .log.layout import write_layout
from .log.writer import METADATA_CONFIG, METADATA_SOURCE, McapLogger, default_log_path
from .loop import RunSummary, model_bus_conversion, run_loop
from .model_file import load_model
from .owner.link import spawn_owner, start_in_process_owner
from .owner.process import STOP_SIGNALS
from .selftest import self_tested
from .session import ModelFileError
from .sources.camera import format_camera_list, list_cameras
from .sources.files import open_source

PROG = "stlstm-run"


DESCRIPTION = (
    "Steer from a camera or a recording: the model's angle through the safety\n"
    "envelope, commands on CAN, everything into an MCAP log."
)
EPILOG = """examples:
  stlstm-run                                  synthetic drive, shipped model, socketcan vcan0
  stlstm-run -i virtual -c test --max-frames 200
  stlstm-run --video drive.avi --fast --mcap logs/drive.mcap --model m.onnx
  stlstm-run --camera /dev/video0 --duration 60 --can-context car --bitrate 500000
  stlstm-run --write-layout stlstm-layout.json   the Foxglove / Lichtblick layout for its logs
"""
EXIT_MEANINGS = {
    0: "the run ended as asked (max frames, duration, end of the recording, a "
    "first SIGINT/SIGTERM)",
    1: "it could not start (model refused, source or bus not there) or failed while running",
    130: "interrupted (a second SIGINT/SIGTERM; the bus is still left disengaged)",
}


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog=PROG,
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=help_formatter(),
        exit_statuses=EXIT_MEANINGS,
    )
    add_version(p)
    p.add_argument(
        "--model",
        default=None,
        help=f"ONNX model with an stlstm contract (default: {DEFAULT_MODEL_PATH})",
    )
    p.add_argument(
        "--no-stream",
        action="store_true",
        help="use the unrolled graph even when the model has a streaming split",
    )
    add_session_args(p, tail_thread=True)
    src = p.add_argument_group("source (one of)").add_mutually_exclusive_group()
    src.add_argument("--synthetic", action="store_true", help="the synthetic drive (default)")
    src.add_argument(
        "--camera",
        nargs="?",
        const="0",
        metavar="INDEX|/dev/videoN",
        help="a V4L2 camera (index 0 when no value); see README 'Cameras'",
    )
    src.add_argument(
        "--list-cameras",
        action="store_true",
        help="list the V4L2 devices, their formats, sizes and rates, and exit",
    )
    src.add_argument("--video", metavar="FILE", help="a video file")
    src.add_argument("--images", metavar="DIR", help="a folder of image files, in name order")
    src.add_argument("--comma", metavar="FILE.h5|ROOT", help="comma.ai research dataset")
    src.add_argument("--udacity", metavar="CSV", help="Udacity simulator driving_log.csv")
    src.add_argument(
        "--udacity-ch2",
        metavar="DIR|CSV",
        help="Udacity challenge-2 real-car recording (center/ + its label CSV)",
    )
    src.add_argument(
        "--write-layout",
        metavar="FILE.json",
        help="write the Foxglove / Lichtblick layout for stlstm-run's logs "
        "(README 'Viewing a run') and exit; an existing file is refused "
        "without --force",
    )
    srco = p.add_argument_group("source options")
    srco.add_argument(
        "--force", action="store_true", help="with --write-layout: replace an existing layout file"
    )
    srco.add_argument(
        "--camera-format",
        metavar="FOURCC",
        help="use this V4L2 pixel format (YUYV, MJPG, ...) instead of choosing "
        "one (default: the camera's best)",
    )
    srco.add_argument(
        "--synthetic-seed",
        type=ranged(cfg.SEED),
        default=0,
        metavar="N",
        help="seed of the synthetic drive",
    )
    srco.add_argument(
        "--synthetic-frames",
        type=ranged(cfg.SYNTHETIC_FRAMES),
        metavar="N",
        default=SourceConfig.synthetic_frames,
        help="length of the synthetic drive in frames",
    )
    rate = srco.add_mutually_exclusive_group()
    rate.add_argument(
        "--rate",
        type=ranged(cfg.RATE_HZ),
        metavar="HZ",
        help="playback rate of a recording (0: as fast as possible; default: "
        "the model's frame rate)",
    )
    rate.add_argument("--fast", action="store_true", help="as fast as possible (= --rate 0)")
    srco.add_argument(
        "--max-frames",
        type=ranged(cfg.MAX_FRAMES),
        metavar="N",
        help="stop after N processed frames (default: no limit)",
    )
    srco.add_argument(
        "--duration",
        type=ranged(cfg.DURATION_S),
        metavar="S",
        help="stop after S seconds (default: no limit)",
    )
    add_can_args(p, dbc_default=str(DEFAULT_DBC_PATH))
    log = p.add_argument_group("log").add_mutually_exclusive_group()
    log.add_argument(
        "--mcap", metavar="PATH", help="MCAP log, a new file (default: logs/run-<time>-000.mcap)"
    )
    log.add_argument("--no-mcap", action="store_true", help="do not record")
    logo = p.add_argument_group("log options")
    logo.add_argument("--no-images", action="store_true", help="no JPEG frames in the MCAP")
    d_log = LogConfig()
    logo.add_argument(
        "--max-log-mb",
        type=ranged(cfg.MAX_LOG_MB),
        default=d_log.max_file_mb,
        metavar="MB",
        help="start a new log file (<stem>-NNN.mcap) at this size",
    )
    logo.add_argument(
        "--min-free-mb",
        type=ranged(cfg.MIN_FREE_MB),
        default=d_log.min_free_mb,
        metavar="MB",
        help="stop logging (and refuse to start it) below this much free disk space",
    )
    logo.add_argument(
        "--stop-on-log-error",
        action="store_true",
        help="end the run (disengaged) when logging fails, instead of steering on",
    )
    env = EnvelopeConfig()
    safe = p.add_argument_group("safety envelope")
    safe.add_argument(
        "--max-angle-deg",
        type=ranged(cfg.MAX_ANGLE_DEG),
        default=env.max_angle_deg,
        metavar="DEG",
        help="clamp of the commanded angle (within what the DBC's angle signal encodes)",
    )
    safe.add_argument(
        "--max-rate-deg-s",
        type=ranged(cfg.MAX_RATE_DEG_S),
        default=env.max_rate_deg_per_s,
        metavar="DEG/S",
        help="largest change of the commanded angle per second of bus time",
    )
    safe.add_argument(
        "--stale-periods",
        type=ranged(cfg.DEADLINE_PERIODS),
        default=env.stale_after_periods,
        metavar="P",
        help="command deadline in frame periods: no fresh result within this "
        "long after the previous command gives an inactive command",
    )
    safe.add_argument(
        "--recover-frames",
        type=ranged(cfg.RECOVER_FRAMES),
        default=env.recover_after_frames,
        metavar="N",
        help="good frames before going active again after a fault",
    )
    safe.add_argument(
        "--steering-ratio",
        type=ranged(cfg.STEERING_RATIO),
        metavar="R",
        help="this car's steering-wheel / road-wheel angle ratio: converts a "
        "model of the road-wheel angle to the bus's steering-wheel angle (such "
        "a model is refused without it)",
    )
    safe.add_argument(
        "--rt-priority",
        type=ranged(cfg.RT_PRIORITY),
        metavar="N",
        help="run the loop's threads under SCHED_FIFO (control N, the others "
        "below; needs root or CAP_SYS_NICE), as a car computer would "
        "(default: the normal scheduler); the bus owner process runs at N",
    )
    safe.add_argument(
        "--bus-owner-cpu",
        type=ranged(cfg.THREADS),
        action="append",
        default=[],
        metavar="CPU",
        help="pin the bus owner process (the one that holds the CAN bus) to "
        "this CPU (repeatable; default: not pinned)",
    )
    return p


def config_from_args(args: argparse.Namespace) -> RunConfig:
    kind, path = "synthetic", ""
    for name in ("camera", "video", "images", "comma", "udacity", "udacity_ch2"):
        if getattr(args, name) is not None:
            kind, path = name.replace("_", "-"), getattr(args, name)
    mcap = None if args.no_mcap else (args.mcap or str(default_log_path()))
    if args.model == "":  # not "the default": a path that went missing in a script
        raise ConfigError("--model: an empty path (leave the flag out for the shipped model)")
    return RunConfig(
        model_path=args.model or str(DEFAULT_MODEL_PATH),
        source=SourceConfig(
            kind=kind,
            path=path,
            rate_hz=0.0 if args.fast else args.rate,
            camera_format=args.camera_format,
            synthetic_seed=args.synthetic_seed,
            synthetic_frames=args.synthetic_frames,
        ),
        session=session_config_from_args(args),
        loop=LoopConfig(
            stream=not args.no_stream,
            max_frames=args.max_frames,
            duration_s=args.duration,
            log_images=not args.no_images,
            steering_ratio=args.steering_ratio,
            rt_priority=args.rt_priority,
            envelope=EnvelopeConfig(
                max_angle_deg=args.max_angle_deg,
                max_rate_deg_per_s=args.max_rate_deg_s,
                stale_after_periods=args.stale_periods,
                recover_after_frames=args.recover_frames,
            ),
        ),
        can=CanConfig(
            interface=args.can_interface,
            channel=args.can_channel,
            context=args.can_context,
            bitrate=args.bitrate,
            fd=args.fd,
            data_bitrate=args.data_bitrate,
            bus_args=tuple(args.can_arg),
            dbc_path=args.dbc,
        ),
        log=LogConfig(
            path=mcap,
            auto_name=not args.no_mcap and args.mcap is None,
            max_file_mb=args.max_log_mb,
            min_free_mb=args.min_free_mb,
            stop_on_error=args.stop_on_log_error,
        ),
    )


def run(
    config: RunConfig,
    stop: threading.Event | None = None,
    note: Callable[[str], None] | None = None,
    owner_cpus: tuple[int, ...] = (),
) -> RunSummary:
    """Load, open, run, close. Raises StlstmError (bad model, source, bus, configuration).
    The bus is held by the bus owner process (``owner.link.spawn_owner``), pinned to
    ``owner_cpus`` when given; python-can's ``virtual`` bus connects buses of one process
    only, so with it the same owner runs in a thread here (``start_in_process_owner``).
    ``note`` gets the source's start-up line (a camera: what it negotiated) and its events as
    they happen."""
    model_path = Path(config.model_path)
    if model_path == DEFAULT_MODEL_PATH and not model_path.exists():
        raise ModelFileError(
            f"{model_path}: the shipped default model is not there; pass --model MODEL.onnx, "
            f"or make it: stlstm-train --model stlstm --preset edge --data SPEC --epochs N "
            f"--out runs/edge, then stlstm-export runs/edge/best.ckpt -o {model_path}"
        )
    model = self_tested(load_model(model_path, config.session, stream=config.loop.stream), note)
    dbc = SteeringDbc(config.can.dbc_path)
    model_bus_conversion(model, dbc, config.loop)  # refuse a model the bus cannot carry, first
    bus_config = bus_config_for(config.can)
    stop = stop or threading.Event()
    with contextlib.ExitStack() as stack:
        on_event = (lambda _level, text: note(text)) if note is not None else None
        source = stack.enter_context(open_source(config.source, model.contract, on_event))
        if note is not None and source.describe():
            note(f"{config.source.kind} {source.describe()}")
        logger = None
        if config.log.path is not None:
            logger = stack.enter_context(
                McapLogger(
                    config.log.path,
                    config.log,
                    on_error=_log_failed(config.log, stop),
                    can_db=dbc.db,
                    can_channel=str(bus_config.get("channel", "")),
                )
            )
            logger.add_metadata(
                METADATA_CONFIG,
                {**config.to_flat(), "json": config.to_json(), "can.resolved": str(bus_config)},
            )
            if source.metadata():
                logger.add_metadata(
                    METADATA_SOURCE, {"kind": config.source.kind, **source.metadata()}
                )
        # the bus owner: a process of its own holds the bus (what stops or kills this one
        # leaves it disengaged); started last, once nothing else can refuse the run (run_loop
        # has its last frames logged before it returns)
        period_s = 1.0 / model.contract.frame_rate_hz
        if bus_config.get("interface") == "virtual":  # an in-process bus: heard here only
            owner = start_in_process_owner(
                dbc, lambda: open_bus(bus_config), config.can, config.loop.envelope, period_s
            )
        else:
            owner = spawn_owner(
                dbc,
                bus_config,
                config.can,
                config.loop.envelope,
                period_s,
                config.loop.rt_priority,
                owner_cpus,
            )
        can_tx = stack.enter_context(owner)
        return run_loop(config.loop, source, model, can_tx, logger, stop)


def _log_failed(log: LogConfig, stop: threading.Event) -> Callable[[str], None]:
    """The logger's ``on_error``: say it once on stderr; stop the run if asked to."""

    def on_error(message: str) -> None:
        then = (
            "stopping the run (--stop-on-log-error)"
            if log.stop_on_error
            else "steering goes on without a log"
        )
        print(f"{PROG}: warning: logging stopped: {message}; {then}", file=sys.stderr, flush=True)
        if log.stop_on_error:
            stop.set()

    return on_error


@contextlib.contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """An event set by SIGINT, SIGTERM, SIGHUP, SIGQUIT, SIGUSR1, SIGUSR2 or SIGPIPE (a second
    signal interrupts at once): each ends the run the same way, disengaged."""
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    previous = {s: signal.signal(s, handler) for s in STOP_SIGNALS}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _note(text: str) -> None:
    print(f"{PROG}: {text}", file=sys.stderr, flush=True)


@entry_point(PROG, failures=(can.CanError,))
def main(argv: list[str] | None = None) -> int:
    """Parse, set up, run, print the summary; what stops it is one line with the status of
    its kind (``cliargs.entry_point``: a bad flag 2, a refused model or source 1, a second
    signal 130)."""
    args = build_parser().parse_args(argv)
    if args.list_cameras:
        cameras = list_cameras()
        print(format_camera_list(cameras) if cameras else f"{PROG}: {format_camera_list([])}")
        return 0 if cameras else EXIT_FAILURE
    if args.write_layout is not None:
        print(f"{PROG}: wrote {write_layout(args.write_layout, force=args.force)}")
        return 0
    config = config_from_args(args)
    with stop_on_signals() as stop:
        summary = run(config, stop, note=_note, owner_cpus=tuple(args.bus_owner_cpu))
    print(f"{PROG}: {summary.format()}")
    for warning in summary.warnings:
        print(f"{PROG}: warning: {warning}", file=sys.stderr)
    if summary.log is not None:
        print(f"{PROG}: log: {summary.log.format()}")
    if summary.error is not None:
        return fail(PROG, summary.error, EXIT_FAILURE)
    return 0


if __name__ == "__main__":
    sys.exit(main())
