"""The streaming tail in two graphs (runtime/tail_split.py), on the shipped splits."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest

from stlstm.runtime.core.config import DEFAULT_MODEL_PATH
from stlstm.runtime.session import ModelFileError, random_feeds
from stlstm.runtime.tail_split import split_tail

ASSETS_DIR = DEFAULT_MODEL_PATH.parent
TAILS = ["stlstm-edge.stream_tail.onnx", "stlstm-edge-ch2.int8.stream_tail.onnx"]


def session(model: bytes | str) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    return ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("name", TAILS)
def test_the_frame_only_part_and_the_rest_give_the_tails_outputs_bit_for_bit(name):
    path = ASSETS_DIR / name
    data = path.read_bytes()
    parts = split_tail(data, "frame_u8", str(path))
    assert parts is not None
    whole, early, rest = session(str(path)), session(parts.early), session(parts.rest)
    assert [a.name for a in early.get_inputs()] == ["frame_u8"]
    # column 1 of the frame: every next_a_* and nothing else depends on the frame alone
    assert parts.early_outputs and all(o.startswith("next_a_") for o in parts.early_outputs)
    assert all(o.startswith("next_b_") for o in parts.rest_outputs)
    assert sorted(parts.early_outputs + parts.rest_outputs) == sorted(
        a.name for a in whole.get_outputs()
    )
    assert {a.name for a in rest.get_inputs()} <= {a.name for a in whole.get_inputs()}
    for seed in (0, 1):
        feeds = random_feeds(whole, seed)
        want = dict(zip([a.name for a in whole.get_outputs()], whole.run(None, feeds), strict=True))
        got = dict(
            zip(
                parts.early_outputs,
                early.run(list(parts.early_outputs), {"frame_u8": feeds["frame_u8"]}),
                strict=True,
            )
        )
        rest_feeds = {a.name: feeds[a.name] for a in rest.get_inputs()}
        got.update(
            zip(parts.rest_outputs, rest.run(list(parts.rest_outputs), rest_feeds), strict=True)
        )
        for out, value in want.items():
            np.testing.assert_array_equal(got[out], value, err_msg=out)
    assert max(len(parts.early), len(parts.rest)) < len(data)
    assert b"stlstm.graph_sha256" not in parts.early + parts.rest  # the contract is the file's


def test_a_graph_whose_outputs_all_read_the_state_has_no_part_to_split():
    path = ASSETS_DIR / "stlstm-edge.stream_head.onnx"  # its one output reads b_*
    assert split_tail(path.read_bytes(), "frame_u8", str(path)) is None


def test_a_truncated_tail_is_refused_naming_it():
    path = ASSETS_DIR / TAILS[0]
    with pytest.raises(ModelFileError, match=r"stream_tail\.onnx: ONNX file truncated"):
        split_tail(path.read_bytes()[:-7], "frame_u8", str(path))


def test_a_tail_without_the_frame_input_is_refused():
    path = ASSETS_DIR / TAILS[0]
    with pytest.raises(ModelFileError, match="no graph input 'frame' "):
        split_tail(path.read_bytes(), "frame", str(path))


def test_what_the_next_head_reads_stays_in_the_rest_even_when_it_reads_the_frame_alone(tmp_path):
    from tests.onnx_fixtures import write_mean_model

    path = write_mean_model(tmp_path, stream=True)
    tail = path.parent / path.name.replace(".onnx", ".stream_tail.onnx")
    free = split_tail(tail.read_bytes(), "frame_u8", str(tail))
    assert free is not None and "next_b_y2" in free.early_outputs  # the frame's mean, alone
    kept = split_tail(
        tail.read_bytes(), "frame_u8", str(tail), frozenset({"next_b_y1", "next_b_y2"})
    )
    assert kept is not None
    assert kept.early_outputs == ("next_a_y",)
    assert set(kept.rest_outputs) == {"next_b_y1", "next_b_y2"}


def test_a_graph_with_a_subgraph_is_not_split():
    from onnx import TensorProto, helper

    frame = helper.make_tensor_value_info("frame_u8", TensorProto.UINT8, [1, 2])
    state = helper.make_tensor_value_info("a_x", TensorProto.FLOAT, [1])
    outs = [
        helper.make_tensor_value_info(n, TensorProto.FLOAT, [1]) for n in ("next_a_x", "next_b_x")
    ]
    branch = helper.make_graph(
        [helper.make_node("Identity", ["a_x"], ["y"])],  # reads an outer name
        "branch",
        [],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])],
    )
    nodes = [
        helper.make_node("Cast", ["frame_u8"], ["f"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMean", ["f"], ["next_a_x"], keepdims=0),
        helper.make_node("Constant", [], ["c"], value=helper.make_tensor("v", 9, [], [True])),
        helper.make_node("If", ["c"], ["next_b_x"], then_branch=branch, else_branch=branch),
    ]
    model = helper.make_model(helper.make_graph(nodes, "g", [frame, state], outs))
    assert split_tail(model.SerializeToString(), "frame_u8", "m.onnx") is None
    nodes[3] = helper.make_node("Identity", ["a_x"], ["next_b_x"])  # the same, without one
    model = helper.make_model(helper.make_graph(nodes, "g", [frame, state], outs))
    parts = split_tail(model.SerializeToString(), "frame_u8", "m.onnx")
    assert parts is not None and parts.early_outputs == ("next_a_x",)
