"""Command-line helpers shared by every stlstm command: one-line errors, ranged numbers, paths.

- :class:`OneLineParser`: an ``argparse.ArgumentParser`` whose errors are one line
  (``PROG: error: argument --rate: nan: allowed a number in [0, 1000] Hz``), exit status 2.
- :func:`ranged`: an argparse ``type=`` that parses a number and checks it against a
  :class:`stlstm.runtime.core.config.Range` (the same range the configuration dataclass checks), so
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

from .config import Range
from .contract import package_version
from .errors import EXIT_ERROR, StlstmError, exit_with

EXIT_FAILURE = 1  # the work could not start or failed (the message says why)
EXIT_USAGE = 2  # a bad flag or value (argparse's own status)


class OutputPathError(StlstmError, OSError):
    """An output path that cannot be written (the message names it and why)."""


class DefaultsHelpFormatter(argparse.RawDescriptionHelpFormatter):
    """``--help`` with every flag's default (``(default: 2)``) unless its help says it already
    or there is none to say (no default, a plain switch); descriptions keep their line breaks."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if "%(default)" in text or "default:" in text or "(default " in text:
            return text
        if (
            default is None
            or default is False
            or default is argparse.SUPPRESS
            or action.nargs == 0
            or (isinstance(default, (list, tuple)) and not default)
        ):
            return text
        return f"{text} (default: %(default)s)" if text else "(default: %(default)s)"


def help_formatter() -> type[argparse.HelpFormatter]:
    """The help formatter of every stlstm command (a ``formatter_class``)."""
    return DefaultsHelpFormatter


def add_version(parser: argparse.ArgumentParser) -> None:
    """``--version``: ``PROG stlstm X.Y.Z`` (the installed package's version)."""
    parser.add_argument(
        "--version",
        action="version",
        version=f"%(prog)s (stlstm {package_version()})",
        help="print the version and exit",
    )


class OneLineParser(argparse.ArgumentParser):
    """argparse, with an error as one line on stderr (``--help`` shows the usage)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see --help)\n")


def key_value(text: str) -> tuple[str, str]:
    """An argparse ``type``: ``KEY=VALUE`` as ``(KEY, VALUE)``; KEY a python identifier (a
    backend option name, as python-can's ``--bus-kwargs`` takes them)."""
    key, sep, value = text.partition("=")
    key = key.strip().replace("-", "_")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected KEY=VALUE (KEY a name such as receive_own_messages)"
        )
    return key, value


def path_arg(text: str) -> Path:
    """An argparse ``type``: a path that is not empty (``Path("")`` is the current folder: an
    empty ``--out`` would write there)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("empty path")
    return Path(text)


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


def fail(prog: str, message: str, status: int = EXIT_ERROR) -> int:
    """``exit_with`` for a message that is not an exception of ours (a summary's error, a
    python-can error's text): one line on stderr; returns ``status`` (default 2)."""
    exit_with(prog, StlstmError(message))
    return status
