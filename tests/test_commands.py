"""Every installed command under one exit-status policy (``stlstm.runtime.core.errors``), run
by one wrapper (``cliargs.entry_point``): a missing input file is the same status from each,
and each ``--help`` is plain text ending with the exit-status section."""

from __future__ import annotations

import importlib
import importlib.metadata
import io
import re
from pathlib import Path

import pytest

from stlstm.runtime.core.cliargs import (
    EXIT_CHECK_FAILED,
    EXIT_FAILURE,
    EXIT_INTERRUPTED,
    EXIT_USAGE,
    OneLineParser,
    entry_point,
    exit_status_text,
)
from stlstm.runtime.core.errors import EXIT_STATUSES, CheckFailed, StlstmError, UsageError

SCRIPTS = {
    e.name: e
    for e in importlib.metadata.distribution("stlstm").entry_points
    if e.group == "console_scripts"
}
TORCH_SIDE = ("stlstm.models.", "stlstm.export.")
# The command module each torch-side launcher (models/launch.py, export/launch.py) runs.
LAUNCHED = {
    "stlstm-train": "stlstm.models.train",
    "stlstm-eval": "stlstm.models.evaluate",
    "stlstm-models": "stlstm.models.summary",
    "stlstm-loader-bench": "stlstm.models.loader",
    "stlstm-data": "stlstm.models.describe",
    "stlstm-export": "stlstm.export.cli",
}


def _param(name: str):
    torch = SCRIPTS[name].value.startswith(TORCH_SIDE)
    return pytest.param(name, marks=[pytest.mark.torch] if torch else [])


def test_every_command_is_listed_here():
    assert set(SCRIPTS) == {
        "stlstm-run",
        "stlstm-replay",
        "stlstm-log",
        "stlstm-bench",
        "stlstm-hil",
        *LAUNCHED,
    }


@pytest.mark.parametrize("name", [_param(n) for n in sorted(SCRIPTS)])
def test_every_command_runs_through_the_one_wrapper(name):
    target = SCRIPTS[name].value
    module = LAUNCHED.get(name, target.split(":")[0])
    main = importlib.import_module(module).main
    assert getattr(main, "__wrapped__", None) is not None, f"{module}.main: not entry_point's"


def _missing_input_argv(tmp: Path) -> dict[str, list[str]]:
    """Each command given one input file that is not there (and nothing else wrong)."""
    gone = tmp / "missing"
    return {
        "stlstm-run": ["--model", f"{gone}.onnx", "--no-mcap", "--can-interface", "virtual"],
        "stlstm-replay": [f"{gone}.mcap"],
        "stlstm-log": ["recover", f"{gone}.mcap", str(tmp / "out.mcap")],
        "stlstm-bench": ["--model", f"{gone}.onnx"],
        "stlstm-hil": ["--model", f"{gone}.onnx", "--out", str(tmp / "hil")],
        "stlstm-export": [f"{gone}.ckpt", "-o", str(tmp / "m.onnx")],
        "stlstm-eval": [f"{gone}.ckpt", "--data", "synthetic:16"],
        "stlstm-data": [f"udacity:{gone}"],
    }


@pytest.mark.parametrize("name", [_param(n) for n in sorted(_missing_input_argv(Path("x")))])
def test_a_missing_input_file_is_status_1_and_one_line_from_every_command(name, tmp_path, capsys):
    argv = _missing_input_argv(tmp_path)[name]
    rc = SCRIPTS[name].load()(argv)
    err = capsys.readouterr().err
    assert rc == EXIT_FAILURE, err
    assert err.startswith(f"{name}: error: ") and str(tmp_path / "missing") in err, err
    assert err.count("\n") == 1 and "Traceback" not in err


_RST = re.compile(r"``|:(func|data|class|mod|meth|attr|obj):`")


@pytest.mark.parametrize("name", [_param(n) for n in sorted(SCRIPTS)])
def test_every_help_is_plain_text_ending_with_the_exit_statuses(name, capsys):
    assert SCRIPTS[name].load()(["--help"]) == 0
    text = capsys.readouterr().out
    assert not _RST.search(text), _RST.search(text)
    head, sep, section = text.rpartition("\nexit status:\n")
    assert sep and head.startswith("usage: "), text[-400:]
    codes = [int(line.split()[0]) for line in section.splitlines() if line[2:3].isdigit()]
    assert {0, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED} <= set(codes)
    assert codes == sorted(codes) and all(len(line) <= 79 for line in section.splitlines())


def test_the_statuses_of_the_policy():
    assert (
        (StlstmError.exit_status, UsageError.exit_status, CheckFailed.exit_status)
        == (EXIT_FAILURE, EXIT_USAGE, EXIT_CHECK_FAILED)
        == (1, 2, 3)
    )
    assert EXIT_INTERRUPTED == 130 and set(EXIT_STATUSES) == {0, 1, 2, 3, 130}
    text = exit_status_text({0: "the run ended"})
    assert text.splitlines()[:2] == ["exit status:", "  0   the run ended"]
    assert "  3 " not in text  # only a command that checks has 3


def test_the_wrapper_maps_each_kind_to_its_status(capsys):
    def command(raised: BaseException):
        @entry_point("stlstm-x", failures=(LookupError,))
        def main(argv: list[str] | None = None) -> int:
            raise raised

        return main

    cases = [
        (StlstmError("refused\n  why"), 1, "stlstm-x: error: refused; why\n"),
        (UsageError("--a and --b"), 2, "stlstm-x: error: --a and --b\n"),
        (CheckFailed("2 checks failed"), 3, "stlstm-x: error: 2 checks failed\n"),
        (
            FileNotFoundError(2, "No such file or directory", "/x/y"),
            1,
            "stlstm-x: error: /x/y: No such file or directory\n",
        ),
        (KeyError("k"), 1, "stlstm-x: error: KeyError: 'k'\n"),
        (KeyboardInterrupt(), 130, "stlstm-x: interrupted\n"),
        (SystemExit(2), 2, ""),
        (SystemExit(None), 0, ""),
    ]
    for raised, status, err in cases:
        assert command(raised)([]) == status, raised
        assert capsys.readouterr().err == err
    with pytest.raises(ZeroDivisionError):  # a bug is not hidden
        command(ZeroDivisionError())([])


def test_a_parse_error_is_one_line_and_usage(capsys):
    p = OneLineParser(prog="stlstm-x")
    p.add_argument("--n", type=int)
    with pytest.raises(SystemExit) as done:
        p.parse_args(["--n", "x"])
    assert done.value.code == EXIT_USAGE
    assert capsys.readouterr().err.count("\n") == 1
    out = io.StringIO()
    p.print_help(out)
    assert out.getvalue().rstrip().endswith("130 interrupted (Ctrl-C)")
