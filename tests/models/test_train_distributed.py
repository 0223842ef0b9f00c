"""stlstm-train under a real torchrun (2 ranks, gloo, CPU): it trains what one process trains,
rank 0 alone writes, a distributed run resumes (on 2 ranks or on 1), and its checkpoint exports.

The model is ``stlstm/tiny-nodrop`` (tests/models/dist_worker.py): the tiny ST-LSTM without
dropout, so that a step draws nothing at random; its BatchNorm then makes the case, since its
statistics must be those of the global batch for 2 ranks of 10 clips to equal 1 process of 20.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from stlstm.export.cli import main as export_main
from stlstm.models.checkpoint import load_checkpoint, read_checkpoint
from stlstm.models.registry import STLSTM_PRESETS
from stlstm.models.train import TrainConfig, train
from tests.models.dist_worker import AUDIT_ENV, NODROP, fork_ranks

WORKER = Path(__file__).with_name("dist_worker.py")
REPO = Path(__file__).resolve().parents[2]
DATA = "synthetic:120:5"  # 94 training clips, 22 validation clips
ARGS = [
    "--model",
    "stlstm",
    "--preset",
    NODROP.preset,
    "--data",
    DATA,
    "--max-train-clips",
    "80",
    "--batch-size",
    "20",
    "--threads",
    "1",
    "--no-progress",
    "--seed",
    "3",
]
# 2 ranks and 1 process differ only in the order of floating-point sums (gradients averaged
# over ranks, BatchNorm statistics summed over ranks): after 8 Adam steps the figures agree to
# TOL_DEG degrees and every weight to TOL_WEIGHT (measured: 1e-8 deg and 8e-6).
TOL_DEG = 1e-4
TOL_WEIGHT = 1e-4
OUTPUTS = {"best.ckpt", "curves.png", "last.ckpt", "metrics.json", "val_plot.png"}


@pytest.fixture()
def nodrop(monkeypatch):
    monkeypatch.setitem(STLSTM_PRESETS, NODROP.preset, NODROP)


def _one_process(out: Path, epochs: int, **kw) -> dict:
    return train(
        TrainConfig(
            model="stlstm",
            preset=NODROP.preset,
            data_spec=DATA,
            epochs=epochs,
            out_dir=out,
            max_train_clips=80,
            batch_size=20,
            threads=1,
            progress=False,
            seed=3,
            device="cpu",
            **kw,
        )
    )


def _torchrun(tmp_path: Path, *args: str) -> tuple[subprocess.CompletedProcess, dict]:
    """The real launcher: ``torchrun --standalone --nproc_per_node=2``."""
    audit = tmp_path / "audit-torchrun"
    audit.mkdir()
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO), **{AUDIT_ENV: str(audit)})
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node=2",
        str(WORKER),
        *ARGS,
        *args,
    ]
    proc = subprocess.run(cmd, check=False, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc, _audit(audit)


def _forked(tmp_path: Path, name: str, *args: str) -> tuple[list[int | None], dict]:
    """The same ranks forked from this process (no second import of torch: quick)."""
    audit = tmp_path / f"audit-{name}"
    audit.mkdir()
    codes = fork_ranks([*ARGS, *args], audit)
    return codes, _audit(audit)


def _audit(folder: Path) -> dict[int, list[str]]:
    return {r: (folder / f"rank{r}.txt").read_text().splitlines() for r in (0, 1)}


def _weights(path: Path) -> dict[str, torch.Tensor]:
    net, _, _ = load_checkpoint(path)
    return net.state_dict()


def _close(a: dict, b: dict) -> None:
    for k in ("train_loss", "val_rmse_deg", "val_mae_deg", "val_error_std_deg"):
        assert a[k] == pytest.approx(b[k], abs=TOL_DEG), (k, a, b)


@pytest.mark.slow
def test_two_ranks_train_what_one_process_trains_and_resume(tmp_path, nodrop, capfd):
    ref = _one_process(tmp_path / "one", epochs=2)

    out = tmp_path / "two"
    proc, writes = _torchrun(tmp_path, "--epochs", "1", "--out", str(out))
    assert writes[1] == []  # rank 1 wrote nothing, anywhere in the folder
    assert {line.split()[1] for line in writes[0]} >= OUTPUTS
    assert sorted(p.name for p in out.iterdir()) == sorted(OUTPUTS)
    assert len(proc.stdout.strip().splitlines()) == 1  # one summary line, from rank 0
    assert proc.stderr.count("epoch 1/1: train loss") == 1  # rank 0 logs, rank 1 does not
    first = json.loads((out / "metrics.json").read_text())
    assert (first["world_size"], first["device"], first["backend"]) == (2, "cpu", "gloo")
    assert (first["precision"], first["sync_bn"], first["per_rank_batch_size"]) == (
        "fp32",
        True,
        10,
    )
    _close(first["history"][0], ref["history"][0])
    one_epoch = tmp_path / "after-epoch-1"
    shutil.copytree(out, one_epoch)

    capfd.readouterr()
    codes, writes = _forked(tmp_path, "resume", "--epochs", "2", "--out", str(out), "--resume")
    err = capfd.readouterr().err
    assert codes == [0, 0], err[-3000:]
    assert writes[1] == [] and {line.split()[1] for line in writes[0]} >= OUTPUTS - {"best.ckpt"}
    assert err.count("resuming") == 1 and err.count("epoch 2/2: train loss") == 1
    two = json.loads((out / "metrics.json").read_text())
    assert two["epochs"] == 2 and len(two["history"]) == 2 and two["world_size"] == 2
    _close(two["history"][1], ref["history"][1])
    assert two["val_rmse_deg"] == pytest.approx(ref["val_rmse_deg"], abs=TOL_DEG)
    w_two, w_one = _weights(out / "last.ckpt"), _weights(tmp_path / "one" / "last.ckpt")
    w_before = _weights(one_epoch / "last.ckpt")
    assert w_two.keys() == w_one.keys()
    floats = [k for k in w_one if w_one[k].is_floating_point()]
    gap = max(float((w_two[k] - w_one[k]).abs().max()) for k in floats)
    moved = max(float((w_two[k] - w_before[k]).abs().max()) for k in floats)
    assert gap <= TOL_WEIGHT and moved > 10 * TOL_WEIGHT, (gap, moved)  # equal, and trained
    for k in w_one.keys() - floats:  # BatchNorm's batch counters
        assert torch.equal(w_two[k], w_one[k]), k

    # The 2-rank checkpoint resumed in one process continues as the 1-process run did.
    single = _one_process(one_epoch, epochs=2, resume=True)
    assert single["world_size"] == 1
    _close(single["history"][1], ref["history"][1])

    # It loads without torch.distributed and exports as before.
    meta, payload = read_checkpoint(out / "best.ckpt")
    assert meta.model == "stlstm" and not any(k.startswith("module.") for k in payload["model"])
    onnx_path = tmp_path / "m.onnx"
    assert (
        export_main(
            [str(out / "best.ckpt"), "-o", str(onnx_path), "--no-stream", "--latency-runs", "3"]
        )
        == 0
    )
    assert onnx_path.stat().st_size > 10_000


def test_an_error_stops_every_rank_and_is_printed_once(tmp_path, nodrop, capfd):
    out = tmp_path / "o"
    out.mkdir()
    (out / "last.ckpt").write_bytes(b"x")
    codes, writes = _forked(tmp_path, "error", "--epochs", "1", "--out", str(out))
    err = capfd.readouterr().err
    assert codes == [1, 1], err  # an error while working: 1 on every rank
    lines = [x for x in err.splitlines() if "error" in x]
    expected = (
        f"stlstm-train: error: rank 0/2: {out / 'last.ckpt'} exists: pass --resume "
        "to continue it, or choose another --out"
    )
    assert lines == [expected]
    assert writes == {0: [], 1: []}
