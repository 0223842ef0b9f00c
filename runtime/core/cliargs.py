"""Command-line helpers shared by every stlstm command: the entry-point wrapper, one-line
errors, plain help ending with the exit statuses, ranged numbers, paths.

- :func:`entry_point`: the one wrapper that runs every command's ``main`` (pyproject's
  ``[project.scripts]``): an error of ours is one line with the status its kind carries
  (``stlstm.runtime.core.errors``: 0 done, 1 could not start / bad input / failed, 2 usage,
  3 a check failed, 130 interrupted), as is an ``OSError`` (a file: 1) or a Ctrl-C (130).
- :class:`OneLineParser`: an ``argparse.ArgumentParser`` whose errors are one line
  (``PROG: error: argument --rate: nan: allowed a number in [0, 1000] Hz``), exit status 2,
  and whose ``--help`` is plain text (no RST markup) ending with the exit-status section.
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
import functools
import os
import re
import sys
import tempfile
import textwrap
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NoReturn, ParamSpec

from .config import GRAPH_OPT_LEVELS, THREADS, Range, SessionConfig
from .contract import package_version
from .errors import (
    EXIT_CHECK_FAILED,
    EXIT_FAILURE,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_STATUSES,
    EXIT_USAGE,
    StlstmError,
    exit_with,
)

__all__ = ["EXIT_CHECK_FAILED", "EXIT_FAILURE", "EXIT_INTERRUPTED", "EXIT_OK", "EXIT_USAGE"]

P = ParamSpec("P")
# The statuses every command can exit with (a command that checks adds EXIT_CHECK_FAILED).
COMMON_STATUSES = (EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED)
HELP_WIDTH = 79  # the exit-status section's lines (argparse wraps the rest to the terminal)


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


_RST_LITERAL = re.compile(r"``([^`]+)``")
_RST_ROLE = re.compile(r":(?:func|data|class|mod|meth|attr|obj):`~?([^`]+)`")


def plain_text(text: str) -> str:
    """``text`` without reStructuredText markup (````x````, ``:func:`x```), as help shows it."""
    return _RST_ROLE.sub(r"\1", _RST_LITERAL.sub(r"\1", text))


def exit_status_text(
    meanings: Mapping[int, str] | None = None, statuses: tuple[int, ...] = COMMON_STATUSES
) -> str:
    """The ``exit status:`` section every ``--help`` ends with: each of ``statuses`` with its
    meaning (``meanings`` says a command's own words for some, e.g. what "done" is)."""
    meanings = dict(meanings or {})
    codes = sorted(set(statuses) | set(meanings))
    lines = [
        textwrap.fill(
            meanings.get(code, EXIT_STATUSES.get(code, "")),
            width=HELP_WIDTH,
            initial_indent=f"  {code:<4}",
            subsequent_indent=" " * 6,
        )
        for code in codes
    ]
    return "exit status:\n" + "\n".join(lines)


class OneLineParser(argparse.ArgumentParser):
    """argparse, with an error as one line on stderr (``--help`` shows the usage), help as
    plain text with every default (:class:`DefaultsHelpFormatter`), ending with the exit
    statuses (``exit_statuses``: a command's own words for some, e.g. ``{3: "a check
    failed"}``; every command has 0, 1, 2 and 130)."""

    def __init__(
        self, *args: Any, exit_statuses: Mapping[int, str] | None = None, **kwargs: Any
    ) -> None:
        kwargs.setdefault("formatter_class", DefaultsHelpFormatter)
        super().__init__(*args, **kwargs)
        self.exit_statuses = dict(exit_statuses or {})

    def format_help(self) -> str:
        text = plain_text(super().format_help()).rstrip("\n")
        return f"{text}\n\n{exit_status_text(self.exit_statuses)}\n"

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see --help)\n")


