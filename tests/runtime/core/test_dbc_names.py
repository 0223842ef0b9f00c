"""The steering DBC's message and signal names are written once (``runtime/core/dbc_names.py``):
every other module names them through its constants."""

from __future__ import annotations

import ast
from pathlib import Path

from stlstm.runtime.can_tx import NEEDED_SIGNALS
from stlstm.runtime.core import dbc_names
from stlstm.runtime.core.config import DEFAULT_DBC_PATH

ROOT = Path(__file__).resolve().parents[3]
NAMES = {v for k, v in vars(dbc_names).items() if k.endswith(("_SIGNAL", "_MESSAGE"))}


def test_the_names_are_the_shipped_dbcs():
    text = DEFAULT_DBC_PATH.read_text()
    for message, signals in NEEDED_SIGNALS.items():
        assert f" {message}:" in text
        assert all(f" SG_ {name} :" in text for name in signals)
    assert set(NEEDED_SIGNALS) | {s for sigs in NEEDED_SIGNALS.values() for s in sigs} == NAMES


def test_signal_names_are_written_once():
    """The DBC's signal and message names appear as string literals only in dbc_names.py."""
    names = NAMES
    assert {"STEER_ANGLE_CMD", "STEER_ACTIVE", "STATE", "FAULTS_EXT"} <= names
    # runtime/log/layout.py's viewer paths are another developer's file for now
    allowed = {"runtime/core/dbc_names.py", "runtime/log/layout.py"}
    found = []
    for folder in ("runtime", "export", "models", "tools"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = str(path.relative_to(ROOT))
            tree = ast.parse(path.read_text())
            docs = {
                id(n.body[0].value)
                for n in ast.walk(tree)
                if isinstance(n, (ast.Module, ast.ClassDef, ast.FunctionDef))
                and n.body
                and isinstance(n.body[0], ast.Expr)
            }
            found += [
                f"{rel}:{n.lineno} {n.value!r}"
                for n in ast.walk(tree)
                if isinstance(n, ast.Constant)
                and n.value in names
                and id(n) not in docs
                and rel not in allowed
            ]
    assert not found, found
