"""stlstm-data: the figures a loader's output gives, as text, JSON and a plot."""

from __future__ import annotations

import json
import math
from importlib.util import find_spec
from pathlib import Path

import numpy as np
import pytest

from stlstm.models.describe import describe, main
from stlstm.runtime.data.spec import load_drives
from tests.fixtures_data import ch2_angle_rad, write_ch2_fixture, write_udacity_fixture


def test_json_figures_of_a_ch2_fixture(tmp_path: Path, capsys) -> None:
    root = write_ch2_fixture(tmp_path / "ch2", n_frames=40, size_wh=(640, 480), gap_at=25)
    out = tmp_path / "data.json"
    assert main([f"udacity-ch2:{root}", "--json", str(out)]) == 0
    f = json.loads(out.read_text())
    labels = np.degrees([ch2_angle_rad(i) for i in range(40)])
    assert (f["frames"], f["drives"], f["clips"]) == (40, 2, 23 + 13)  # 25 + 15 frames
    assert (f["quantity"], f["unit"], f["sign"]) == ("steering_wheel_angle", "deg", "positive_left")
    assert f["label_mean_deg"] == pytest.approx(labels.mean(), abs=1e-4)
    assert f["label_min_deg"] == pytest.approx(labels.min(), abs=1e-4)
    assert f["label_max_deg"] == pytest.approx(labels.max(), abs=1e-4)
    assert f["label_std_deg"] == pytest.approx(labels.std(), abs=1e-4)
    assert f["near_zero_share"] == pytest.approx(np.mean(np.abs(labels) < 1.0))
    assert f["image_sizes"] == ["640x480"] and f["rate_hz"] == pytest.approx(20.0, rel=0.06)
    assert f["duration_s"] == pytest.approx(40 * 0.05, rel=0.05)
    # The last 20 % of each drive is validation: drive 0 frames 20-24 (3 clip ends: 22-24),
    # drive 1 frames 12-14 (1); training: clip ends 2-19 and 2-11.
    assert (f["train_clips"], f["val_clips"]) == (18 + 10, 3 + 1)
    val_labels = labels[[22, 23, 24, 39]]
    assert f["val_zero_rmse_deg"] == pytest.approx(np.sqrt(np.mean(val_labels**2)), rel=1e-5)
    rate = np.abs(np.diff(labels[:25])) / 0.05
    assert f["label_rate_max_deg_per_s"] == pytest.approx(rate.max(), rel=0.06)
    assert [d["frames"] for d in f["per_drive"]] == [25, 15]
    text = capsys.readouterr().out
    assert "steering_wheel_angle (deg, positive_left)" in text and "frames 40 in 2 drive(s)" in text


def test_three_blocks_reported(tmp_path: Path, capsys) -> None:
    js = tmp_path / "s.json"
    assert main(["synthetic:200:3", "--test-fraction", "0.2", "--json", str(js)]) == 0
    f = json.loads(js.read_text())
    # frames 0-119 training (clip ends 2-119), 120-159 validation (122-159), 160-199 test
    assert (f["train_clips"], f["val_clips"], f["test_clips"]) == (118, 38, 38)
    assert f["test_fraction"] == 0.2
    drives = load_drives("synthetic:200:3")
    test_labels = drives[0].steering_deg[162:200].astype(np.float64)
    assert f["test_zero_rmse_deg"] == pytest.approx(np.sqrt(np.mean(test_labels**2)), rel=1e-5)
    val_labels = drives[0].steering_deg[122:160].astype(np.float64)
    assert f["val_zero_rmse_deg"] == pytest.approx(np.sqrt(np.mean(val_labels**2)), rel=1e-5)
    assert (
        "118 training / 38 validation (0.2) / 38 test clips (last 0.2)" in capsys.readouterr().out
    )
    assert main(["synthetic:200:3", "--val-fraction", "0.6", "--test-fraction", "0.5"]) == 2
    assert "sum to less than 1" in capsys.readouterr().err


def test_figures_are_in_the_loaders_convention(tmp_path: Path) -> None:
    """The simulator's ramp -1..+1 (positive right) is +25..-25 deg road-wheel, positive left."""
    csv_path = write_udacity_fixture(tmp_path, n_frames=11)
    spec = f"udacity:{csv_path}"
    f = describe(load_drives(spec), spec)
    assert f.quantity == "road_wheel_angle"
    assert f.label_min_deg == pytest.approx(-25.0) and f.label_max_deg == pytest.approx(25.0)
    assert f.per_drive[0].label_max_deg == pytest.approx(25.0)
    assert f.near_zero_share == pytest.approx(1 / 11)  # only the middle row is within 1 deg
    assert f.exactly_zero_share == pytest.approx(1 / 11)
    assert f.val_zero_rmse_deg is None  # 11 frames: too few for a validation clip


def test_synthetic_json(tmp_path: Path) -> None:
    js = tmp_path / "s.json"
    assert main(["synthetic:200:3", "--json", str(js)]) == 0
    f = json.loads(js.read_text())
    assert f["frames"] == 200 and f["quantity"] == "steering_wheel_angle"
    assert (f["train_clips"], f["val_clips"]) == (158, 38)
    assert f["val_zero_rmse_deg"] > 1.0 and math.isfinite(f["label_rate_p99_deg_per_s"])


def test_plot_or_the_one_line_saying_it_needs_matplotlib(tmp_path: Path, capsys) -> None:
    """With the train extra a PNG; on an edge install (make test-edge, no matplotlib) one line."""
    png = tmp_path / "s.png"
    rc = main(["synthetic:200:3", "--plot", str(png)])
    if find_spec("matplotlib") is None:
        assert rc == 1 and not png.exists()  # it cannot do what was asked
        err = capsys.readouterr().err
        assert (
            err.startswith("stlstm-data: error: --plot needs matplotlib") and err.count("\n") == 1
        )
    else:
        assert rc == 0
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


def test_bad_spec_is_one_line(tmp_path: Path, capsys) -> None:
    assert main([f"udacity-ch2:{tmp_path / 'nowhere'}"]) == 1  # a missing input
    err = capsys.readouterr().err
    assert err.startswith("stlstm-data: error: ") and err.count("\n") == 1
    assert main(["synthetic:100", "--val-fraction", "1.5"]) == 2
    assert "--val-fraction" in capsys.readouterr().err
