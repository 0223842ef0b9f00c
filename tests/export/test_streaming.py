"""The streaming split: the exact state protocol, and split == unrolled over long sequences."""

from __future__ import annotations

import onnx
import pytest

from stlstm.export.folding import fold_stlstm
from stlstm.export.onnx_export import ExportError, build_graph
from stlstm.export.ortutil import make_session
from stlstm.export.parity import pattern_frames
from stlstm.export.streaming import (
    StreamCheckError,
    build_split,
    check_split,
    head_state_names,
    split_runner,
    stream_file_names,
    tail_state_names,
)
from tests.export_fixtures import randomized_stlstm


@pytest.fixture(scope="module", params=["tiny", "edge"])
def split(request):
    net = randomized_stlstm(request.param, seed=3)
    unrolled = build_graph(net)
    head, tail = build_split(fold_stlstm(net))
    return net, unrolled, head, tail


def _io(model):
    def dims(v):
        return [d.dim_value for d in v.type.tensor_type.shape.dim]

    return (
        {i.name: dims(i) for i in model.graph.input},
        {o.name: dims(o) for o in model.graph.output},
    )


def test_state_protocol_names_and_shapes(split):
    net, _, head, tail = split
    c = net.config
    state = [1, c.filters, c.height_px, c.width_px]
    gates = [1, 4 * c.filters, c.height_px, c.width_px]
    z = [1, 3, (c.height_px - 2) // c.pool, (c.width_px - 2) // c.pool]  # Conv3D (+ pool) output
    frame = [1, c.height_px, c.width_px, 3]
    head_in, head_out = _io(head)
    tail_in, tail_out = _io(tail)
    expect_b = [f"b_{k}{li}" for li in range(1, 5) for k in ("g", "c")] + ["b_z"]
    expect_a = [f"a_{k}{li}" for li in range(1, 5) for k in ("h", "c")] + ["a_z"]
    assert head_state_names(4) == expect_b and tail_state_names(4) == expect_a
    shapes = {
        n: (gates if n.startswith("b_g") else z if n.endswith("_z") else state)
        for n in expect_a + expect_b
    }
    assert head_in == {"frame_u8": frame, **{n: shapes[n] for n in expect_b}}
    assert head_out == {"steering_deg": [1, 1]}
    assert tail_in == {"frame_u8": frame, **{n: shapes[n] for n in expect_a}}
    assert tail_out == {f"next_{n}": shapes[n] for n in expect_a + expect_b}
    assert head.graph.input[0].type.tensor_type.elem_type == onnx.TensorProto.UINT8


def test_only_the_last_step_is_on_the_critical_path(split):
    _, unrolled, head, tail = split

    def count(m, op):
        return sum(n.op_type == op for n in m.graph.node)

    assert count(unrolled, "Conv") == 13  # 3 steps x 4 layers + Conv3D
    # 1 step x 4 layers (W_x only: W_h * H and the i/f peepholes come precomputed) + the newest
    # step's share of the Conv3D
    assert count(head, "Conv") == 5
    # column 1 (zero state) + column 2, 4 layers each; W_h * H of column 2 for the head; the
    # Conv3D shares of steps 1 and 2
    assert count(tail, "Conv") == 14
    assert count(head, "Concat") == 0 and count(head, "Transpose") == 1  # the frame's NHWC -> NCHW
    assert sum(n.op_type == "Concat" and n.name.startswith("a1.") for n in tail.graph.node) == 0


def test_split_equals_unrolled_over_a_long_sequence(split):
    net, unrolled, head, tail = split
    c = net.config
    frames = pattern_frames(120, c.height_px, c.width_px, seed=11)
    res = check_split(make_session(unrolled), make_session(head), make_session(tail), frames)
    assert res.frames == 120 and res.compared == 118
    assert res.max_abs_diff_deg <= 1e-4


def test_runner_flags_the_first_two_outputs_and_resets(split):
    net, unrolled, head, tail = split
    c = net.config
    frames = pattern_frames(8, c.height_px, c.width_px, seed=2)
    runner = split_runner(make_session(head), make_session(tail))
    first = [runner.step(f) for f in frames[:4]]
    assert [r.valid for r in first] == [False, False, True, True]
    un = make_session(unrolled)
    ref = float(un.run(None, {"clip_u8": frames[1:4][None]})[0][0, 0])
    assert abs(first[3].angle_deg - ref) <= 1e-4
    runner.reset()
    assert all(not v.any() for v in runner.state.values()) and runner.frames_in_state == 0
    again = [runner.step(f) for f in frames[:4]]
    assert again[3].angle_deg == pytest.approx(first[3].angle_deg, abs=1e-6)


def test_a_tail_outside_the_protocol_is_refused(split):
    _, _, head, tail = split
    bad = onnx.ModelProto()
    bad.CopyFrom(tail)
    extra = onnx.ValueInfoProto()
    extra.CopyFrom(bad.graph.output[0])
    extra.name = "a_h1_out"  # an output that is not next_<state>
    bad.graph.output.append(extra)
    bad.graph.node.append(
        onnx.helper.make_node("Identity", [bad.graph.output[0].name], ["a_h1_out"])
    )
    with pytest.raises(StreamCheckError, match="a_h1_out"):
        split_runner(make_session(head), make_session(bad))


def test_a_wrong_tail_is_detected(split):
    """A tail that forgets to pass a_z (step 1's Conv3D share) on into b_z must fail the check."""
    net, unrolled, head, tail = split
    bad = onnx.ModelProto()
    bad.CopyFrom(tail)
    node = next(n for n in bad.graph.node if n.output[0] == "next_b_z")
    assert node.op_type == "Add" and node.input[0] == "a_z"
    node.op_type = "Identity"  # b_z = step 2's share only: step 1's is forgotten
    del node.input[0]
    c = net.config
    frames = pattern_frames(40, c.height_px, c.width_px, seed=5)
    res = check_split(make_session(unrolled), make_session(head), make_session(bad), frames)
    assert res.max_abs_diff_deg > 1e-4


def test_loaded_model_runner_matches_the_exporters_check(split, tmp_path):
    """The runner the edge loop builds from the written files (load_model) gives what the
    exporter's check saw on the in-memory graphs, frame by frame."""
    from stlstm.export.metadata import contract_from_meta, write_contract
    from stlstm.models.checkpoint import CheckpointMeta
    from stlstm.runtime.core.config import SessionConfig
    from stlstm.runtime.core.preprocess import FrameGeometry
    from stlstm.runtime.model_file import load_model
    from stlstm.runtime.runner import make_runner
    from stlstm.runtime.window import FrameWindow

    net, unrolled, head, tail = split
    c = net.config
    meta = CheckpointMeta(
        "stlstm",
        c.preset,
        c.height_px,
        c.width_px,
        3,
        steering_quantity="steering_wheel_angle",
        steering_sign="positive_left",
    )
    names = stream_file_names("m.onnx")
    for kind, graph, name in (("stream_head", head, names[0]), ("stream_tail", tail, names[1])):
        g = onnx.ModelProto()
        g.CopyFrom(graph)
        write_contract(g, contract_from_meta(meta, "", 17, graph_kind=kind))
        onnx.save(g, str(tmp_path / name))
    u = onnx.ModelProto()
    u.CopyFrom(unrolled)
    write_contract(
        u, contract_from_meta(meta, "", 17, stream_head_file=names[0], stream_tail_file=names[1])
    )
    onnx.save(u, str(tmp_path / "m.onnx"))
    runner = make_runner(load_model(tmp_path / "m.onnx", SessionConfig(warmup_runs=0)))
    window = FrameWindow(3, FrameGeometry(c.height_px, c.width_px))
    reference = split_runner(make_session(head), make_session(tail))
    for f in pattern_frames(10, c.height_px, c.width_px, seed=9):
        window.push_preprocessed(f)
        got = runner.infer(window)
        runner.after_send(window)
        ref = reference.step(f)
        assert got.valid == ref.valid
        assert got.angle_deg == pytest.approx(ref.angle_deg, abs=1e-5)


def test_split_needs_three_steps():
    net = randomized_stlstm("tiny")
    folded = fold_stlstm(net)
    folded.config = type(folded.config)(**{**folded.config.__dict__, "clip_len": 4})
    with pytest.raises(ExportError, match="clip_len 3"):
        build_split(folded)


def test_file_names():
    assert stream_file_names("stlstm-edge.onnx") == (
        "stlstm-edge.stream_head.onnx",
        "stlstm-edge.stream_tail.onnx",
    )
