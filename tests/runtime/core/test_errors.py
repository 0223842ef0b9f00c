"""One error base: every error class of the packages derives from StlstmError, and a command
reports one as one line with its exit status (``stlstm.runtime.core.errors``)."""

from __future__ import annotations

import ast
import io
from pathlib import Path

from stlstm.runtime.core.errors import EXIT_FAILURE, StlstmError, exit_with
from stlstm.runtime.hil import harness

ROOT = Path(__file__).resolve().parents[3]
PACKAGES = ("runtime", "export", "models")
# Exceptions that are not errors a user sees: control flow, caught where they are raised.
NOT_USER_ERRORS = {"EndOfSource"}  # sources.py: the end of a recording, not a failure


def _exception_classes() -> dict[str, tuple[str, list[str]]]:
    """{class name: (file, base names)} of every class in the packages (AST, no imports)."""
    out: dict[str, tuple[str, list[str]]] = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.ClassDef):
                    bases = [
                        b.id if isinstance(b, ast.Name) else ast.unparse(b) for b in node.bases
                    ]
                    out[node.name] = (str(path.relative_to(ROOT)), bases)
    return out


def test_every_error_class_derives_from_the_one_base():
    classes = _exception_classes()
    errors = {"StlstmError"}
    changed = True
    while changed:  # the StlstmError subclasses, through any depth of the packages' classes
        changed = False
        for name, (_, bases) in classes.items():
            if name not in errors and errors & set(bases):
                errors.add(name)
                changed = True
    builtin = {
        n
        for n, v in vars(__import__("builtins")).items()
        if isinstance(v, type) and issubclass(v, BaseException)
    }
    exceptions = {
        name for name, (_, bases) in classes.items() if name in errors or builtin & set(bases)
    }
    assert {"ContractError", "ExportFailed", "HilError", "TrainError"} <= errors  # seen at all
    outside = {name: classes[name][0] for name in exceptions - errors - NOT_USER_ERRORS}
    assert not outside, f"error classes outside StlstmError: {outside}"


def test_exit_with_prints_one_line_and_returns_the_status():
    class Refused(StlstmError):
        exit_status = 3

    out = io.StringIO()
    assert exit_with("stlstm-x", Refused("bad input\n  second line\n"), out) == 3
    assert out.getvalue() == "stlstm-x: error: bad input; second line\n"
    out = io.StringIO()
    assert exit_with("stlstm-x", StlstmError("plain"), out) == EXIT_FAILURE == 1
    assert out.getvalue() == "stlstm-x: error: plain\n"


def test_stlstm_hil_reports_a_missing_model_in_one_line(tmp_path, capsys):
    missing = tmp_path / "missing.onnx"
    rc = harness.main(["--model", str(missing), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == harness.EXIT_BENCH == 1  # the bench could not run: every command's 1
    assert err.startswith("stlstm-hil: error: ") and str(missing) in err
    assert err.count("\n") == 1 and "Traceback" not in err
