"""stlstm-eval: one table over the same clips for every model, JSON, plot, clear errors."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from stlstm.models.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from stlstm.models.evaluate import (
    EvalConfig,
    EvalError,
    evaluate,
    main,
    markdown_table,
    result_json,
)
from stlstm.models.metrics import steering_metrics
from stlstm.models.train import TrainConfig, train

DATA = "synthetic:200:5"  # 38 validation clips of 3 frames, 198 clips in all


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One epoch each of three models of different clip lengths and input sizes."""
    root = tmp_path_factory.mktemp("eval")
    out = {}
    for model, preset in (("stlstm", "tiny"), ("hotz", "tiny"), ("pilotnet", "paper")):
        cfg = TrainConfig(
            model=model,
            preset=preset,
            data_spec=DATA,
            epochs=1,
            out_dir=root / model,
            threads=1,
            progress=False,
        )
        out[model] = (root / model, train(cfg))
    return out


def _ckpts(runs) -> list[str]:
    return [str(runs[m][0] / "best.ckpt") for m in ("stlstm", "hotz", "pilotnet")]


def test_same_targets_for_every_model_and_training_figures_reproduced(runs):
    result = evaluate(EvalConfig(DATA, tuple(_ckpts(runs)), threads=1))
    assert len(result.refs) == 38 and result.true_deg.shape == (38,)
    assert [m.model for m in result.models] == ["stlstm", "hotz", "pilotnet"]
    for m in result.models:
        assert m.pred_deg.shape == (38,) and m.metrics.count == 38
        trained = runs[m.model][1]
        # Same split, same preprocessing as training: the training run's figures come back.
        assert m.metrics.rmse_deg == pytest.approx(trained["val_rmse_deg"], rel=1e-5)
        assert m.metrics.mae_deg == pytest.approx(trained["val_mae_deg"], rel=1e-5)
        assert result.zero.rmse_deg == pytest.approx(trained["zero_rmse_deg"], rel=1e-6)


def test_table_json_and_plot(runs, tmp_path, capsys):
    js, png = tmp_path / "eval.json", tmp_path / "fig8.png"
    code = main(
        ["--data", DATA, *_ckpts(runs), "--json", str(js), "--plot", str(png), "--threads", "1"]
    )
    out = capsys.readouterr().out
    assert code == 0
    lines = [ln for ln in out.splitlines() if ln.startswith("|")]
    assert lines[0].startswith("| model | preset | RMSE (deg) | MAE (deg) | error std (deg)")
    assert len(lines) == 2 + 3 + 1  # header, rule, three models, zero predictor
    assert lines[2].startswith("| stlstm | tiny |") and lines[-1].startswith("| zero predictor")
    assert "69,848" in lines[2]  # parameters of stlstm/tiny
    data = json.loads(js.read_text())
    assert data["clips"] == 38 and data["split"] == "val" and data["clip_len"] == 3
    rmse = {m["model"]: m["rmse_deg"] for m in data["models"]}
    assert rmse["stlstm"] == pytest.approx(runs["stlstm"][1]["val_rmse_deg"], rel=1e-5)
    assert set(data["models"][0]) >= {"rmse_deg", "mae_deg", "error_std_deg", "params"}
    assert data["zero_predictor"]["rmse_deg"] > 0
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 10_000


def test_split_all_and_duplicate_labels(runs):
    ck = str(runs["stlstm"][0] / "best.ckpt")
    last = str(runs["stlstm"][0] / "last.ckpt")
    result = evaluate(EvalConfig(DATA, (ck, last), split="all", threads=1))
    assert len(result.refs) == 198
    table = markdown_table(result)
    assert "tiny (stlstm/best.ckpt)" in table and "tiny (stlstm/last.ckpt)" in table


def test_val_fraction_comes_from_the_checkpoints(runs, tmp_path):
    other = TrainConfig(
        model="hotz",
        preset="tiny",
        data_spec=DATA,
        epochs=1,
        out_dir=tmp_path / "h",
        threads=1,
        progress=False,
        val_fraction=0.3,
    )
    train(other)
    mixed = (str(runs["stlstm"][0] / "best.ckpt"), str(tmp_path / "h" / "best.ckpt"))
    with pytest.raises(EvalError, match="different val fractions"):
        evaluate(EvalConfig(DATA, mixed, threads=1))
    result = evaluate(EvalConfig(DATA, mixed, val_fraction=0.3, threads=1))
    assert len(result.refs) == 58


@pytest.mark.parametrize(
    "make,message",
    [
        (lambda p: str(p / "missing.ckpt"), "no such checkpoint file"),
        (
            lambda p: (p / "bad.ckpt").write_bytes(b"junk") and str(p / "bad.ckpt"),
            "not a stlstm checkpoint",
        ),
    ],
)
def test_cli_bad_checkpoint(tmp_path, capsys, make, message):
    code = main(["--data", DATA, make(tmp_path)])
    err = capsys.readouterr().err
    assert code == 1 and err.startswith("stlstm-eval: error: ") and message in err  # input


def test_cli_bad_data(runs, capsys):
    code = main(["--data", "synthetic:0", str(runs["hotz"][0] / "best.ckpt")])
    err = capsys.readouterr().err
    assert code == 1 and "N must be >= 1" in err  # a data set that cannot be made


