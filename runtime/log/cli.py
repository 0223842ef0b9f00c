"""stlstm-log: what to do with a run log besides replaying it.

    stlstm-log recover logs/run-...-000.mcap recovered.mcap  # a killed run's log, made whole
    stlstm-log candump logs/run-...-000.mcap drive.log       # its CAN frames for canplayer
    stlstm-log layout stlstm-layout.json                     # the Foxglove / Lichtblick layout
    stlstm-log plot logs/run-...-000.mcap -o run.png         # steering, latency, state, faults

Exit status (``stlstm.runtime.core.errors``): 0 done, 1 the work failed (a file missing or
not MCAP, an output that exists or cannot be written: one line on stderr), 2 a usage error,
3 (recover) the recovered file was written but damaged data had to be skipped: what was lost
is said.
"""

from __future__ import annotations

import argparse
import sys

from ..core.cliargs import OneLineParser, add_version, entry_point, help_formatter
from ..core.errors import EXIT_CHECK_FAILED
from .candump import export_candump
from .layout import write_layout
from .recover import recover

PROG = "stlstm-log"


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog=PROG,
        description="What to do with a run log besides replaying "
        "it: recover a killed run's log,\nexport its CAN frames as a candump "
        "log, write the Foxglove / Lichtblick layout.",
        formatter_class=help_formatter(),
        exit_statuses={
            EXIT_CHECK_FAILED: "recover wrote the file but had to skip damaged data "
            "(what was lost is said)"
        },
    )
    add_version(p)
    sub = p.add_subparsers(
        dest="command", required=True, metavar="COMMAND", parser_class=OneLineParser
    )
    rec = sub.add_parser(
        "recover",
        help="rewrite a log cut short (killed run, full disk) into a valid indexed MCAP file",
        formatter_class=help_formatter(),
        description="Copy every complete record of LOG (schemas, channels, metadata, "
        "messages) into OUT, a new chunked and indexed MCAP file that mcap's make_reader, "
        "Foxglove and Lichtblick open; print how many messages and seconds it kept. Damage "
        "inside LOG is stepped over: the copy goes on at the next valid chunk and says what "
        "it skipped (exit status 3).",
    )
    rec.add_argument("log", metavar="LOG", help="the MCAP file to recover (left untouched)")
    rec.add_argument("out", metavar="OUT", help="the recovered file (must not exist)")
    dump = sub.add_parser(
        "candump",
        help="write the run's CAN frames as a candump -L log (canplayer, python -m can.player)",
        formatter_class=help_formatter(),
        description="Write every frame of LOG's /can/tx, at its send time, into OUT in the "
        "candump -L format (python-can's CanutilsLogWriter).",
    )
    dump.add_argument("log", metavar="LOG", help="an MCAP file written by stlstm-run")
    dump.add_argument("out", metavar="OUT", help="the candump log to write (must not exist)")
    dump.add_argument(
        "--channel",
        metavar="NAME",
        default=None,
        help="write every frame on this channel (default: the channel each frame was sent on)",
    )
    lay = sub.add_parser(
        "layout",
        help="write the Foxglove / Lichtblick layout for run logs",
        formatter_class=help_formatter(),
        description="Write the layout (camera, model input, steering plot with the clamp, "
        "envelope state, decoded CAN, latency, log) as JSON; import it in Foxglove or "
        "Lichtblick with Layouts > Import from file.",
    )
    lay.add_argument(
        "out",
        metavar="FILE",
        help="the layout file to write (.json; an existing file is refused without --force)",
    )
    lay.add_argument("--force", action="store_true", help="replace an existing FILE")
    plot = sub.add_parser(
        "plot",
        help="draw a run: steering, latency, state and faults over time (PNG)",
        formatter_class=help_formatter(),
        description="Draw LOG on one time axis: the model output, the envelope command and "
        "the angle decoded off the bus; latency per frame; the envelope state; the fault "
        "bits. Needs matplotlib (the train extra).",
    )
    plot.add_argument("log", metavar="LOG", help="an MCAP file written by stlstm-run")
    plot.add_argument(
        "-o",
        "--output",
        metavar="FILE.png",
        default=None,
        help="the picture to write (default: LOG with .png)",
    )
    return p


@entry_point(PROG)
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "recover":
        result = recover(args.log, args.out)
        print(f"{PROG}: {result.format()}")
        if not result.complete:
            return EXIT_CHECK_FAILED
    elif args.command == "candump":
        print(f"{PROG}: {export_candump(args.log, args.out, args.channel).format()}")
    elif args.command == "plot":
        from .plot import plot_run

        out, series = plot_run(args.log, args.output)
        print(
            f"{PROG}: wrote {out} ({len(series.command_t)} commands, "
            f"{len(series.latency_ms)} frames timed)"
        )
    else:
        print(f"{PROG}: wrote {write_layout(args.out, force=args.force)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
