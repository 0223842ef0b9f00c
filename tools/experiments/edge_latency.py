"""Re-time the edge-study graphs: 3 interleaved rounds, the least of the rounds' medians.

Usage: .venv/bin/python tools/experiments/edge_latency.py EDGE_STUDY_OUT_DIR
       (the folder tools/experiments/edge_study.py wrote)
"""

import json
import sys
from pathlib import Path

import numpy as np
from onnxruntime import InferenceSession

from stlstm.export.folding import fold_stlstm
from stlstm.export.onnx_export import build_graph
from stlstm.export.ortutil import Latency, make_session, measure_latency
from stlstm.export.streaming import build_split
from stlstm.models.checkpoint import load_checkpoint
from stlstm.models.registry import STLSTM_PRESETS
from stlstm.models.stlstm import STLSTM, STLSTMConfig
from stlstm.runtime.session import zero_feeds

root = Path(sys.argv[1])
sessions: dict[tuple[str, str], tuple[InferenceSession, dict[str, np.ndarray]]] = {}
for h, w in [(32, 64), (48, 96), (64, 128)]:
    name = f"s{h}x{w}"
    STLSTM_PRESETS[name] = STLSTMConfig(name, h, w, pool=2)
    net, _meta, _payload = load_checkpoint(root / name / "best.ckpt")
    if not isinstance(net, STLSTM):
        sys.exit(f"{root / name / 'best.ckpt'}: not an ST-LSTM checkpoint")
    graph = build_graph(net)
    head, _tail = build_split(fold_stlstm(net.eval()))
    for label, model, thr in (
        ("unrolled-2t", graph, 2),
        ("unrolled-1t", graph, 1),
        ("head-2t", head, 2),
        ("head-1t", head, 1),
    ):
        s = make_session(model, threads=thr)
        sessions[(f"{h}x{w}", label)] = (s, zero_feeds(s))
res: dict[tuple[str, str], list[Latency]] = {k: [] for k in sessions}
for _round in range(3):
    for k, (s, f) in sessions.items():
        res[k].append(measure_latency(s, f, runs=200, warmup=20))
out: dict[str, dict[str, dict[str, float]]] = {}
for (size, label), lats in res.items():
    out.setdefault(size, {})[label] = {
        "median_ms": min(lat.median_ms for lat in lats),
        "p99_ms": sorted(lat.p99_ms for lat in lats)[1],
    }
print(json.dumps(out, indent=1))
(root / "latency.json").write_text(json.dumps(out, indent=1))
