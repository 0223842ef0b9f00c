"""The torch side's installed commands (``models/launch.py``, ``export/launch.py``): on an edge
install without torch each says so in one line; with torch each is the command itself. Runs in
both installs (``make test`` and ``make test-edge``), so each branch is exercised by one of them."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import distribution
from importlib.util import find_spec
from pathlib import Path

import pytest

from stlstm.export import launch as export_launch
from stlstm.models import launch

HAS_TORCH = find_spec("torch") is not None
ENTRIES = {
    "stlstm-train": launch.train,
    "stlstm-eval": launch.evaluate,
    "stlstm-models": launch.summary,
    "stlstm-loader-bench": launch.loader_bench,
    "stlstm-data": launch.data,
    "stlstm-export": export_launch.main,
}


def _missing(name: str):
    def load():
        raise ModuleNotFoundError(f"No module named '{name}'", name=name)

    return load


def test_a_missing_training_library_is_one_line_naming_it_and_the_install(capsys):
    assert launch.launch("stlstm-x", _missing("torch.nn"), []) == 1  # cannot start
    err = capsys.readouterr().err
    assert err.startswith("stlstm-x: error: needs torch, which this install lacks")
    assert "pip install 'stlstm[train]'" in err and err.count("\n") == 1


def test_any_other_missing_module_is_a_bug_and_not_hidden():
    with pytest.raises(ModuleNotFoundError, match="cv2"):
        launch.launch("stlstm-x", _missing("cv2"), [])


def test_every_torch_side_command_is_installed_through_a_launcher():
    scripts = {
        ep.name: ep.value
        for ep in distribution("stlstm").entry_points
        if ep.group == "console_scripts"
    }  # as installed (pyproject's [project.scripts])
    torch_side = {
        name: target
        for name, target in scripts.items()
        if target.startswith(("stlstm.models.", "stlstm.export."))
    }
    assert set(ENTRIES) <= set(torch_side)
    direct = {n: t for n, t in torch_side.items() if t.split(":")[0].split(".")[-1] != "launch"}
    assert not direct, f"import torch before main runs (a traceback on an edge install): {direct}"


# stlstm-data reads data sets with the runtime's loaders and numpy only: it runs on an edge install
NEEDS_NO_TORCH = {"stlstm-data"}


@pytest.mark.parametrize("prog", sorted(ENTRIES))
def test_each_command_runs_with_torch_or_says_it_needs_it(prog, capsys):
    if HAS_TORCH or prog in NEEDS_NO_TORCH:
        rc: object
        try:  # --help: argparse exits, or a main that catches its parser's exit returns 0
            rc = ENTRIES[prog](["--help"])
        except SystemExit as exit_:
            rc = exit_.code
        assert rc == 0 and capsys.readouterr().out.startswith("usage: ")
    else:
        assert ENTRIES[prog](["--help"]) == 1
        assert capsys.readouterr().err.startswith(f"{prog}: error: needs torch")


@pytest.mark.skipif(HAS_TORCH, reason="the edge install's check (make test-edge): torch is here")
def test_the_installed_stlstm_train_script_says_it_needs_torch():
    script = Path(sys.executable).parent / "stlstm-train"
    done = subprocess.run(
        [str(script), "--help"], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 1, done.stderr
    assert (
        done.stderr.startswith("stlstm-train: error: needs torch")
        and "Traceback" not in done.stderr
    )
