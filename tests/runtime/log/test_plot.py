"""``stlstm-log plot``: a real run's log drawn as PNG, its series counted against the log, and
the one line an edge install (no matplotlib) gets."""

from __future__ import annotations

import subprocess
import sys

import pytest

from stlstm.runtime.log import cli as log_cli
from stlstm.runtime.log.reader import read_log
from tests.log_fixtures import write_run_log


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    return write_run_log(tmp_path_factory.mktemp("plot"), frames=30)


def test_plot_draws_a_run_with_every_series_from_the_log(run_log, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from matplotlib.image import imread

    from stlstm.runtime.log.plot import plot_run

    out, series = plot_run(run_log, tmp_path / "run.png")
    assert imread(out).shape[:2] == (900, 1000)
    log = read_log(run_log, skip_topics={"/camera/image", "/model/input"})
    assert len(series.command_t) == len(log.topic("/control/command"))
    assert len(series.bus_deg) == len(log.topic("/can/STEERING_CMD"))
    assert len(series.state) == len(log.topic("/status"))
    assert len(series.latency_ms) == len(log.topic("/timing"))
    assert series.output_deg == [
        m["steering_deg"] for m in log.topic("/model/output") if m["steering_deg"] is not None
    ]
    assert series.command_t == sorted(series.command_t) and series.command_t[0] >= 0
    assert series.clamp_deg == 300  # the run's --max-angle-deg
    assert log_cli.main(["plot", str(run_log), "-o", str(tmp_path / "cli.png")]) == 0
    said = capsys.readouterr().out
    assert f"wrote {tmp_path / 'cli.png'}" in said and "30 frames timed" in said


def test_default_output_is_beside_the_log_and_a_bad_log_is_one_line(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not mcap")
    assert log_cli.main(["plot", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "no MCAP magic" in err and err.count("\n") == 1
    assert not (tmp_path / "x.png").exists()


def test_without_matplotlib_it_says_so_in_one_line(run_log, tmp_path):
    code = (
        "import sys; sys.modules['matplotlib'] = None\n"
        "from stlstm.runtime.log import cli\n"
        f"sys.exit(cli.main(['plot', {str(run_log)!r}, '-o', {str(tmp_path / 'p.png')!r}]))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 1
    assert done.stderr.count("\n") == 1 and "matplotlib is not installed" in done.stderr
    assert not (tmp_path / "p.png").exists()
