"""stlstm-train: it learns the synthetic label, writes its outputs, resumes, refuses bad input."""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from stlstm.models import train as train_module
from stlstm.models.augment import AugmentConfig
from stlstm.models.checkpoint import CheckpointError, load_checkpoint, read_checkpoint
from stlstm.models.registry import UnknownModelError
from stlstm.models.train import TrainConfig, TrainError, main, train
from stlstm.runtime.data.base import DataError
from tests.fixtures_data import write_udacity_fixture

SMALL = "synthetic:200:5"  # one drive of 200 frames: 158 training clips, 38 validation clips


def cfg(tmp_path, **kw) -> TrainConfig:
    base = {
        "model": "stlstm",
        "preset": "tiny",
        "data_spec": SMALL,
        "epochs": 1,
        "out_dir": tmp_path,
        "threads": 1,
        "progress": False,
    }
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    """The tiny ST-LSTM trained for a few epochs on one synthetic drive of 800 frames."""
    out = tmp_path_factory.mktemp("learned")
    summary = train(cfg(out, data_spec="synthetic:800:0", epochs=5))
    return out, summary


def test_learns_the_synthetic_label(learned):
    _, s = learned
    assert s["zero_rmse_deg"] > 1.0  # the label varies: there is something to learn
    assert s["val_rmse_deg"] <= 0.7 * s["zero_rmse_deg"], s["history"]


def test_outputs_written(learned):
    out, s = learned
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics == json.loads(json.dumps(s))
    for key in (
        "val_rmse_deg",
        "val_mae_deg",
        "model",
        "preset",
        "data_spec",
        "epochs",
        "seconds",
        "zero_rmse_deg",
        "history",
    ):
        assert key in metrics, key
    assert (metrics["model"], metrics["preset"], metrics["epochs"]) == ("stlstm", "tiny", 5)
    assert metrics["data_spec"] == "synthetic:800:0"
    assert (metrics["steering_quantity"], metrics["steering_unit"], metrics["steering_sign"]) == (
        "steering_wheel_angle",
        "deg",
        "positive_left",
    )
    assert len(metrics["history"]) == 5
    best = min(h["val_rmse_deg"] for h in metrics["history"])
    assert metrics["val_rmse_deg"] == pytest.approx(best)
    assert metrics["seconds"] > 0 and metrics["frame_rate_hz"] == 20.0
    assert (out / "val_plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "val_plot.png").stat().st_size > 10_000


def test_checkpoints_carry_their_context(learned):
    out, s = learned
    _, meta, _ = load_checkpoint(out / "best.ckpt", model="stlstm", preset="tiny")
    assert (meta.height_px, meta.width_px, meta.clip_len) == (16, 32, 3)
    assert meta.data_spec == "synthetic:800:0" and meta.frame_rate_hz == 20.0
    assert -375.0 <= meta.steering_min_deg < 0.0 < meta.steering_max_deg <= 375.0  # wheel deg
    assert (meta.steering_quantity, meta.steering_unit, meta.steering_sign) == (
        "steering_wheel_angle",
        "deg",
        "positive_left",
    )
    assert meta.metrics["val_rmse_deg"] == pytest.approx(s["val_rmse_deg"])
    assert meta.epoch == s["best_epoch"] and meta.epochs == 5
    last_meta, payload = read_checkpoint(out / "last.ckpt")
    assert last_meta.epoch == 5 and payload["optimizer"]["state"]
    assert payload["train_state"]["best_epoch"] == s["best_epoch"]
    assert len(json.loads(payload["train_state"]["history"])) == 5


def test_resume_continues_exactly(tmp_path):
    straight = train(cfg(tmp_path / "a", epochs=2))
    train(cfg(tmp_path / "b", epochs=1))
    resumed = train(cfg(tmp_path / "b", epochs=2, resume=True))
    assert resumed["epochs"] == 2 and len(resumed["history"]) == 2
    timings = ("seconds", "data_wait_seconds")
    assert resumed["history"][0] == straight["history"][0] | {
        k: resumed["history"][0][k] for k in timings
    }
    a, _, _ = load_checkpoint(tmp_path / "a" / "last.ckpt")
    b, _, _ = load_checkpoint(tmp_path / "b" / "last.ckpt")
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=False):
        assert torch.allclose(x.float(), y.float(), atol=1e-6), name
    assert resumed["val_rmse_deg"] == pytest.approx(straight["val_rmse_deg"], abs=1e-5)


