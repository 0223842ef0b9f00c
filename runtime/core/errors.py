"""The one error base of stlstm: every error a command reports to its user derives from it.

python-can's habit (``can.CanError``): each command's ``main`` catches :class:`StlstmError`
and prints its one line (:func:`exit_with`), instead of keeping its own tuple of error types.
The subclasses keep their builtin bases too (``ValueError`` for bad input, ``RuntimeError`` for
a failure of something outside), so code that catches those still works.
"""

from __future__ import annotations

import sys
from typing import TextIO

EXIT_ERROR = 2  # the exit status of a command stopped by an error (argparse's, for bad usage)


class StlstmError(Exception):
    """Base of every stlstm error whose message is the one line a user sees.

    ``exit_status``: what the command exits with when this error stops it.
    """

    exit_status: int = EXIT_ERROR


def exit_with(prog: str, exc: StlstmError, stream: TextIO | None = None) -> int:
    """Print ``<prog>: error: <message>`` as one line (to stderr); return the exit status."""
    message = "; ".join(line.strip() for line in str(exc).splitlines() if line.strip())
    print(f"{prog}: error: {message or type(exc).__name__}", file=stream or sys.stderr)
    return exc.exit_status
