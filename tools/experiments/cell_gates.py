"""The ST-LSTM cell's gate arithmetic in training (equations 1-5: forward and backward, the
convolutions left out), three ways, at the shape of one training step's cell:

- ``eager``: the plain path of ``ConvLSTMCell.forward``, autograd's backward;
- ``manual``: ``GateUpdate`` (``ConvLSTMCell.manual_gates``), the hand-written backward;
- ``inductor``: the plain path under ``torch.compile`` (compile time printed apart).

The question is how much of a training step the elementwise half could lose (docs/training.md).

    .venv/bin/python tools/experiments/cell_gates.py [--threads 2] [--batch 20] [--rounds 30]
        [--height 48 --width 96 --filters 8] [--no-compile]

The three run in alternating rounds; prints each one's median and minimum milliseconds and the
CPU. Run it on a quiet machine and compare within one run.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numpy as np
import torch

from stlstm.models.convlstm import GateUpdate, gate_update
from stlstm.runtime.core.cpu import read_cpu

Fn = Callable[..., tuple[torch.Tensor, torch.Tensor]]


def eager(
    gates: torch.Tensor,
    c_prev: torch.Tensor,
    w_ci: torch.Tensor,
    w_cf: torch.Tensor,
    w_co: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The cell's plain path, as ``ConvLSTMCell.forward`` runs it."""
    return gate_update(gates, c_prev, w_ci, w_cf, w_co, filters=w_ci.shape[0])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--batch", type=int, default=20)
    p.add_argument("--height", type=int, default=48)
    p.add_argument("--width", type=int, default=96)
    p.add_argument("--filters", type=int, default=8)
    p.add_argument("--rounds", type=int, default=30)
    p.add_argument("--no-compile", action="store_true")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    gen = torch.Generator().manual_seed(0)
    n, f, hh, ww = a.batch, a.filters, a.height, a.width

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen).requires_grad_()

    args = (
        rand(n, 4 * f, hh, ww),
        rand(n, f, hh, ww),
        rand(f, hh, ww),
        rand(f, hh, ww),
        rand(f, hh, ww),
    )
    grads = (torch.randn(n, f, hh, ww, generator=gen), torch.randn(n, f, hh, ww, generator=gen))
    fns: dict[str, Fn] = {"eager": eager, "manual": GateUpdate.apply}

    def step(fn: Fn) -> float:
        t = time.perf_counter()
        h, c = fn(*args)
        torch.autograd.backward((h, c), grads)
        return time.perf_counter() - t

    if not a.no_compile:
        compiled: Fn = torch.compile(eager, dynamic=False)
        print(f"inductor: compile and first step {step(compiled):.1f} s")
        fns["inductor"] = compiled
    times: dict[str, list[float]] = {k: [] for k in fns}
    load_before = os.getloadavg()[0]
    for _ in range(a.rounds + 3):
        for name, fn in fns.items():
            times[name].append(step(fn))
    print(
        f"gate arithmetic, forward + backward, ({n}, {f}, {hh}, {ww}), {a.threads} threads, "
        f"{a.rounds} rounds after 3 warm-up:"
    )
    base = np.median(times["eager"][3:])
    for name, ts in times.items():
        med = float(np.median(ts[3:]))
        print(
            f"  {name:9s} median {1e3 * med:6.1f} ms  min {1e3 * min(ts[3:]):6.1f} ms  "
            f"eager/this {base / med:.2f}x"
        )
    print(
        f"CPU: {read_cpu().describe()}, load average (1 min) {load_before:.2f} before, "
        f"{os.getloadavg()[0]:.2f} after; torch {torch.__version__}"
    )


if __name__ == "__main__":
    main()