def test_resume_refuses_another_model_or_preset(tmp_path):
    train(cfg(tmp_path, model="hotz"))
    with pytest.raises(CheckpointError, match="checkpoint of model 'hotz', expected 'stlstm'"):
        train(cfg(tmp_path, epochs=2, resume=True))
    with pytest.raises(CheckpointError, match="checkpoint of preset 'tiny', expected 'paper'"):
        train(cfg(tmp_path, model="hotz", preset="paper", epochs=2, resume=True))
    with pytest.raises(TrainError, match="trained on 'synthetic:200:5'"):
        train(cfg(tmp_path, model="hotz", data_spec="synthetic:210:5", epochs=2, resume=True))


@pytest.mark.parametrize(
    "change",
    [
        {"val_fraction": 0.5},
        {"seed": 5},
        {"batch_size": 10},
        {"crop_top_frac": 0.25},
        {"max_train_clips": 50},
        {"augment": AugmentConfig(flip=True)},
        {"label_smooth_frames": 3},
        {"test_fraction": 0.2},
    ],
)
def test_resume_refuses_settings_that_change_the_run(tmp_path, change):
    # a resumed run validated on another split (or trained on other targets) mixed its
    # figures with the first epochs' in metrics.json; now it is refused, naming the flag
    train(cfg(tmp_path))
    name = next(iter(change))
    flag = train_module.RESUME_FLAGS.get(name, "--augment-flip")
    with pytest.raises(TrainError, match=f"trained with {flag} .*--resume continues a run"):
        train(cfg(tmp_path, epochs=2, resume=True, **change))
    train(cfg(tmp_path, epochs=2, resume=True, max_minutes=10.0))  # a budget may change


def test_resume_of_a_relative_path_from_another_folder_is_other_data(tmp_path, monkeypatch):
    for sub in ("one", "two"):
        write_udacity_fixture(tmp_path / sub / "drive", n_frames=60)
    monkeypatch.chdir(tmp_path / "one")
    out = tmp_path / "run"
    train(cfg(out, data_spec="udacity:drive"))
    _, meta, _ = load_checkpoint(out / "last.ckpt")
    assert meta.data_spec == f"udacity:{tmp_path / 'one' / 'drive'}"  # stored absolute
    monkeypatch.chdir(tmp_path / "two")  # 'drive' is another drive here
    with pytest.raises(TrainError, match=f"trained on 'udacity:{tmp_path / 'one' / 'drive'}'"):
        train(cfg(out, data_spec="udacity:drive", epochs=2, resume=True))
    monkeypatch.chdir(tmp_path / "one")
    assert train(cfg(out, data_spec="udacity:drive", epochs=2, resume=True))["epochs"] == 2


def test_existing_run_and_missing_resume(tmp_path):
    train(cfg(tmp_path))
    with pytest.raises(TrainError, match=r"last.ckpt exists: pass --resume"):
        train(cfg(tmp_path))
    with pytest.raises(CheckpointError, match="no such checkpoint file to resume from"):
        train(cfg(tmp_path / "empty", resume=True))
    shutil.copy(tmp_path / "best.ckpt", tmp_path / "last.ckpt")  # weights, no training state
    with pytest.raises(CheckpointError, match="no training state to resume"):
        train(cfg(tmp_path, epochs=2, resume=True))


