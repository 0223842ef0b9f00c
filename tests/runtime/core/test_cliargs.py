"""The shared command-line pieces: the onnxruntime session flags written once
(``add_session_args``), plain help text, the exit-status section."""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

import pytest

from stlstm.runtime import cli, replay
from stlstm.runtime.bench import cli as bench_cli
from stlstm.runtime.core.cliargs import (
    OneLineParser,
    add_session_args,
    plain_text,
    session_config_from_args,
)
from stlstm.runtime.core.config import SessionConfig
from stlstm.runtime.hil import harness

ROOT = Path(__file__).resolve().parents[3]


def test_the_session_flags_make_the_session_config():
    p = OneLineParser(prog="stlstm-x")
    add_session_args(p)
    default = session_config_from_args(p.parse_args([]))
    assert default == SessionConfig()
    given = session_config_from_args(p.parse_args(["--threads", "3", "--opt-level", "basic"]))
    assert (given.intra_op_threads, given.graph_optimization) == (3, "basic")
    for bad in (
        ["--threads", "-1"],
        ["--threads", "65"],
        ["--threads", "x"],
        ["--opt-level", "max"],
    ):
        with pytest.raises(SystemExit) as done:
            p.parse_args(bad)
        assert done.value.code == 2


@pytest.mark.parametrize(
    "parser",
    [cli.build_parser(), replay.build_parser(), bench_cli.build_parser(), harness.build_parser()],
    ids=["stlstm-run", "stlstm-replay", "stlstm-bench", "stlstm-hil"],
)
def test_every_onnxruntime_command_takes_the_same_threads_flag(parser):
    (threads,) = [a for a in parser._actions if "--threads" in a.option_strings]
    assert threads.type is not None and threads.type("64") == 64
    with pytest.raises(argparse.ArgumentTypeError, match=r"allowed an integer in \[0, 64\]"):
        threads.type("65")


def _threads_flags() -> list[str]:
    """Files of runtime/ and export/ that define a ``--threads`` flag themselves."""
    found = []
    for folder in ("runtime", "export"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if (
                    isinstance(node, ast.Call)
                    and getattr(node.func, "attr", "") == "add_argument"
                    and any(
                        isinstance(a, ast.Constant) and a.value == "--threads" for a in node.args
                    )
                ):
                    found.append(str(path.relative_to(ROOT)))
    return found


def test_threads_is_defined_once():
    assert _threads_flags() == ["runtime/core/cliargs.py"]


def test_plain_text_drops_rst_markup():
    assert (
        plain_text("see ``stlstm-replay LOG`` and :func:`entry_point`, :class:`~x.Y`")
        == "see stlstm-replay LOG and entry_point, x.Y"
    )
