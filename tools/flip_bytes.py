"""Damage a copy of a file on purpose: flip COUNT bytes at byte AT (for recovery checks).

python tools/flip_bytes.py logs/run.mcap /tmp/bad.mcap --at 4000000 --count 64
stlstm-log recover /tmp/bad.mcap /tmp/recovered.mcap     # exit 3: damage stepped over
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("source", type=Path)
    p.add_argument("out", type=Path, help="the damaged copy (must not exist)")
    p.add_argument("--at", type=int, required=True, help="first byte to flip")
    p.add_argument("--count", type=int, default=64)
    args = p.parse_args(argv)
    data = bytearray(args.source.read_bytes())
    if not 0 <= args.at <= len(data) - args.count:
        print(
            f"flip_bytes: error: {args.source}: {len(data)} bytes; cannot flip "
            f"{args.count} at {args.at}",
            file=sys.stderr,
        )
        return 1
    for i in range(args.at, args.at + args.count):
        data[i] ^= 0xFF
    with open(args.out, "xb") as f:
        f.write(bytes(data))
    print(f"flip_bytes: {args.out}: {args.count} bytes flipped at {args.at} of {len(data)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
