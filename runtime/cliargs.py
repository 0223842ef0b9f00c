"""Command-line helpers shared by every stlstm command: one-line errors, ranged numbers, paths.

- :class:`OneLineParser`: an ``argparse.ArgumentParser`` whose errors are one line
  (``PROG: error: argument --rate: nan: allowed a number in [0, 1000] Hz``), exit status 2.
- :func:`ranged`: an argparse ``type=`` that parses a number and checks it against a
  :class:`stlstm.runtime.config.Range` (the same range the configuration dataclass checks), so
  NaN, infinities, negative, zero or absurd values are refused before any work.
- :func:`check_writable_file` / :func:`check_writable_dir`: an output path checked before the
  work starts (a folder where a file is wanted, a parent that is a file, a read-only place),
  as one :class:`OutputPathError` line.
"""

from __future__ import annotations

import argparse
import errno
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from stlstm.runtime.config import Range
from stlstm.runtime.errors import StlstmError, exit_with


class OutputPathError(StlstmError, OSError):
    """An output path that cannot be written (the message names it and why)."""


class OneLineParser(argparse.ArgumentParser):
    """argparse, with an error as one line on stderr (``--help`` shows the usage)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def ranged(allowed: Range) -> Callable[[str], float | int]:
    """An argparse ``type``: the text as a number within ``allowed`` (else a one-line error
    naming the value and the range)."""

    def parse(text: str) -> float | int:
        try:
            value: float | int = int(text) if allowed.integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: allowed {allowed}") from None
        if not allowed.contains(value):
            raise argparse.ArgumentTypeError(f"{text}: allowed {allowed}")
        return value

    parse.__name__ = "number"  # argparse names the type in some messages
    return parse


def check_writable_file(path: str | Path, what: str = "output") -> Path:
    """Raise OutputPathError unless ``path`` can be written as a file; leaves no trace.

    Really tries (permission bits say little to root, nothing about a read-only mount): an
    existing file is opened for appending (not truncated), a new one created and removed.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputPathError(f"{path}: is a folder; the {what} needs a file name")
    try:
        if path.exists():
            with open(path, "ab"):
                pass
        else:
            _make_parents(path.parent)
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            os.close(fd)
            path.unlink()
    except OSError as exc:
        raise OutputPathError(f"{path}: cannot write the {what}: {_why(exc)}") from None
    return path


def check_writable_dir(path: str | Path, what: str = "output folder") -> Path:
    """Raise OutputPathError unless ``path`` is (or is now made) a folder we can write into
    (a probe file is created in it and removed)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputPathError(f"{path}: exists and is not a folder ({what})")
    try:
        _make_parents(path)
        fd, probe = tempfile.mkstemp(prefix=".write-check-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputPathError(f"{path}: cannot write into the {what}: {_why(exc)}") from None
    return path


def _make_parents(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise NotADirectoryError(errno.ENOTDIR, f"{folder} is not a folder") from None


def _why(exc: OSError) -> str:
    return exc.strerror or str(exc)


def fail(prog: str, message: str) -> int:
    """``exit_with`` for a message that is not an exception of ours (a summary's error, a
    python-can error's text): one line on stderr, the exit status 2."""
    return exit_with(prog, StlstmError(message))