def entry_point(
    prog: str, *, failures: tuple[type[BaseException], ...] = ()
) -> Callable[[Callable[P, int]], Callable[P, int]]:
    """Decorate a command's ``main(argv) -> status`` as the one way every command is run.

    ``main`` parses (argparse's exit: its status, 0 for ``--help``/``--version``, 2 a usage
    error already said in one line) and does the work; what stops it becomes one line and the
    status of the policy (``stlstm.runtime.core.errors``): a :class:`StlstmError` its kind's,
    an ``OSError`` (a file the command reads or writes) 1, an exception of ``failures`` (a
    library's own error type, e.g. ``can.CanError``) 1, a Ctrl-C 130."""

    def wrap(main: Callable[P, int]) -> Callable[P, int]:
        @functools.wraps(main)
        def run(*args: P.args, **kwargs: P.kwargs) -> int:
            return run_main(prog, lambda: main(*args, **kwargs), failures)

        return run

    return wrap


def run_main(
    prog: str, work: Callable[[], int], failures: tuple[type[BaseException], ...] = ()
) -> int:
    """Run ``work()`` (a command's main, its arguments bound) under the exit-status policy
    (:func:`entry_point`); its status."""
    try:
        return int(work() or EXIT_OK)
    except SystemExit as exc:  # argparse: --help / --version (0) or a usage error (2, said)
        if exc.code is None or isinstance(exc.code, int):
            return int(exc.code or EXIT_OK)
        return fail(prog, str(exc.code), EXIT_FAILURE)
    except StlstmError as exc:
        return exit_with(prog, exc)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except OSError as exc:  # a file it reads or writes: named, with the system's reason
        where = f"{exc.filename}: " if exc.filename else ""
        return fail(prog, f"{where}{exc.strerror or exc}", EXIT_FAILURE)
    except failures as exc:
        return fail(prog, f"{type(exc).__name__}: {exc}", EXIT_FAILURE)


THREADS_HELP = "onnxruntime intra-op threads (0: onnxruntime's default)"


def add_session_args(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    *,
    threads_default: int | None = SessionConfig.intra_op_threads,
    threads_help: str = THREADS_HELP,
    opt_level: bool = True,
    tail_thread: bool = False,
) -> None:
    """The onnxruntime session flags, written once: ``--threads`` (intra-op threads, in the
    configuration's range ``config.THREADS``), with ``opt_level`` ``--opt-level`` (the graph
    optimisation level) and with ``tail_thread`` ``--tail-thread`` (the streaming tail's
    frame-only part on its own thread). :func:`session_config_from_args` makes the
    :class:`SessionConfig` from them."""
    parser.add_argument(
        "--threads", type=ranged(THREADS), default=threads_default, metavar="N", help=threads_help
    )
    if opt_level:
        parser.add_argument(
            "--opt-level",
            choices=GRAPH_OPT_LEVELS,
            default=SessionConfig.graph_optimization,
            help="onnxruntime graph optimisation level",
        )
    if tail_thread:
        parser.add_argument(
            "--tail-thread",
            action="store_true",
            help="run the streaming tail's frame-only part (column 1 of the next windows) on a "
            "thread of its own, beside the rest of the tail and the next head; stopped and run "
            "inline when the next tail needs it first",
        )


def session_config_from_args(args: argparse.Namespace, **fields: Any) -> SessionConfig:
    """The :class:`SessionConfig` of :func:`add_session_args`'s flags (``fields``: others)."""
    given: dict[str, Any] = {"intra_op_threads": args.threads}
    if hasattr(args, "opt_level"):
        given["graph_optimization"] = args.opt_level
    if getattr(args, "tail_thread", False):
        given["tail_thread"] = True
    return SessionConfig(**{**given, **fields})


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


def fail(prog: str, message: str, status: int = EXIT_FAILURE) -> int:
    """``exit_with`` for a message that is not an exception of ours (a summary's error, a
    python-can error's text): one line on stderr; returns ``status`` (default 1)."""
    exit_with(prog, StlstmError(message))
    return status
