"""Does Hotz's CNN collapse to the zero predictor on real footage? Watch its training from inside.

    .venv/bin/python tools/experiments/hotz_collapse.py \\
        udacity-ch2:../shared/data/udacity-ch2 OUT.json \\
        [--lr 1e-3] [--batches 300] [--seed 0] [--threads 1]
    .venv/bin/python tools/experiments/hotz_collapse.py udacity-ch2:../shared/data/udacity-ch2 - \\
        --simulator-copy runs/ch2-as-sim     # the first probe's input: CH2 in simulator format

Trains ``hotz/paper`` exactly as stlstm-train does (Adam, MSE on degrees, batch 20, the same
split and preprocessing) for ``--batches`` steps and records, every 10 steps: the training loss,
the spread of the predictions over a fixed validation batch (0 = a constant predictor), and what
the ELUs see: the share of the Dense-512 layer's units whose input is below -5 on every sample of
that batch (saturated: ELU'(x) = e^x < 0.007, effectively dead), and the same for conv1/conv2.
It also records how far one Adam step moves a Dense-512 unit's pre-activation at the start
(the first step's mean |delta|). Writes the series as JSON and prints a summary line per record.
A collapse shows as train_loss staying at the label variance, pred_std_deg near 0 and dead_dense
near 1; docs/training-results.md, "Hotz's CNN does not collapse here", gives what it measured on
CH2 (no collapse).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from stlstm.models.clips import split_train_val
from stlstm.models.dataset import TARGET_CLIP_LEN, ClipDataset
from stlstm.models.hotz import HotzCNN
from stlstm.models.registry import build_model, model_spec
from stlstm.models.stlstm import normalize_u8
from stlstm.runtime.core.preprocess import FrameGeometry
from stlstm.runtime.data.spec import load_drives

DEAD_BELOW = -5.0


def internals(net: HotzCNN, clips: torch.Tensor) -> dict[str, torch.Tensor]:
    """Pre-activations of conv1, conv2 and the Dense-512 layer (eval mode, no dropout)."""
    x = normalize_u8(clips[:, -1]).permute(0, 3, 1, 2)
    c1 = net.conv1(x)
    c2 = net.conv2(F.elu(c1))
    c3 = net.conv3(F.elu(c2)).flatten(1)
    d = net.dense(F.elu(c3))
    return {"conv1": c1, "conv2": c2, "dense": d}


def dead_share(pre: torch.Tensor) -> float:
    """Share of units (channels for convs) below DEAD_BELOW on every sample and position."""
    # (C, N*H*W) for a convolution, (units, N) for a dense layer
    pre = pre.transpose(0, 1).flatten(1) if pre.ndim == 4 else pre.T
    return float((pre.max(dim=1).values < DEAD_BELOW).float().mean())


def write_simulator_copy(data: str, out: Path) -> Path:
    """The first probe's input: CH2 fed through the simulator loader. Writes ``out/IMG/`` (each
    frame cropped to the simulator's 2:1 and resized to 320x160, JPEG) and ``driving_log.csv``
    with the label rescaled into the simulator's range (angle / max |angle|, so +-1 = +-25 deg)
    and its sign (positive = right). Returns the CSV."""
    import cv2

    from stlstm.runtime.data.udacity import UdacityConfig

    drives = load_drives(data)
    (out / "IMG").mkdir(parents=True, exist_ok=True)
    peak = max(float(np.abs(d.steering_deg).max()) for d in drives)
    rows, t_ms = [], 1_479_425_441_000
    for d in drives:
        for i in range(len(d)):
            rgb = d.read_frame(i)
            h, w = rgb.shape[:2]
            keep = w // 2  # rows for a 2:1 frame, taken from the bottom (road) part
            crop = rgb[max(h - keep, 0) :]
            small = cv2.resize(crop, (320, 160), interpolation=cv2.INTER_AREA)
            stamp = time.strftime("%Y_%m_%d_%H_%M_%S", time.gmtime(t_ms // 1000))
            name = f"center_{stamp}_{t_ms % 1000:03d}.jpg"
            cv2.imwrite(str(out / "IMG" / name), cv2.cvtColor(small, cv2.COLOR_RGB2BGR))
            steer = -float(d.steering_deg[i]) / peak  # the simulator's sign: positive = right
            rows.append(f"IMG/{name}, , , {steer:.6f}, 0, 0, 10\n")
            t_ms += 50
        t_ms += 5000  # a gap between drives
    csv = out / "driving_log.csv"
    csv.write_text("".join(rows))
    scale = UdacityConfig().steering_full_scale_deg / peak
    print(f"wrote {csv}: {len(rows)} rows; labels there = {scale:.3f} x steering-wheel deg")
    return csv


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data")
    p.add_argument("out", type=Path)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--batches", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--preset", default="paper")
    p.add_argument(
        "--simulator-copy",
        type=Path,
        metavar="DIR",
        help="only write DATA as the first probe saw it (simulator format) to DIR",
    )
    a = p.parse_args(argv)
    if a.simulator_copy is not None:
        write_simulator_copy(a.data, a.simulator_copy)
        return 0
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    spec = model_spec("hotz", a.preset)
    drives = load_drives(a.data)
    train_refs, val_refs = split_train_val(drives, TARGET_CLIP_LEN, 0.2)
    geo = FrameGeometry(spec.height_px, spec.width_px, 0.0, 0.0, "area")
    train_ds = ClipDataset(drives, train_refs, geo, spec.clip_len)
    val_ds = ClipDataset(drives, val_refs, geo, spec.clip_len)
    probe = np.linspace(0, len(val_ds) - 1, 64).round().astype(int)
    probe_clips, probe_y = val_ds.batch(probe)
    net = build_model("hotz", a.preset)
    assert isinstance(net, HotzCNN)
    opt = torch.optim.Adam(net.parameters(), lr=a.lr)
    gen = torch.Generator().manual_seed(a.seed + 1)
    order = torch.randperm(len(train_ds), generator=gen).numpy()
    records, losses = [], []
    t0 = time.perf_counter()
    first_step_shift = None
    for step in range(a.batches):
        k = (step * 20) % len(order)
        clips, y = train_ds.batch(order[k : k + 20])
        net.train()
        loss = nn.functional.mse_loss(net(clips), y)
        opt.zero_grad()
        loss.backward()
        if step == 0:
            with torch.no_grad():
                before = internals(net.eval(), probe_clips)["dense"].clone()
        opt.step()
        if step == 0:
            with torch.no_grad():
                after = internals(net.eval(), probe_clips)["dense"]
            first_step_shift = float((after - before).abs().mean())
        losses.append(float(loss.detach()))
        if step % 10 == 9 or step == 0:
            net.eval()
            with torch.no_grad():
                pre = internals(net, probe_clips)
                pred = net(probe_clips).reshape(-1)
            rec = {
                "step": step + 1,
                "train_loss": float(np.mean(losses[-10:])),
                "pred_std_deg": float(pred.std()),
                "pred_mean_deg": float(pred.mean()),
                **{f"dead_{k}": dead_share(v) for k, v in pre.items()},
                "dense_pre_mean": float(pre["dense"].mean()),
                "seconds": time.perf_counter() - t0,
            }
            records.append(rec)
            print(json.dumps(rec), flush=True)
    label_var = float(np.var(train_ds.targets_deg))
    summary = {
        "data": a.data,
        "lr": a.lr,
        "batches": a.batches,
        "seed": a.seed,
        "train_label_var_deg2": label_var,
        "probe_label_std_deg": float(probe_y.std()),
        "first_step_mean_abs_dense_shift": first_step_shift,
        "records": records,
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(summary, indent=2) + "\n")
    print(
        f"label variance {label_var:.1f} deg^2; first Adam step moved the Dense-512 "
        f"pre-activations by {first_step_shift:.3f} on average",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