def _relabelled(src: str, dst, quantity: str) -> str:
    """A copy of checkpoint ``src`` that says its outputs are ``quantity``."""
    net, meta, _ = load_checkpoint(src)
    save_checkpoint(dst, net, replace(meta, steering_quantity=quantity))
    return str(dst)


def test_refuses_to_compare_angles_that_mean_different_things(runs, tmp_path, capsys):
    wheel = _ckpts(runs)[0]  # trained on synthetic: the steering-wheel angle
    road = _relabelled(wheel, tmp_path / "road.ckpt", "road_wheel_angle")
    with pytest.raises(
        EvalError,
        match=rf"checkpoint {road} gives the road-wheel angle .*"
        rf"checkpoint {wheel} the steering-wheel angle",
    ):
        evaluate(EvalConfig(DATA, (wheel, road), threads=1))
    with pytest.raises(EvalError, match=rf"checkpoint {road} .* data {DATA} the steering-wheel"):
        evaluate(EvalConfig(DATA, (road,), threads=1))
    assert main(["--data", DATA, wheel, road, "--threads", "1"]) == 1  # inputs that differ
    err = capsys.readouterr().err
    assert err.startswith("stlstm-eval: error: ") and err.count("\n") == 1
    assert "--steering-ratio" in err


def test_converts_explicitly_with_a_steering_ratio(runs, tmp_path, capsys):
    wheel = _ckpts(runs)[0]
    road = _relabelled(wheel, tmp_path / "road.ckpt", "road_wheel_angle")
    result = evaluate(EvalConfig(DATA, (wheel, road), threads=1, steering_ratio=3.0))
    same, converted = result.models
    assert (same.factor, converted.factor) == (1.0, 3.0)
    np.testing.assert_allclose(converted.pred_deg, 3.0 * same.pred_deg, rtol=1e-5)
    assert converted.metrics.rmse_deg == pytest.approx(
        steering_metrics(3.0 * same.pred_deg, result.true_deg).rmse_deg, rel=1e-5
    )
    assert "(road-wheel x 3)" in markdown_table(result).splitlines()[3]
    assert result_json(result)["models"][1]["conversion_factor"] == 3.0


def test_refuses_a_checkpoint_that_states_no_quantity(runs, tmp_path):
    old = _relabelled(_ckpts(runs)[0], tmp_path / "old.ckpt", "")
    with pytest.raises(CheckpointError, match=r"steering quantity .* found none .*retrain"):
        evaluate(EvalConfig(DATA, (old,), threads=1))


@pytest.mark.parametrize("flag", ["--json", "--plot"])
def test_cli_unwritable_outputs_are_refused_before_the_work(tmp_path, capsys, flag):
    (tmp_path / "file").write_text("x")
    target = tmp_path / "file" / "out"
    code = main(["--data", DATA, str(tmp_path / "missing.ckpt"), flag, str(target)])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1 and str(target) in err  # an output refused
    assert "missing.ckpt" not in err  # refused before the checkpoint was opened
    code = main(["--data", DATA, str(tmp_path / "missing.ckpt"), flag, str(tmp_path)])
    assert code == 1 and "is a folder" in capsys.readouterr().err


@pytest.mark.parametrize(
    "flag, value", [("--batch-size", "0"), ("--val-fraction", "nan"), ("--threads", "-1")]
)
def test_cli_bad_numbers_are_one_line(tmp_path, capsys, flag, value):
    assert main(["--data", DATA, str(tmp_path / "x.ckpt"), flag, value]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and flag in err and "allowed" in err


def test_test_block_column_reproduces_training(tmp_path, capsys):
    """A checkpoint trained with --test-fraction: eval scores the validation block it was
    selected on (not the last 20 %, which is now the test block) and the test block, each
    as training reported it."""
    cfg = TrainConfig(
        model="hotz",
        preset="tiny",
        data_spec=DATA,
        epochs=1,
        out_dir=tmp_path,
        threads=1,
        progress=False,
        test_fraction=0.2,
    )
    trained = train(cfg)
    ck = str(tmp_path / "best.ckpt")
    result = evaluate(EvalConfig(DATA, (ck,), threads=1))
    assert result.test is not None and len(result.refs) == len(result.test.refs) == 38
    assert not {r.end for r in result.refs} & {r.end for r in result.test.refs}
    assert max(r.end for r in result.refs) < min(r.end for r in result.test.refs) - 2
    assert result.models[0].metrics.rmse_deg == pytest.approx(trained["val_rmse_deg"], rel=1e-5)
    assert result.test.metrics[0].rmse_deg == pytest.approx(trained["test_rmse_deg"], rel=1e-5)
    assert result.test.zero.rmse_deg == pytest.approx(trained["test_zero_rmse_deg"], rel=1e-6)
    js = tmp_path / "e.json"
    assert main(["--data", DATA, ck, "--threads", "1", "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "| test RMSE (deg) |" in out.splitlines()[0] and "test block: 38 clips" in out
    assert f"{trained['test_rmse_deg']:.3f}" in out.splitlines()[2]
    doc = json.loads(js.read_text())
    assert doc["test_clips"] == 38 and doc["test_fraction"] == 0.2
    assert doc["test_models"][0]["rmse_deg"] == pytest.approx(trained["test_rmse_deg"], rel=1e-5)
    # --test-fraction 0: the validation block moves to the end, no test columns
    assert evaluate(EvalConfig(DATA, (ck,), threads=1, test_fraction=0.0)).test is None
