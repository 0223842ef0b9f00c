"""Build the HIL bench's model on the host: a real ST-LSTM ``tiny`` at a frame rate the VM sustains.

    .venv/bin/python tools/make_hil_model.py                 # -> .hil/models/stlstm-tiny.onnx
    .venv/bin/python tools/make_hil_model.py --retime runtime/assets/stlstm-edge.onnx \\
        --rate-hz 0.4 --out .hil/models/stlstm-edge-0.4hz.onnx

Under tools/vcan_vm.py the CPU is emulated (about 200x slower than the host): torch is far too
slow there, so the model is made here and the VM only runs it. The default builds the ST-LSTM of
the ``tiny`` preset (16x32, models/registry.py) from a fixed seed, trains it for a few epochs on
the synthetic drive (a freshly initialised net answers the same angle to 1e-5 deg whatever it
sees, which would make the bench's offline-inference comparison vacuous), sets the checkpoint's
``frame_rate_hz`` to ``--rate-hz`` and exports it with ``stlstm-export`` (parity with torch, the
streaming split checked against the unrolled graph): ``OUT`` + ``OUT.stream_head.onnx`` +
``OUT.stream_tail.onnx``, the checkpoint beside them. About ten seconds on the 2-core host.

Deterministic (one torch thread, fixed seeds): the same code gives the same files. A stamp
(``OUT`` with ``.stamp.json``) records the settings and a hash of the model, training and export
code; when it matches, nothing is rebuilt (``--force`` rebuilds).

``--retime SRC.onnx`` copies an exported model and its streaming split with only the contract's
``stlstm.frame_rate_hz`` changed: the runtime's frame period (staleness, rate limit) and the
bench's recording then follow ``--rate-hz``, so a model too big for the emulated CPU at its own
rate can still be put through the bench. The weights are untouched; the model just sees its
frames further apart than it was trained on (the bench checks the runtime, not the driving).

Exit status: 0 built (or up to date); 2 bad input or a failed export (the message says which).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

from stlstm.runtime.core.errors import StlstmError, exit_with

REPO = Path(__file__).resolve().parent.parent
DEFAULT_OUT = REPO / ".hil" / "models" / "stlstm-tiny.onnx"
DEFAULT_RATE_HZ = 4.0  # the bench's rate in the VM: tests/hil/test_hil_run.py says why
STAMP_FORMAT = 1
# The code a rebuilt model depends on (a change here rebuilds it).
CODE_GLOBS = (
    "models/*.py",
    "export/*.py",
    "runtime/contract.py",
    "runtime/preprocess.py",
    "runtime/data/*.py",
    "tools/make_hil_model.py",
)
RATE_KEY = "stlstm.frame_rate_hz"


class HilModelError(StlstmError, RuntimeError):
    """The model cannot be built (one line, for the CLI)."""


@dataclass(frozen=True)
class HilModelConfig:
    """What to build. ``retime``: copy this exported model instead of training one."""

    out: Path = DEFAULT_OUT
    rate_hz: float = DEFAULT_RATE_HZ
    seed: int = 0
    data_spec: str = "synthetic:600:0"
    epochs: int = 8
    retime: Path | None = None
    force: bool = False


def code_hash() -> str:
    """sha256 over the sources the model depends on, in a fixed order."""
    h = hashlib.sha256()
    for pattern in CODE_GLOBS:
        for path in sorted(REPO.glob(pattern)):
            h.update(str(path.relative_to(REPO)).encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def stamp_of(cfg: HilModelConfig) -> dict:
    stamp = {"format": STAMP_FORMAT, "rate_hz": cfg.rate_hz, "code": code_hash()}
    if cfg.retime is None:
        stamp.update(
            model="stlstm", preset="tiny", seed=cfg.seed, data=cfg.data_spec, epochs=cfg.epochs
        )
    else:
        stamp["retime"] = {p.name: _file_sha256(p) for p in _model_files(cfg.retime)}
    return stamp


def stamp_path(out: Path) -> Path:
    return out.with_name(out.name.removesuffix(".onnx") + ".stamp.json")


def stream_paths(out: Path) -> tuple[Path, Path]:
    stem = out.name.removesuffix(".onnx")
    return out.with_name(stem + ".stream_head.onnx"), out.with_name(stem + ".stream_tail.onnx")


def up_to_date(cfg: HilModelConfig, stamp: dict) -> bool:
    files = [cfg.out, *stream_paths(cfg.out), stamp_path(cfg.out)]
    if cfg.force or not all(p.is_file() for p in files):
        return False
    try:
        return json.loads(stamp_path(cfg.out).read_text()) == stamp
    except (OSError, json.JSONDecodeError):
        return False


# ---------------------------------------------------------------- the tiny ST-LSTM


def build_tiny(cfg: HilModelConfig, log) -> None:
    """Train the tiny ST-LSTM briefly, set its frame rate, export it with its split."""
    import torch

    from stlstm.export.cli import ExportConfig, ExportFailed, run_export
    from stlstm.models.checkpoint import load_checkpoint, save_checkpoint
    from stlstm.models.train import TrainConfig, train

    torch.set_num_threads(1)  # the same floating-point order on every run
    with tempfile.TemporaryDirectory(prefix="hil-model-") as tmp:
        train_dir = Path(tmp) / "train"
        summary = train(
            TrainConfig(
                model="stlstm",
                preset="tiny",
                data_spec=cfg.data_spec,
                epochs=cfg.epochs,
                out_dir=train_dir,
                seed=cfg.seed,
                threads=1,
                progress=False,
            )
        )
        log(
            f"trained stlstm/tiny {cfg.epochs} epochs on {cfg.data_spec}: val RMSE "
            f"{summary['val_rmse_deg']:.2f} deg (zero predictor {summary['zero_rmse_deg']:.2f})"
        )
        net, meta, _ = load_checkpoint(train_dir / "best.ckpt", "stlstm", "tiny")
        meta = replace(meta, frame_rate_hz=cfg.rate_hz, train_seconds=0.0)
        ckpt = cfg.out.with_name(cfg.out.name.removesuffix(".onnx") + ".ckpt")
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        save_checkpoint(ckpt, net, meta)
    try:
        run_export(
            ExportConfig(
                checkpoint=ckpt,
                output=cfg.out,
                stream=True,
                expect_model="stlstm",
                expect_preset="tiny",
                threads=1,
                latency_runs=20,
            ),
            log,
        )
    except ExportFailed as exc:
        raise HilModelError(f"stlstm-export {ckpt}: {exc}") from None


# ---------------------------------------------------------------- retiming an exported model


def _model_files(src: Path) -> list[Path]:
    if not src.is_file():
        raise HilModelError(f"{src}: no such model file")
    return [src, *(p for p in stream_paths(src) if p.is_file())]


def _file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def retime(cfg: HilModelConfig, log) -> None:
    """Copy ``cfg.retime`` (+ split) to ``cfg.out`` with ``frame_rate_hz`` = ``cfg.rate_hz``."""
    import onnx

    src = cfg.retime
    assert src is not None
    names = dict(zip(_model_files(src), [cfg.out, *stream_paths(cfg.out)], strict=False))
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    for source, dest in names.items():
        model = onnx.load(str(source))
        props = {p.key: p for p in model.metadata_props}
        if RATE_KEY not in props:
            raise HilModelError(f"{source}: no {RATE_KEY} in its metadata (not a stlstm model)")
        log(f"{source.name}: frame_rate_hz {props[RATE_KEY].value} -> {cfg.rate_hz:g}")
        props[RATE_KEY].value = str(float(cfg.rate_hz))
        for key in ("stlstm.stream_head_file", "stlstm.stream_tail_file"):
            if key in props and props[key].value:  # the copies' own names
                head, tail = stream_paths(cfg.out)
                props[key].value = (head if key.endswith("head_file") else tail).name
        onnx.save(model, str(dest))
    missing = [p for p in stream_paths(cfg.out) if not p.is_file()]
    if missing:
        raise HilModelError(f"{src}: no streaming split beside it ({missing[0].name} missing)")


# ---------------------------------------------------------------- checking what was written


def check_written(cfg: HilModelConfig) -> str:
    """Read the result back the way the runtime does; returns a one-line summary."""
    from stlstm.runtime.core.contract import GRAPH_UNROLLED
    from stlstm.runtime.model_file import read_graph_file

    contract = read_graph_file(cfg.out, GRAPH_UNROLLED).contract
    if contract.frame_rate_hz != cfg.rate_hz or not contract.stream_head_file:
        raise HilModelError(
            f"{cfg.out}: contract says {contract.frame_rate_hz:g} Hz, split "
            f"{contract.stream_head_file!r}; expected {cfg.rate_hz:g} Hz, a split"
        )
    return (
        f"{contract.model}/{contract.preset} {contract.input_height_px}x"
        f"{contract.input_width_px} at {contract.frame_rate_hz:g} Hz, split "
        f"{contract.stream_head_file} + {contract.stream_tail_file}"
    )


def make(cfg: HilModelConfig, log) -> bool:
    """Build ``cfg.out`` unless it is up to date; True when it was (re)built."""
    if cfg.rate_hz <= 0:
        raise HilModelError(f"--rate-hz must be > 0, found {cfg.rate_hz:g}")
    stamp = stamp_of(cfg)
    if up_to_date(cfg, stamp):
        log(f"{cfg.out} is up to date ({check_written(cfg)})")
        return False
    stamp_path(cfg.out).unlink(missing_ok=True)
    if cfg.retime is None:
        build_tiny(cfg, log)
    else:
        retime(cfg, log)
    log(f"wrote {cfg.out} ({check_written(cfg)})")
    stamp_path(cfg.out).write_text(json.dumps(stamp, indent=1, sort_keys=True) + "\n")
    return True


def parse_args(argv: list[str] | None) -> HilModelConfig:
    d = HilModelConfig()
    p = argparse.ArgumentParser(prog="make_hil_model.py", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--out",
        type=Path,
        default=d.out,
        help="MODEL.onnx to write (default .hil/models/stlstm-tiny.onnx)",
    )
    p.add_argument(
        "--rate-hz",
        type=float,
        default=d.rate_hz,
        help="the contract's frame rate (default %(default)s)",
    )
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--data", default=d.data_spec, help="training data (default %(default)s)")
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument(
        "--retime",
        type=Path,
        metavar="SRC.onnx",
        help="copy this exported model with only its frame rate changed",
    )
    p.add_argument("--force", action="store_true", help="rebuild even when up to date")
    a = p.parse_args(argv)
    return HilModelConfig(
        out=a.out.resolve(),
        rate_hz=a.rate_hz,
        seed=a.seed,
        data_spec=a.data,
        epochs=a.epochs,
        retime=a.retime.resolve() if a.retime else None,
        force=a.force,
    )


def main(argv: list[str] | None = None) -> int:
    cfg = parse_args(argv)

    def log(message: str) -> None:
        print(f"make_hil_model: {message}", file=sys.stderr, flush=True)

    try:
        make(cfg, log)
    except StlstmError as exc:  # HilModelError, the runtime's ContractError, ModelFileError
        return exit_with("make_hil_model", exc)
    except (ValueError, OSError) as exc:
        print(f"make_hil_model: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
