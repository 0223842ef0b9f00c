"""The one error base of stlstm and the one exit-status policy of its commands.

python-can's habit (``can.CanError``): every error a command reports derives from
:class:`StlstmError`, and the one wrapper that runs every entry point
(:func:`stlstm.runtime.core.cliargs.entry_point`) prints it as one line (:func:`exit_with`)
and exits with the status the error's kind carries. The subclasses keep their builtin bases too
(``ValueError`` for bad input, ``RuntimeError`` for a failure of something outside), so code
that catches those still works.

The policy (:data:`EXIT_STATUSES`; every ``--help`` ends with it, ``docs/commands.md``):

- 0: done as asked (a run that ended as asked, on its own, at its limit or on the first
  SIGINT/SIGTERM, which is a clean stop, not an interruption);
- 1: it could not start or it failed: bad input (a missing, unreadable or refused file, model,
  data set or output path), a device or bus that is not there, an error while working;
- 2: a usage error: a bad flag or value, flags that do not go together (with each other, the
  model or the DBC); argparse's own status;
- 3: the command worked to the end and its check says no (a HIL check failed, a replay
  differs beyond ``--tol-deg``, an export's parity or INT8 accuracy gate refused);
- 130: interrupted (a KeyboardInterrupt: Ctrl-C, or stlstm-run's second signal), 128 + SIGINT
  as the shells report it.
"""

from __future__ import annotations

import os
import stat
import sys
from pathlib import Path
from typing import TextIO

EXIT_OK = 0
EXIT_FAILURE = 1  # it could not start (bad input, a device not there) or failed while working
EXIT_USAGE = 2  # a bad flag or value, flags that do not go together (argparse's own status)
EXIT_CHECK_FAILED = 3  # it worked to the end and its check says no
EXIT_INTERRUPTED = 130  # 128 + SIGINT: a KeyboardInterrupt

# What each status means, as every command's --help ends (cliargs.exit_status_epilog).
EXIT_STATUSES: dict[int, str] = {
    EXIT_OK: "done as asked",
    EXIT_FAILURE: "it could not start or it failed: bad input (a missing, unreadable or "
    "refused file), a device or bus not there, an error while working",
    EXIT_USAGE: "a usage error: a bad flag or value, or flags that do not go together",
    EXIT_CHECK_FAILED: "it worked to the end and its check failed",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C)",
}


class StlstmError(Exception):
    """Base of every stlstm error whose message is the one line a user sees.

    ``exit_status``: what the command exits with when this error stops it (a kind of error
    carries its status: :class:`UsageError` 2, :class:`CheckFailed` 3, every other 1).
    """

    exit_status: int = EXIT_FAILURE


class UsageError(StlstmError, ValueError):
    """Flags or values that do not go together (exit status 2, as argparse's own errors)."""

    exit_status = EXIT_USAGE


class CheckFailed(StlstmError):
    """The command worked to the end and the check it exists for failed (exit status 3)."""

    exit_status = EXIT_CHECK_FAILED


def one_line(text: str) -> str:
    """``text``'s non-empty lines joined with ``; `` (a message as the one line it is shown)."""
    return "; ".join(line.strip() for line in text.splitlines() if line.strip())


def exit_with(prog: str, exc: StlstmError, stream: TextIO | None = None) -> int:
    """Print ``<prog>: error: <message>`` as one line (to stderr); return the exit status."""
    print(f"{prog}: error: {one_line(str(exc)) or type(exc).__name__}", file=stream or sys.stderr)
    return exc.exit_status


_KINDS = (
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISDIR, "a directory"),
)


def not_a_regular_file(path: str | Path) -> str | None:
    """Why ``path`` is not a regular file ("not a regular file (a FIFO)"), None when it is
    one or does not exist (opening it then says what is wrong). Checked before opening: an
    ``open`` of a FIFO waits for its other end forever."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None
    if stat.S_ISREG(mode):
        return None
    kind = next((name for test, name in _KINDS if test(mode)), "not a file")
    return f"not a regular file ({kind})"
