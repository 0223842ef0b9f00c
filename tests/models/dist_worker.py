"""Ranks of a real 2-process stlstm-train run for tests/models/test_distributed.py.

Either one rank of a ``torchrun`` launch (``python -m torch.distributed.run ... dist_worker.py
ARGS``: torchrun sets RANK, WORLD_SIZE, MASTER_ADDR, ...), or ``fork_ranks``: the ranks forked
from the test process with torchrun's environment variables set by hand (what torchrun does,
without importing torch again in every process: quick on a loaded machine). Both run
``stlstm-train``'s own ``main()``, after two test-only additions in the rank's process: the
preset ``stlstm/tiny-nodrop`` (``tiny`` without dropout, so a step draws nothing at random and
N ranks can train exactly what one process does), and an audit hook recording every file the
rank creates, opens for writing or renames inside the ``--out`` folder, one line per event in
``AUDIT_DIR/rank<RANK>.txt``.
"""

from __future__ import annotations

import multiprocessing
import os
import socket
import sys
import time
from pathlib import Path

from stlstm.models.registry import STLSTM_PRESETS
from stlstm.models.stlstm import STLSTMConfig
from stlstm.models.train import main

NODROP = STLSTMConfig("tiny-nodrop", 16, 32, filters=4, dense_units=32, dropout=0.0)
WRITE_MODES = ("w", "a", "x", "+")
AUDIT_ENV = "STLSTM_TEST_AUDIT_DIR"


def audit_writes(out_dir: Path, log_path: Path) -> None:
    """Record this process's writes inside ``out_dir`` in ``log_path`` (from now on)."""
    # Opened before the hook (not an event of its own) and left open until the rank exits.
    log = open(log_path, "w", buffering=1)  # noqa: SIM115
    root = os.path.abspath(out_dir)

    def inside(path: object) -> bool:
        return isinstance(path, (str, os.PathLike)) and os.path.abspath(path).startswith(root)

    def hook(event: str, args: tuple) -> None:
        if event == "open" and inside(args[0]):
            mode, flags = args[1], args[2]
            writes = (isinstance(mode, str) and any(m in mode for m in WRITE_MODES)) or (
                isinstance(flags, int) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT)
            )
            if writes:
                log.write(f"open {os.path.basename(args[0])}\n")
        elif event == "os.rename" and inside(args[1]):
            log.write(f"rename {os.path.basename(args[1])}\n")
        elif event in ("os.mkdir", "os.remove") and inside(args[0]):
            log.write(f"{event} {os.path.basename(args[0])}\n")

    sys.addaudithook(hook)


def run_rank(argv: list[str], audit_dir: Path) -> int:
    """stlstm-train's main() as the rank the environment names."""
    STLSTM_PRESETS[NODROP.preset] = NODROP
    out = Path(argv[argv.index("--out") + 1])
    audit_writes(out, Path(audit_dir) / f"rank{os.environ.get('RANK', '0')}.txt")
    return main(argv)


def _forked(argv: list[str], audit_dir: Path, rank: int, world: int, port: int) -> None:
    os.environ.update(
        RANK=str(rank),
        WORLD_SIZE=str(world),
        LOCAL_RANK=str(rank),
        LOCAL_WORLD_SIZE=str(world),
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
    )
    code = run_rank(argv, audit_dir)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # not the test process's exit handlers


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def fork_ranks(
    argv: list[str], audit_dir: Path, world: int = 2, timeout_s: float = 600, grace_s: float = 20.0
) -> list[int | None]:
    """Run ``world`` ranks forked from this process; their exit codes, in rank order. As torchrun
    does, a rank that fails takes the others down (after ``grace_s``, time for them to stop on
    their own), and so does a run that outlasts ``timeout_s``."""
    fork = multiprocessing.get_context("fork")
    port = free_port()
    procs = [
        fork.Process(target=_forked, args=(argv, audit_dir, r, world, port)) for r in range(world)
    ]
    for p in procs:
        p.start()
    deadline = time.monotonic() + timeout_s
    while any(p.is_alive() for p in procs):
        if any(p.exitcode not in (None, 0) for p in procs):
            deadline = min(deadline, time.monotonic() + grace_s)
        if time.monotonic() > deadline:
            for p in procs:
                p.kill()
        time.sleep(0.1)
    for p in procs:
        p.join()
    return [p.exitcode for p in procs]


if __name__ == "__main__":
    sys.exit(run_rank(sys.argv[1:], Path(os.environ[AUDIT_ENV])))
