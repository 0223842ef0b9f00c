"""State what an exported model's angle means, for a model exported before the angle convention.

    .venv/bin/python tools/migrate_angle_contract.py MODEL.onnx [MORE.onnx ...] \\
        --quantity steering_wheel_angle [--ratio R] [--negate] [--report MODEL.json]

A model exported before ``stlstm.runtime.core.angle`` has no ``steering_quantity`` /
``steering_sign`` in its contract, and the runtime refuses it. Only its owner knows what its labels
were; this tool writes what they say, in place: ``--quantity`` (``steering_wheel_angle`` |
``road_wheel_angle``), positive = left. Where the model's output must change to mean that, the
change is exact and in the graph: ``--ratio R`` appends ``Mul(R)`` to the steering output (a
road-wheel model becomes a steering-wheel one: the project's synthetic drive states R = 15),
``--negate`` its sign (a model of the Udacity simulator's positive-right labels). The contract's
angle figures (range, validation RMSE / MAE, ``metric.*_deg`` extras, parity differences) are scaled
alike, and ``extra.angle_migration`` records what was done. Every file named (the unrolled graph,
its streaming halves, an INT8 twin) gets the same change; the streaming tail has no steering output
and only its contract changes. ``--report`` scales the angle figures of a shipped model's JSON
(``training`` and ``export``) and adds a ``migration`` entry. """

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import helper, numpy_helper

from stlstm.export.metadata import read_contract
from stlstm.runtime.core.angle import QUANTITIES, SIGN_LEFT
from stlstm.runtime.core.contract import KEY_PREFIX

_SIGNED = ("steering_min_deg", "steering_max_deg")  # every other *_deg figure is a magnitude


def _scale_output(model: onnx.ModelProto, output: str, factor: float) -> bool:
    """``output`` := ``factor`` x the old ``output``; False when the graph has no such output."""
    graph = model.graph
    if output not in {o.name for o in graph.output}:
        return False
    raw = output + "_before_angle_migration"
    for node in graph.node:
        node.output[:] = [raw if o == output else o for o in node.output]
        node.input[:] = [raw if i == output else i for i in node.input]
    const = output + "_angle_factor"
    graph.initializer.append(numpy_helper.from_array(np.array(factor, np.float32), const))
    graph.node.append(helper.make_node("Mul", [raw, const], [output], name="angle_migration"))
    return True


def _scaled(key: str, value: float, factor: float) -> float:
    """An angle figure in the new meaning: ranges follow the sign, magnitudes do not."""
    if key == "train_loss":  # deg^2
        return value * factor**2
    return value * factor if key in _SIGNED else value * abs(factor)


def _is_angle(key: str) -> bool:
    return key.endswith("_deg") or key == "train_loss"


def migrate(path: Path, quantity: str, factor: float, what: str) -> None:
    """Rewrite ``path`` in place: the output x ``factor``, the contract in the new meaning."""
    model = onnx.load(str(path))
    props = {p.key: p.value for p in model.metadata_props}
    output = props.get(KEY_PREFIX + "output_name", "")
    if KEY_PREFIX + "steering_min_deg" not in props:
        raise SystemExit(f"{path}: no stlstm contract in its metadata: not an stlstm model")
    if KEY_PREFIX + "steering_quantity" in props:
        raise SystemExit(
            f"{path}: already states its quantity "
            f"({props[KEY_PREFIX + 'steering_quantity']}): nothing to migrate"
        )
    scaled = factor != 1.0 and _scale_output(model, output, factor)
    for key, raw in list(props.items()):
        name = key[len(KEY_PREFIX) :].removeprefix("extra.").removeprefix("metric.")
        if key.startswith(KEY_PREFIX) and _is_angle(name):
            with contextlib.suppress(ValueError):
                props[key] = repr(_scaled(name, float(raw), factor))
    lo, hi = (float(props[KEY_PREFIX + k]) for k in ("steering_min_deg", "steering_max_deg"))
    props[KEY_PREFIX + "steering_min_deg"], props[KEY_PREFIX + "steering_max_deg"] = (
        repr(min(lo, hi)),
        repr(max(lo, hi)),
    )
    props[KEY_PREFIX + "steering_quantity"] = quantity
    props[KEY_PREFIX + "steering_sign"] = SIGN_LEFT
    props[KEY_PREFIX + "extra.angle_migration"] = what + (
        "" if scaled or factor == 1.0 else " (this graph has no steering output)"
    )
    del model.metadata_props[:]
    for k, v in props.items():
        model.metadata_props.add(key=k, value=v)
    contract = read_contract(model, str(path))  # complete now: every field checked
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    print(
        f"{path}: {contract.steering_convention.describe()}"
        + (f", output x {factor:g}" if scaled else "")
    )


def _scale_json(node, factor: float):
    if isinstance(node, dict):
        out = {
            k: (
                _scaled(k, v, factor)
                if _is_angle(k) and isinstance(v, (int, float)) and not isinstance(v, bool)
                else _scale_json(v, factor)
            )
            for k, v in node.items()
        }
        if "steering_min_deg" in out and "steering_max_deg" in out:
            lo, hi = out["steering_min_deg"], out["steering_max_deg"]
            out["steering_min_deg"], out["steering_max_deg"] = min(lo, hi), max(lo, hi)
        return out
    if isinstance(node, list):
        return [_scale_json(v, factor) for v in node]
    return node


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("models", nargs="+", type=Path, metavar="MODEL.onnx")
    p.add_argument(
        "--quantity", required=True, choices=QUANTITIES, help="what the (converted) output is"
    )
    p.add_argument(
        "--ratio",
        type=float,
        default=1.0,
        help="multiply the output by this (road-wheel -> steering-wheel: the ratio)",
    )
    p.add_argument("--negate", action="store_true", help="the old output was positive = right")
    p.add_argument("--report", type=Path, help="a shipped model's JSON to scale alike")
    a = p.parse_args(argv)
    if not a.ratio > 0:
        p.error(f"--ratio: expected > 0, found {a.ratio}")
    factor = -a.ratio if a.negate else a.ratio
    what = (
        f"{a.quantity}, positive left = {factor:g} x the model's trained output "
        f"(tools/migrate_angle_contract.py)"
    )
    for path in a.models:
        migrate(path, a.quantity, factor, what)
    if a.report:
        doc = _scale_json(json.loads(a.report.read_text()), factor)
        doc["migration"] = {
            "quantity": a.quantity,
            "sign": SIGN_LEFT,
            "factor": factor,
            "tool": "tools/migrate_angle_contract.py",
            "note": "every *_deg figure above is the trained one x factor",
        }
        a.report.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
        print(f"{a.report}: angle figures x {factor:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
