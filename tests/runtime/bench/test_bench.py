"""stlstm-bench on the ST-LSTM ``tiny`` preset, few frames: the report is complete and well formed.

No assertion on speed (the machine is shared): only that every way ran through the real loop,
every figure is there and consistent (p50 <= p90 <= p99 <= max), the JSON and PNG are written.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from stlstm.runtime.bench import cli as bench
from stlstm.runtime.bench import ort_profile, roofline, stats
from stlstm.runtime.bench import ways as bench_ways
from tests.onnx_fixtures import write_mean_model

FRAMES = 12
# What every report holds, and every benched way (the loop's; torch eager: TORCH_KEYS).
REQUIRED_KEYS = (
    "report_version",
    "command",
    "machine",
    "config",
    "model",
    "graphs",
    "ways",
    "targets",
    "ort_profile",
    "sweep",
    "plot",
)
MACHINE_KEYS = ("cpu_model", "cores_used", "onnxruntime", "peak")
STATS_KEYS = tuple(f.name for f in dataclasses.fields(stats.LatencyStats))
WAY_KEYS = (
    "available",
    "runner",
    "stages",
    "service",
    "end_to_end",
    "paced",
    "free_run",
    "sustained_fps",
    "max_rate_hz",
    "peak_rss_mb",
    "vs_torch",
    "vs_unrolled",
    "roofline",
)
TORCH_KEYS = ("available", "stages", "threads", "torch", "vs_torch", "vs_unrolled", "peak_rss_mb")


def export_tiny(folder: Path) -> tuple[Path, Path]:
    """A random-weights tiny ST-LSTM checkpoint and its unrolled + streaming ONNX files, built
    with the exporter's graph builders (its CLI's parity checks are tested elsewhere)."""
    from stlstm.export.folding import fold_stlstm
    from stlstm.export.metadata import contract_from_meta, write_contract
    from stlstm.export.onnx_export import build_graph
    from stlstm.export.onnx_graph import OPSET
    from stlstm.export.streaming import build_split, stream_file_names
    from stlstm.models.checkpoint import file_sha256, load_checkpoint
    from stlstm.models.stlstm import STLSTM
    from stlstm.runtime.core.contract import GRAPH_STREAM_HEAD, GRAPH_STREAM_TAIL
    from tests.export_fixtures import make_checkpoint

    ckpt = make_checkpoint(folder / "tiny.ckpt")
    net, meta, _ = load_checkpoint(ckpt)
    sha = file_sha256(ckpt)
    model = folder / "tiny.onnx"
    head_name, tail_name = stream_file_names(model.name)
    unrolled = build_graph(net)
    assert isinstance(net, STLSTM)
    head, tail = build_split(fold_stlstm(net))
    write_contract(
        unrolled,
        contract_from_meta(
            meta, sha, OPSET, stream_head_file=head_name, stream_tail_file=tail_name
        ),
    )
    write_contract(head, contract_from_meta(meta, sha, OPSET, graph_kind=GRAPH_STREAM_HEAD))
    write_contract(tail, contract_from_meta(meta, sha, OPSET, graph_kind=GRAPH_STREAM_TAIL))
    model.write_bytes(unrolled.SerializeToString())
    (folder / head_name).write_bytes(head.SerializeToString())
    (folder / tail_name).write_bytes(tail.SerializeToString())
    return model, ckpt


@pytest.fixture(scope="module")
def tiny_files(tmp_path_factory) -> tuple[Path, Path]:
    return export_tiny(tmp_path_factory.mktemp("bench-model"))


@pytest.fixture(scope="module")
def bench_run(tiny_files, tmp_path_factory) -> tuple[int, dict, Path, str]:
    model, ckpt = tiny_files
    out = tmp_path_factory.mktemp("bench-out")
    argv = [
        "--model",
        str(model),
        "--checkpoint",
        str(ckpt),
        "--frames",
        str(FRAMES),
        "--warmup",
        "3",
        "--rate",
        "50",
        "--measure-s",
        "0.02",
        "--json",
        str(out / "bench.json"),
        "--plot",
        str(out / "bench.png"),
        "--ort-profile",
        str(out / "prof"),
    ]
    text = io.StringIO()
    affinity = os.sched_getaffinity(0)
    try:
        rc = bench.main(argv, out=text)
    finally:
        bench_ways.set_affinity(affinity)  # the bench pins every thread of the process
    report = json.loads((out / "bench.json").read_text()) if rc == 0 else {}
    return rc, report, out, text.getvalue()


def _check_stats(d: dict, where: str) -> None:
    for key in STATS_KEYS:
        assert key in d, f"{where}: missing {key}"
    assert d["count"] > 0, where
    assert d["min_ms"] <= d["p50_ms"] <= d["p90_ms"] <= d["p99_ms"] <= d["max_ms"], where
    assert d["min_ms"] <= d["mean_ms"] <= d["max_ms"], where
    assert all(math.isfinite(d[k]) and d[k] >= 0 for k in STATS_KEYS[1:]), where


@pytest.mark.torch  # the tiny ST-LSTM is exported from torch
def test_report_complete(bench_run):
    rc, report, _out, text = bench_run
    assert rc == 0, text
    for key in REQUIRED_KEYS:
        assert key in report, key
    for key in MACHINE_KEYS:
        assert key in report["machine"], key
    peak = report["machine"]["peak"]
    assert peak["gemm_gflops"] > 0 and peak["read_gb_s"] > 0 and peak["copy_gb_s"] > 0
    assert report["model"]["preset"] == "tiny"
    assert report["command"].startswith("stlstm-bench --model")
    assert set(report["ways"]) == {
        bench_ways.WAY_UNROLLED,
        bench_ways.WAY_STREAMING,
        bench_ways.WAY_INT8_UNROLLED,
        bench_ways.WAY_INT8_STREAMING,
        bench_ways.WAY_TORCH,
    }
    assert report["ways"][bench_ways.WAY_INT8_UNROLLED] == {
        "available": False,
        "reason": "no INT8 model (export with --int8, or pass --int8 PATH)",
    }
    assert "way" in text and "ort_streaming" in text  # the table was printed
    cls = report["machine"]["cpu_class"]
    assert cls and report["targets"]["cpu_class"] == cls
    figure_lines = [
        line
        for line in text.splitlines()
        if line.startswith(("roofline:", "target ", "stages ", "bus owner ", "ort_"))
        and "(not run" not in line
    ]
    assert any(line.startswith("bus owner ort_streaming") for line in figure_lines)
    assert figure_lines and all(line.rstrip().endswith((f"[{cls}]", cls)) for line in figure_lines)


@pytest.mark.torch  # the tiny ST-LSTM is exported from torch
@pytest.mark.parametrize("way", [bench_ways.WAY_UNROLLED, bench_ways.WAY_STREAMING])
def test_loop_ways(bench_run, way):
    _, report, _, _ = bench_run
    w = report["ways"][way]
    for key in WAY_KEYS:
        assert key in w, key
    assert w["available"] is True
    assert w["runner"] == ("streaming" if way == bench_ways.WAY_STREAMING else "unrolled")
    for stage in bench_ways.STAGES:
        _check_stats(w["stages"][stage], f"{way} {stage}")
    _check_stats(w["service"], f"{way} service")
    _check_stats(w["end_to_end"], f"{way} end_to_end")
    paced = w["paced"]
    assert paced["frames"] + paced["dropped"] == FRAMES  # a loaded machine may drop one
    assert w["end_to_end"]["count"] == paced["frames"] - 2  # the first two windows not full
    # Through the real loop: every frame's command reached the virtual bus, MCAP written.
    for name in ("paced", "free_run"):
        p = w[name]
        # one command per frame, and the inactive ones of the deadline (start-up) and the end
        assert p["can_commands_received"] == p["commands"] >= p["frames"] + 1, (name, p)
        assert p["can_errors"] == 0
        assert p["mcap_messages"] >= 8 * p["frames"]
        assert p["cpu_use"] is not None and p["cpu_use"] > 0
        assert p["host_steal"] is None or 0.0 <= p["host_steal"] <= 1.0
    assert w["free_run"]["frames"] == FRAMES and w["free_run"]["dropped"] == 0
    assert w["cpu_class"] == report["machine"]["cpu_class"]
    owner = w["bus_owner"]  # the default way is timed through the bus owner's process too
    if way != bench_ways.WAY_STREAMING:
        assert owner is None
    else:
        assert owner["pass"]["frames"] + owner["pass"]["dropped"] == FRAMES
        assert owner["owner_stats"]["forwarded"] >= owner["pass"]["frames"]
        assert 0 < owner["hop_ms"]["p50"] <= owner["hop_ms"]["p99"]
        # the round trip the control thread waits contains the owner's hop
        assert owner["round_trip"]["p50_ms"] >= owner["hop_ms"]["p50"]
        # decision -> frame on the bus: the frames' own times, within the CAN stage, both passes
        assert 0 < owner["to_bus"]["p50_ms"] <= owner["round_trip"]["p50_ms"]
        assert 0 < owner["direct_to_bus"]["p50_ms"] <= w["stages"]["can"]["p99_ms"]
        assert owner["added_ms"]["p50"] == pytest.approx(
            owner["to_bus"]["p50_ms"] - owner["direct_to_bus"]["p50_ms"]
        )
        assert owner["pass"]["can_commands_received"] >= owner["pass"]["frames"]
    assert w["sustained_fps"] > 0 and w["peak_rss_mb"] > 0
    assert w["max_rate_hz"]["p99"] <= w["max_rate_hz"]["mean"]
    assert w["vs_unrolled"]["frames_compared"] == FRAMES - 2
    assert w["vs_unrolled"]["max_abs_diff_deg"] <= 1e-4  # the split reproduces the graph
    assert w["vs_torch"]["infer_p50_speedup"] > 0
    for side in ("critical_path", "per_frame"):
        r = w["roofline"][side]
        assert r["flops"] > 0 and r["weight_bytes"] > 0 and r["bound_ms"] > 0
        assert r["bound_by"] in ("compute", "memory")
        assert r["fraction_of_roofline"] > 0


@pytest.mark.torch  # the tiny ST-LSTM is exported from torch
def test_torch_eager_same_weights(bench_run):
    _, report, _, _ = bench_run
    t = report["ways"][bench_ways.WAY_TORCH]
    for key in TORCH_KEYS:
        assert key in t, key
    _check_stats(t["stages"]["infer"], "torch infer")
    assert t["vs_torch"]["infer_p50_speedup"] == pytest.approx(1.0)
    assert t["vs_unrolled"]["frames_compared"] == FRAMES - 2
    assert t["vs_unrolled"]["max_abs_diff_deg"] < 1e-3  # same checkpoint, same frames


@pytest.mark.torch  # the tiny ST-LSTM is exported from torch
def test_graph_costs(bench_run, tiny_files):
    _, report, _, _ = bench_run
    model, _ = tiny_files
    graphs = report["graphs"]
    assert {Path(p).name for p in graphs} == {
        "tiny.onnx",
        "tiny.stream_head.onnx",
        "tiny.stream_tail.onnx",
    }
    unrolled = graphs[str(model)]
    assert unrolled["mac_flops"] > 0.5 * unrolled["flops"] > 0
    # ~47k parameters in the tiny preset (dense 3*1*14*30 -> 32 dominates), fp32 after folding.
    assert 100_000 < unrolled["weight_bytes"] < 400_000


@pytest.mark.torch  # the tiny ST-LSTM is exported from torch
def test_outputs_written(bench_run):
    _, report, out, text = bench_run
    png = out / "bench.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert report["plot"] == {"path": str(png), "error": None}
    prof = report["ort_profile"]
    assert set(prof) == {bench_ways.WAY_UNROLLED, bench_ways.WAY_STREAMING}
    assert set(prof[bench_ways.WAY_STREAMING]) == {"head", "tail"}
    top = prof[bench_ways.WAY_UNROLLED]["unrolled"]
    assert Path(top["file"]).is_file() and top["runs"] > 0
    assert top["by_op_type"] and "costliest operators" in text
    times = [s["mean_us_per_run"] for s in top["by_op_type"]]
    assert times == sorted(times, reverse=True)
    targets = report["targets"]
    assert targets["p99_ms"] is None and set(targets["ways"]) == {
        bench_ways.WAY_UNROLLED,
        bench_ways.WAY_STREAMING,
    }
    # torch eager ran: each way's speed-up is judged against the 7x target
    assert targets["torch_speedup"] == 7.0
    for name, way in targets["ways"].items():
        speedup = report["ways"][name]["vs_torch"]["infer_p50_speedup"]
        assert way["torch_speedup_ok"] == (speedup >= 7.0)


@pytest.mark.torch  # the tiny ST-LSTM is exported from torch
def test_bad_input_one_line_error(tiny_files, capsys):
    model, _ = tiny_files
    assert bench.main(["--model", str(model.with_name("missing.onnx"))]) == 1  # input
    err = capsys.readouterr().err.strip()
    assert err.startswith("stlstm-bench: error: --model") and "\n" not in err
    assert bench.main(["--model", str(model), "--cores", "999"]) == 2
    assert "--cores: 999 not usable" in capsys.readouterr().err
    assert bench.main(["--model", str(model), "--frames", "2"]) == 2
    assert "--frames: at least 5" in capsys.readouterr().err
    from tests.export_fixtures import make_checkpoint

    other = make_checkpoint(model.with_name("other.ckpt"), seed=1)
    assert bench.main(["--model", str(model), "--checkpoint", str(other)]) == 1
    assert "not the same weights" in capsys.readouterr().err


def test_stats_and_roofline_units():
    s = stats.summarize_ms([1.0, 2.0, 3.0, 4.0, 100.0])
    assert s.p50_ms == 3.0 and s.max_ms == 100.0 and s.count == 5
    assert s.p50_ms <= s.p90_ms <= s.p99_ms <= s.max_ms
    assert stats.summarize_ns([1_000_000, 3_000_000]).mean_ms == pytest.approx(2.0)
    with pytest.raises(stats.StatsError, match="no samples"):
        stats.summarize_ms([], "x")
    with pytest.raises(stats.StatsError, match="sample 1 is not finite"):
        stats.summarize_ms([1.0, float("nan")], "x")
    # A 3x3 conv of 8 -> 32 channels on 16x32: 2 * (32*16*32) * (8*3*3) FLOPs.
    flops, cat = roofline.node_flops(
        "Conv", [(1, 8, 16, 32), (32, 8, 3, 3), (32,)], [(1, 32, 16, 32)]
    )
    assert (flops, cat) == (2 * 32 * 16 * 32 * 72, "mac")
    assert roofline.node_flops("Gemm", [(1, 1260), (32, 1260)], [(1, 32)]) == (2 * 32 * 1260, "mac")
    assert roofline.node_flops("Sigmoid", [(1, 8, 4, 4)], [(1, 8, 4, 4)]) == (128, "elementwise")
    assert roofline.node_flops("Reshape", [(1, 8)], [(8,)]) == (0, "none")
    peak = roofline.MachinePeak(
        gemm_gflops=100.0,
        int8_gops=400.0,
        read_gb_s=10.0,
        copy_gb_s=20.0,
        gemm_gflops_all=100.0,
        gemm_gflops_1thread=50.0,
        read_gb_s_all=10.0,
        read_gb_s_1thread=10.0,
        int8_gops_all=400.0,
        int8_gops_1thread=200.0,
        read_bytes=1 << 20,
        gemm_n=64,
        threads=2,
    )
    p = roofline.roofline_point(flops=10**9, weight_bytes=10**7, latency_ms=20.0, peak=peak)
    assert p.bound_by == "compute" and p.bound_ms == pytest.approx(10.0)
    assert p.fraction_of_roofline == pytest.approx(0.5)
    # the same arithmetic on the integer units: bound by the 4x faster INT8 rate, then memory
    q = roofline.roofline_point(10**9, 10**7, 20.0, peak, integer_flops=10**9)
    assert q.bound_by == "compute" and q.bound_ms == pytest.approx(2.5)
    r = roofline.roofline_point(10**9, 4 * 10**7, 20.0, peak, integer_flops=10**9)
    assert r.bound_by == "memory" and r.bound_ms == pytest.approx(4.0)


def test_integer_convolution_flops_are_counted(tmp_path):
    """onnxruntime's profile leaves QLinearConv's prepacked weight out of its shapes: the cost
    count takes the weight's dims from the file, so an integer convolution costs what the same
    float one does, on the integer units."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    def scalar(name, value, dtype):
        return numpy_helper.from_array(np.array(value, dtype), name)

    w = numpy_helper.from_array(np.ones((8, 4, 3, 3), np.int8), "w")
    inits = [
        w,
        scalar("xs", 0.1, np.float32),
        scalar("xz", 0, np.uint8),
        numpy_helper.from_array(np.full(8, 0.01, np.float32), "ws"),
        numpy_helper.from_array(np.zeros(8, np.int8), "wz"),
        scalar("ys", 0.2, np.float32),
        scalar("yz", 0, np.uint8),
    ]
    node = helper.make_node(
        "QLinearConv",
        ["x", "xs", "xz", "w", "ws", "wz", "ys", "yz"],
        ["y"],
        name="conv",
        kernel_shape=[3, 3],
        pads=[1, 1, 1, 1],
    )
    graph = helper.make_graph(
        [node],
        "qconv",
        [helper.make_tensor_value_info("x", TensorProto.UINT8, [1, 4, 6, 10])],
        [helper.make_tensor_value_info("y", TensorProto.UINT8, [1, 8, 6, 10])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.save(model, tmp_path / "qconv.onnx")
    cost = roofline.graph_cost(tmp_path / "qconv.onnx")
    assert cost.flops == cost.mac_flops == cost.integer_flops == 2 * (8 * 6 * 10) * (4 * 3 * 3)


def test_host_steal_is_read_from_proc_stat(tmp_path):
    stat = tmp_path / "stat"
    stat.write_text("cpu  100 0 50 800 10 0 0 40 0 0\ncpu0 1 2 3\n")
    before = bench_ways.cpu_jiffies(str(stat))
    assert before == (40, 1000)
    stat.write_text("cpu  150 0 70 1000 10 0 0 70 0 0\n")
    after = bench_ways.cpu_jiffies(str(stat))
    assert bench_ways.steal_between(before, after) == pytest.approx(30 / 300)
    assert bench_ways.steal_between(before, None) is None
    assert bench_ways.cpu_jiffies(str(tmp_path / "missing")) is None
    stat.write_text("intr 1 2 3\n")
    assert bench_ways.cpu_jiffies(str(stat)) is None


def test_int8_gemm_probe_is_a_valid_onnx_model_and_measures():
    """The hand-written probe model (the runtime has no onnx package) passes onnx.checker and
    computes the integer product; its rate is a positive number."""
    onnx = pytest.importorskip("onnx")
    rng = np.random.default_rng(1)
    b = rng.integers(-127, 128, (16, 8), dtype=np.int8)
    model = roofline.int8_gemm_model(b)
    onnx.checker.check_model(onnx.load_from_string(model))
    from stlstm.runtime.core.config import SessionConfig
    from stlstm.runtime.session import build_session

    a = rng.integers(0, 256, (16, 16), dtype=np.uint8)
    y = build_session(model, SessionConfig()).run(None, {"a": a})[0]
    assert_u8s8_product(y, a, b)
    assert roofline.measure_int8_gemm_gops(1, n=64, min_time_s=0.01) > 0


def assert_u8s8_product(y: np.ndarray, a: np.ndarray, b: np.ndarray) -> None:
    """onnxruntime's u8 x s8 product, judged by what this CPU's kernel is (its own flags):
    exact where it sums in int32 (VNNI, AMX, ARM, SSE); elsewhere (AVX2 ``vpmaddubsw``) each
    pair of products saturates at int16, so each output is off by at most K/2 times the
    largest overshoot of a pair, and never at all where no pair can reach the limit."""
    from stlstm.runtime.core.cpu import INT16_MAX, read_cpu

    exact = a.astype(np.int64) @ b.astype(np.int64)
    cpu = read_cpu()
    if cpu.u8s8_exact:
        np.testing.assert_array_equal(y, exact, err_msg=cpu.describe())
        return
    k = a.shape[1]
    pair_max = 2 * 255 * 128
    bound = (k // 2 + k % 2) * (pair_max - INT16_MAX)
    assert np.abs(y - exact).max() <= bound, cpu.describe()
    pairs = (
        a[:, : k - k % 2].reshape(len(a), -1, 2).astype(np.int64)[:, :, None, :]
        * b[: k - k % 2].reshape(-1, 2, b.shape[1]).transpose(0, 2, 1).astype(np.int64)[None]
    )
    safe = np.abs(pairs.sum(axis=-1)).max(axis=1) <= INT16_MAX  # (rows, cols): no pair can
    np.testing.assert_array_equal(y[safe], exact[safe], err_msg=cpu.describe())


def test_u8s8_kernel_is_exact_where_the_cpu_flags_say_and_7bit_weights_everywhere():
    """The worst case (u8 255 x s8 127) shows the kernel this CPU's flags predict: the exact
    product where ``u8s8_exact``, a saturated one elsewhere; weights within +-64 (the 7-bit
    weights the INT8 exporter writes for such CPUs) are exact on every CPU."""
    pytest.importorskip("onnx")
    from stlstm.runtime.core.config import SessionConfig
    from stlstm.runtime.core.cpu import SAFE_WEIGHT_ABS_MAX, read_cpu
    from stlstm.runtime.session import build_session

    cpu = read_cpu()
    a = np.full((32, 32), 255, dtype=np.uint8)  # the probe model: a is k x k
    for w, exact_everywhere in (
        (127, False),
        (SAFE_WEIGHT_ABS_MAX, True),
        (-SAFE_WEIGHT_ABS_MAX, True),
    ):
        b = np.full((32, 8), w, dtype=np.int8)
        y = build_session(roofline.int8_gemm_model(b), SessionConfig()).run(None, {"a": a})[0]
        exact = a.astype(np.int64) @ b.astype(np.int64)
        if exact_everywhere or cpu.u8s8_exact:
            np.testing.assert_array_equal(y, exact, err_msg=f"w={w}: {cpu.describe()}")
        else:
            assert np.all(y != exact), f"w={w}: expected saturation on {cpu.describe()}"
    rng = np.random.default_rng(2)
    b7 = rng.integers(-SAFE_WEIGHT_ABS_MAX, SAFE_WEIGHT_ABS_MAX + 1, (64, 16), dtype=np.int8)
    a7 = rng.integers(0, 256, (64, 64), dtype=np.uint8)
    y7 = build_session(roofline.int8_gemm_model(b7), SessionConfig()).run(None, {"a": a7})[0]
    np.testing.assert_array_equal(y7, a7.astype(np.int64) @ b7.astype(np.int64))


def test_profile_summary_orders_by_time():
    events = [
        {"cat": "Session", "name": "model_run", "dur": 10},
        {"cat": "Session", "name": "model_run", "dur": 10},
        {
            "cat": "Node",
            "name": "c_kernel_time",
            "dur": 30,
            "args": {
                "op_name": "Conv",
                "input_type_shape": [{"float": [1, 3, 4, 4]}, {"float": [8, 3, 3, 3]}],
                "output_type_shape": [{"float": [1, 8, 4, 4]}],
                "parameter_size": "864",
            },
        },
        {
            "cat": "Node",
            "name": "s_kernel_time",
            "dur": 50,
            "args": {
                "op_name": "Sigmoid",
                "input_type_shape": [{"float": [1, 8, 4, 4]}],
                "output_type_shape": [{"float": [1, 8, 4, 4]}],
            },
        },
        {"cat": "Node", "name": "s_fence_before", "dur": 5, "args": {"op_name": "Sigmoid"}},
    ]
    nodes = ort_profile.parse_events(events)
    assert [n.name for n in nodes] == ["c", "s"]
    summary = ort_profile.summarize(nodes, ort_profile.model_runs(events))
    assert [s.name for s in summary] == ["Sigmoid", "Conv"]
    assert summary[0].mean_us_per_run == 25.0 and summary[1].flops_per_run == 2 * 128 * 27 // 2
    # Sigmoid: 128 floats in, 128 out, 50 us over the two runs.
    assert summary[0].gb_s == pytest.approx(2 * 128 * 4 / 50e-6 / 1e9)


def test_windows_match_the_loop_preprocessing():
    from stlstm.runtime.core.contract import ModelContract

    contract = ModelContract(
        model="stlstm",
        preset="tiny",
        input_name="clip_u8",
        input_layout="NTHWC",
        input_height_px=16,
        input_width_px=32,
        color_order="RGB",
        clip_len=3,
        frame_rate_hz=20.0,
        output_name="steering_deg",
        steering_units="deg",
        steering_quantity="steering_wheel_angle",
        steering_sign="positive_left",
        steering_min_deg=-25.0,
        steering_max_deg=25.0,
    )
    images = [np.full((160, 320, 3), v, np.uint8) for v in (10, 20, 30, 40)]
    windows = bench_ways.model_windows(images, contract)
    assert [i for i, _ in windows] == [2, 3]
    assert windows[1][1].shape == (1, 3, 16, 32, 3)
    assert [int(windows[1][1][0, t, 0, 0, 0]) for t in range(3)] == [20, 30, 40]


def test_the_bench_runs_without_torch_on_any_exported_model(tmp_path):
    """The edge install's bench: no checkpoint, no torch; the loop's ways on a split model (the
    hand-made mean model of tests/onnx_fixtures.py)."""
    from tests.onnx_fixtures import write_mean_model

    model = write_mean_model(tmp_path / "m", stream=True)
    affinity = os.sched_getaffinity(0)
    try:
        rc = bench.main(
            [
                "--model",
                str(model),
                "--frames",
                "8",
                "--warmup",
                "2",
                "--rate",
                "50",
                "--measure-s",
                "0.02",
                "--json",
                str(tmp_path / "b.json"),
            ],
            out=io.StringIO(),
        )
    finally:
        bench_ways.set_affinity(affinity)
    assert rc == 0
    report = json.loads((tmp_path / "b.json").read_text())
    ways = report["ways"]
    for way in (bench_ways.WAY_UNROLLED, bench_ways.WAY_STREAMING):
        assert ways[way]["available"], way
        _check_stats(ways[way]["end_to_end"], f"{way} end_to_end")
    assert not ways.get(bench_ways.WAY_TORCH, {}).get("available", False)


def test_an_int8_model_of_another_checkpoint_or_not_quantized_is_refused(tmp_path):
    # a MODEL.int8.onnx left beside a later fp32 export of another checkpoint was benched as
    # that model's INT8 (the bench compared model and preset only)
    main = write_mean_model(tmp_path, "m.onnx", checkpoint_sha256="a" * 64)
    write_mean_model(
        tmp_path, "m.int8.onnx", checkpoint_sha256="b" * 64, quantization="int8-qlinear"
    )
    with pytest.raises(
        bench_ways.BenchError,
        match=r"exported from checkpoint sha256 bbbbbbbbbbbb.*not the same model",
    ):
        bench_ways.plan_ways(str(main), None)
    fp32 = write_mean_model(tmp_path / "f", "x.onnx", checkpoint_sha256="a" * 64)
    with pytest.raises(bench_ways.BenchError, match="not quantized"):
        bench_ways.plan_ways(str(main), str(fp32))
    write_mean_model(
        tmp_path, "m.int8.onnx", checkpoint_sha256="a" * 64, quantization="int8-qlinear"
    )
    ways, _ = bench_ways.plan_ways(str(main), None)
    assert [w.name for w in ways] == ["ort_unrolled", "ort_int8_unrolled"]


@pytest.mark.parametrize(
    ("flags", "edge_ms", "paper_ms"),
    [
        ("fpu sse4_1 avx2", 3.0, 50.0),  # AVX2-only x86 (the EPYC)
        ("fpu avx2 avx512f avx512bw avx512_vnni amx_int8", 1.5, 10.0),  # Sapphire Rapids
    ],
)
def test_the_p99_target_is_the_one_set_for_this_cpus_class(monkeypatch, flags, edge_ms, paper_ms):
    from stlstm.runtime.core.cpu import parse_cpuinfo

    text = f"processor\t: 0\nmodel name\t: a CPU\nflags\t\t: {flags}\n"
    monkeypatch.setattr(bench, "read_cpu", lambda: parse_cpuinfo(text, "x86_64"))
    way = {
        "available": True,
        "end_to_end": {"p99_ms": 2.0},
        "sustained_fps": 50.0,
        "paced": {"dropped": 0},
    }
    edge = bench.targets("edge", {"w": way}, 20.0)
    assert edge["p99_ms"] == edge_ms and edge["ways"]["w"]["p99_ok"] == (edge_ms >= 2.0)
    assert bench.targets("paper", {"w": way}, 20.0)["p99_ms"] == paper_ms
