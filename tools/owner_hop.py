"""The latency the hop to the bus owner adds: decision -> frame sent, through the owner process,
against the same send done in the deciding process (``CanSender``, as before the owner).

    .venv/bin/python tools/owner_hop.py --commands 400        # 20 s at 20 Hz

Both on python-can's ``virtual`` bus (no listener: the send itself costs the same in both, so
the difference is the hop: the socketpair, the owner's wake-up, its checks, the report back).
Commands are decided at 20 Hz like ``run_loop``'s (ACTIVE, a slow sine within the rate limit).
Prints p50 / p90 / p99 / max in ms of: direct send (decision -> send returned, this process);
through the owner (decision -> the owner's frame sent, its clock = ours); the round trip the
model process waits (decision -> report back).
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from stlstm.runtime.can_tx import CanSender, SteeringDbc, bus_config_for, open_bus
from stlstm.runtime.core.config import DEFAULT_DBC_PATH, CanConfig, EnvelopeConfig
from stlstm.runtime.envelope import Command, Fault, State
from stlstm.runtime.owner.link import spawn_owner

PERIOD_S = 0.05


def _commands(n: int):
    for i in range(n):
        yield Command(
            2.0 * math.sin(i * 0.05), i > 2, State.ACTIVE if i > 2 else State.INIT, Fault.NONE
        )


def _pace(start: float, i: int) -> None:
    time.sleep(max(0.0, start + i * PERIOD_S - time.monotonic()))


def direct(dbc: SteeringDbc, can_config: CanConfig, n: int) -> list[float]:
    bus = bus_config_for(can_config)
    out = []
    with CanSender(dbc, lambda: open_bus(bus), can_config) as tx:
        start = time.monotonic()
        for i, cmd in enumerate(_commands(n)):
            _pace(start, i)
            t0 = time.monotonic_ns()
            c, _ = tx.send_decided(cmd, 0.0, 0, i, t0)
            if c.frame is not None:
                out.append((c.frame.t_ns - t0) / 1e6)
    return out


def through_owner(
    dbc: SteeringDbc, can_config: CanConfig, n: int
) -> tuple[list[float], list[float], str]:
    bus = bus_config_for(can_config)
    hop, round_trip = [], []
    link = spawn_owner(dbc, bus, can_config, EnvelopeConfig(), PERIOD_S)
    with link:
        start = time.monotonic()
        for i, cmd in enumerate(_commands(n)):
            _pace(start, i)
            t0 = time.monotonic_ns()
            c, s = link.send_decided(cmd, 0.0, 0, i, t0)
            t1 = time.monotonic_ns()
            if c.frame is not None and s.ok:
                hop.append((c.frame.t_ns - t0) / 1e6)
                round_trip.append((t1 - t0) / 1e6)
            link.take_frames()
    return hop, round_trip, f"{link.stats}"


def _row(name: str, values: list[float]) -> str:
    if not values:
        return f"| {name} | - | - | - | - | 0 |"
    p = np.percentile(values, [50, 90, 99, 100])
    return f"| {name} | {p[0]:.3f} | {p[1]:.3f} | {p[2]:.3f} | {p[3]:.3f} | {len(values)} |"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--commands", type=int, default=400)
    args = p.parse_args(argv)
    dbc = SteeringDbc(DEFAULT_DBC_PATH)
    can_config = CanConfig(interface="virtual", channel="owner-hop")
    d = direct(dbc, can_config, args.commands)
    hop, rt, stats = through_owner(dbc, can_config, args.commands)
    print("| path | p50 ms | p90 ms | p99 ms | max ms | commands |")
    print("|---|---|---|---|---|---|")
    print(_row("direct send (decision -> sent, one process)", d))
    print(_row("through the bus owner (decision -> sent by the owner)", hop))
    print(_row("round trip the model process waits (decision -> report)", rt))
    print(f"added by the hop at the median: {np.median(hop) - np.median(d):.3f} ms")
    print(f"owner: {stats}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