def test_budgets(tmp_path):
    s = train(cfg(tmp_path, epochs=3, max_minutes=1e-6, max_train_clips=60, batch_size=10))
    assert s["stopped_by"] == "max_minutes" and s["epochs"] == 1
    assert s["history"][0]["batches"] == 1  # stopped after the first batch
    assert s["train_clips"] == 60 and s["val_clips"] == 38
    assert s["cut_short_epochs"] == [1] and s["history"][0]["cut_short"]
    # resumed, the cut epoch still counts as done: said, and kept in metrics.json
    said: list[str] = []
    r = train(cfg(tmp_path, epochs=2, resume=True, max_train_clips=60, batch_size=10), said.append)
    assert r["epochs"] == 2 and r["stopped_by"] is None and r["cut_short_epochs"] == [1]
    assert any("epoch(s) 1 ended early by --max-minutes (1 batches)" in m for m in said)


def test_streamed_by_loader_workers_trains_as_cached(tmp_path):
    """Loader workers read from the files what the memory cache holds: the same run."""
    cached = train(cfg(tmp_path / "cached", max_train_clips=40))
    streamed = train(cfg(tmp_path / "streamed", max_train_clips=40, workers=1))
    assert (cached["workers"], streamed["workers"]) == (0, 1)
    for k in ("train_loss", "val_rmse_deg", "val_mae_deg"):
        assert streamed["history"][0][k] == pytest.approx(cached["history"][0][k], abs=1e-6), k


def test_a_cache_larger_than_memory_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(train_module, "available_memory_bytes", lambda: 100_000)
    with pytest.raises(DataError, match=r"would take .* GB .* pass --workers N"):
        train(cfg(tmp_path))


def test_one_frame_models_share_the_validation_targets(tmp_path):
    a = train(cfg(tmp_path / "hotz", model="hotz"))
    b = train(cfg(tmp_path / "stlstm"))
    assert a["val_clips"] == b["val_clips"]
    assert a["zero_rmse_deg"] == pytest.approx(b["zero_rmse_deg"])


def _cli(capsys, *args) -> tuple[int, str]:
    code = main([*args, "--epochs", "1", "--threads", "1", "--no-progress"])
    return code, capsys.readouterr().err


@pytest.mark.parametrize(
    "args,message",
    [
        (["--model", "resnet", "--data", SMALL], "unknown model 'resnet'"),
        (["--model", "stlstm", "--preset", "huge", "--data", SMALL], "unknown preset 'huge'"),
        (["--model", "stlstm", "--preset", "tiny", "--data", "dropbox:x"], "unknown kind"),
        (["--model", "stlstm", "--preset", "tiny", "--data", "synthetic:4"], "empty validation"),
        (
            ["--model", "stlstm", "--preset", "tiny", "--data", "udacity:/nonexistent/log"],
            "/nonexistent/log",
        ),
    ],
)
def test_cli_bad_input(tmp_path, capsys, args, message):
    code, err = _cli(capsys, *args, "--out", str(tmp_path))
    assert code == (2 if "unknown model" in message or "unknown preset" in message else 1)
    assert err.startswith("stlstm-train: error: ") and message in err
    assert err.count("\n") == 1  # one line


def test_cli_an_empty_out_is_refused_not_the_current_folder(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err = _cli(capsys, "--model", "stlstm", "--preset", "tiny", "--data", SMALL, "--out", "")
    assert code == 2 and err.count("\n") == 1 and "argument --out: empty path" in err
    assert list(tmp_path.iterdir()) == []


def test_cli_bad_udacity_files(tmp_path, capsys):
    csv = write_udacity_fixture(tmp_path / "nan", n_frames=12)
    lines = csv.read_text().splitlines()
    fields = lines[6].split(", ")
    fields[3] = "nan"
    lines[6] = ", ".join(fields)
    csv.write_text("\n".join(lines) + "\n")
    code, err = _cli(
        capsys,
        "--model",
        "stlstm",
        "--preset",
        "tiny",
        "--data",
        f"udacity:{csv}",
        "--out",
        str(tmp_path / "o1"),
    )
    assert code == 1 and "driving_log.csv: row 7, field steering" in err, err

    csv = write_udacity_fixture(tmp_path / "corrupt", n_frames=12)
    image = sorted((tmp_path / "corrupt" / "IMG").glob("*.jpg"))[4]
    image.write_bytes(b"garbage")
    code, err = _cli(
        capsys,
        "--model",
        "stlstm",
        "--preset",
        "tiny",
        "--data",
        f"udacity:{csv}",
        "--val-fraction",
        "0.25",
        "--out",
        str(tmp_path / "o2"),
    )
    assert code == 1 and image.name in err, err

    csv = write_udacity_fixture(tmp_path / "cut", n_frames=12)
    image = sorted((tmp_path / "cut" / "IMG").glob("*.jpg"))[5]
    data = image.read_bytes()
    image.write_bytes(data[: len(data) // 3])  # libjpeg would decode it, half grey
    code, err = _cli(
        capsys,
        "--model",
        "stlstm",
        "--preset",
        "tiny",
        "--data",
        f"udacity:{csv}",
        "--val-fraction",
        "0.25",
        "--out",
        str(tmp_path / "o3"),
    )
    assert code == 1 and f"{image.name}: JPEG cut short" in err, err


@pytest.mark.parametrize(
    "flag, value",
    [
        ("--batch-size", "0"),
        ("--lr", "nan"),
        ("--lr", "-1"),
        ("--epochs", "0"),
        ("--val-fraction", "1"),
        ("--seed", "-1"),
        ("--threads", "0"),
        ("--max-minutes", "inf"),
        ("--crop-top-frac", "1.5"),
        ("--augment-brightness", "1"),
        ("--augment-contrast", "nan"),
        ("--augment-saturation", "-0.1"),
        ("--augment-shift-px", "-2"),
        ("--augment-shift-deg-per-px", "inf"),
        ("--label-smooth-frames", "0"),
        ("--patience", "0"),
    ],
)
def test_cli_bad_numbers_are_one_line_before_any_work(tmp_path, capsys, flag, value):
    code, err = _cli(
        capsys,
        "--model",
        "stlstm",
        "--preset",
        "tiny",
        "--data",
        SMALL,
        "--out",
        str(tmp_path / "o"),
        flag,
        value,
    )
    assert code == 2 and err.count("\n") == 1
    assert err.startswith("stlstm-train: error: argument") and flag in err and value in err
    assert not (tmp_path / "o").exists()


def test_cli_crop_fractions_must_leave_part_of_the_frame(tmp_path, capsys):
    code, err = _cli(
        capsys,
        "--model",
        "stlstm",
        "--preset",
        "tiny",
        "--data",
        SMALL,
        "--out",
        str(tmp_path / "o"),
        "--crop-top-frac",
        "0.6",
        "--crop-bottom-frac",
        "0.5",
    )
    assert code == 2 and err.count("\n") == 1 and "sum to less than 1" in err


def test_cli_unwritable_out_is_refused_before_loading_the_data(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    out = tmp_path / "file" / "run"
    code, err = _cli(
        capsys,
        "--model",
        "stlstm",
        "--preset",
        "tiny",
        "--data",
        "udacity:/nonexistent/log",
        "--out",
        str(out),
    )
    assert code == 1 and err.count("\n") == 1 and str(out) in err  # an output refused
    assert "/nonexistent" not in err  # the data was never looked at


def test_cli_trains_and_prints_summary(tmp_path, capsys):
    code = main(
        [
            "--model",
            "pilotnet",
            "--data",
            SMALL,
            "--epochs",
            "1",
            "--out",
            str(tmp_path),
            "--threads",
            "1",
            "--no-progress",
            "--seed",
            "3",
        ]
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = json.loads(captured.out)
    assert summary["model"] == "pilotnet" and summary["preset"] == "paper"
    assert np.isfinite(summary["val_rmse_deg"])
    assert "epoch 1/1: train loss" in captured.err


def test_library_errors_are_typed(tmp_path):
    with pytest.raises(UnknownModelError):
        train(cfg(tmp_path, model="resnet"))
    with pytest.raises(DataError, match=r"empty training split|empty validation split"):
        train(cfg(tmp_path, data_spec="synthetic:4"))
    with pytest.raises(TrainError, match="--epochs"):
        train(replace(cfg(tmp_path), epochs=0))


def test_early_stopping_on_validation(tmp_path):
    """lr 0: the validation RMSE never improves after epoch 1, so patience 2 stops at epoch 3."""
    s = train(cfg(tmp_path, model="hotz", epochs=10, lr=0.0, patience=2))
    assert s["stopped_by"] == "patience" and s["epochs"] == 3 and s["best_epoch"] == 1
    assert s["patience"] == 2


def test_recipe_settings_are_recorded(tmp_path):
    aug = AugmentConfig(brightness=0.2, shift_px=2, shift_deg_per_px=0.5)
    s = train(cfg(tmp_path, model="hotz", augment=aug, label_smooth_frames=5, crop_top_frac=0.25))
    assert s["augment"] == asdict(aug) and s["label_smooth_frames"] == 5
    assert s["crop_top_frac"] == 0.25
    _, meta, _ = load_checkpoint(tmp_path / "best.ckpt")
    assert meta.crop_top_frac == 0.25  # the runtime crops as training did


def _relabel_test_block(csv: Path, test_fraction: float, value_deg: float) -> None:
    """Rewrite the steering field of the rows of the test block (the last share of the drive)."""
    lines = csv.read_text().splitlines()
    start = len(lines) - round(test_fraction * len(lines))
    for k in range(start, len(lines)):
        fields = lines[k].split(", ")
        fields[3] = f"{value_deg:.6g}"
        lines[k] = ", ".join(fields)
    csv.write_text("\n".join(lines) + "\n")


def test_test_block_chooses_nothing(tmp_path):
    """Two drives alike but for the test block's labels: the epochs, their validation figures,
    the best epoch and best.ckpt's weights are the same; only the test figures differ."""
    runs = []
    for name, label in (("a", None), ("b", 0.9)):
        csv = write_udacity_fixture(tmp_path / name / "drive", n_frames=80)
        if label is not None:
            _relabel_test_block(csv, 0.25, label)
        out = tmp_path / f"run-{name}"
        s = train(
            cfg(out, data_spec=f"udacity:{csv}", epochs=3, val_fraction=0.25, test_fraction=0.25)
        )
        weights = load_checkpoint(out / "best.ckpt")[0].state_dict()
        runs.append((s, weights, json.loads((out / "metrics.json").read_text())))
    (a, wa, ma), (b, wb, mb) = runs
    assert a["test_clips"] == b["test_clips"] == 18 and a["val_clips"] == 18
    assert a["train_clips"] == 38
    strip = [
        {k: v for k, v in h.items() if k != "seconds" and k != "data_wait_seconds"}
        for h in a["history"]
    ]
    assert strip == [
        {k: v for k, v in h.items() if k != "seconds" and k != "data_wait_seconds"}
        for h in b["history"]
    ]
    assert a["best_epoch"] == b["best_epoch"] == a["test_of_epoch"] == b["test_of_epoch"]
    assert a["val_rmse_deg"] == b["val_rmse_deg"]
    for key, tensor in wa.items():
        assert torch.equal(tensor, wb[key]), key
    assert a["test_rmse_deg"] != b["test_rmse_deg"]  # the labels changed the test figures only
    assert a["test_zero_rmse_deg"] != b["test_zero_rmse_deg"]
    assert ma["test_rmse_deg"] == a["test_rmse_deg"] and mb["test_fraction"] == 0.25
    assert not any(k.startswith("test") for h in a["history"] for k in h)  # per epoch: none


def test_without_a_test_block_no_test_figures(tmp_path):
    s = train(cfg(tmp_path))
    assert s["test_fraction"] == 0.0 and s["test_clips"] == 0 and s["test_rmse_deg"] is None
