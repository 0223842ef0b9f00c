"""The streaming split's state protocol, on plain data: a good pair passes and gives the state
specs; each kind of mismatch is refused with a line naming the file and the input or output."""

from __future__ import annotations

import dataclasses

import numpy as np
import onnxruntime as ort
import pytest

from stlstm.runtime.core.contract import ContractError
from stlstm.runtime.stream_spec import (
    StreamHalf,
    TensorSpec,
    check_stream_protocol,
    half_of_session,
)
from tests.onnx_fixtures import stream_models, tiny_contract

FLOAT, UINT8 = "tensor(float)", "tensor(uint8)"
FRAME = TensorSpec("frame_u8", UINT8, (1, 16, 32, 3))
STEER = TensorSpec("steering_deg", FLOAT, (1, 1))


def _pair(
    head_states: tuple[TensorSpec, ...] = (TensorSpec("b_h", FLOAT, ("N", 8, 4, 4)),),
    tail_states: tuple[TensorSpec, ...] = (TensorSpec("a_q", UINT8, (1, 2)),),
    tail_outputs: tuple[TensorSpec, ...] | None = None,
) -> tuple[StreamHalf, StreamHalf]:
    if tail_outputs is None:
        tail_outputs = (
            TensorSpec("next_b_h", FLOAT, ("batch", 8, 4, 4)),
            TensorSpec("next_a_q", UINT8, (1, 2)),
        )
    head = StreamHalf("m.stream_head.onnx", (FRAME, *head_states), (STEER,))
    tail = StreamHalf("m.stream_tail.onnx", (FRAME, *tail_states), tail_outputs)
    return head, tail


def _check(head: StreamHalf, tail: StreamHalf) -> dict:
    return check_stream_protocol(head, tail, "frame_u8", "steering_deg")


def test_a_good_pair_gives_every_state_with_the_batch_as_one():
    states = _check(*_pair())
    assert states == {
        "b_h": ((1, 8, 4, 4), np.dtype(np.float32)),
        "a_q": ((1, 2), np.dtype(np.uint8)),
    }


def _replace_output(tail: StreamHalf, which: str, **changes) -> StreamHalf:
    outputs = tuple(
        dataclasses.replace(t, **changes) if t.name == which else t for t in tail.outputs
    )
    return dataclasses.replace(tail, outputs=outputs)


@pytest.mark.parametrize(
    "change, message",
    [
        (
            lambda h, t: (dataclasses.replace(h, inputs=h.inputs[1:]), t),
            r"^m.stream_head.onnx: no frame input 'frame_u8' \(found \['b_h'\]\)$",
        ),
        (
            lambda h, t: (dataclasses.replace(h, outputs=()), t),
            r"^m.stream_head.onnx: no steering output 'steering_deg' \(found \[\]\)$",
        ),
        (
            lambda h, t: _pair(head_states=(TensorSpec("b_h", "tensor(double)", (1, 8)),)),
            r"^m.stream_head.onnx: state input 'b_h' must be float32 or uint8, "
            r"found tensor\(double\)$",
        ),
        (
            lambda h, t: _pair(tail_states=(TensorSpec("a_q", UINT8, (1, "w")),)),
            r"^m.stream_tail.onnx: state input 'a_q' needs a static shape, found \[1, 'w'\]$",
        ),
        (
            lambda h, t: _pair(tail_states=(TensorSpec("a_q", UINT8, (1, None)),)),
            r"^m.stream_tail.onnx: state input 'a_q' needs a static shape, found \[1, None\]$",
        ),
        (
            lambda h, t: _pair(tail_states=(TensorSpec("b_h", UINT8, (1, 8, 4, 4)),)),
            r"^m.stream_tail.onnx: state input 'b_h' is tensor\(uint8\) \[1, 8, 4, 4\], "
            r"the head reads it as tensor\(float\) \[1, 8, 4, 4\]$",
        ),
        (
            lambda h, t: (h, _replace_output(t, "next_a_q", name="a_q_out")),
            r"^m.stream_tail.onnx: tail output 'a_q_out' is not next_<state input> "
            r"\(state inputs: \['a_q', 'b_h'\]\)$",
        ),
        (
            lambda h, t: (h, _replace_output(t, "next_a_q", name="next_z")),
            r"^m.stream_tail.onnx: tail output 'next_z' is not next_<state input>",
        ),
        (
            lambda h, t: (h, _replace_output(t, "next_a_q", dtype=FLOAT)),
            r"^m.stream_tail.onnx: tail output 'next_a_q' is tensor\(float\), "
            r"state input 'a_q' is tensor\(uint8\)$",
        ),
        (
            lambda h, t: (h, _replace_output(t, "next_b_h", shape=(1, 8, 4, 5))),
            r"^m.stream_tail.onnx: tail output 'next_b_h' has shape \[1, 8, 4, 5\], "
            r"state input 'b_h' has \[1, 8, 4, 4\]$",
        ),
        (
            lambda h, t: (h, _replace_output(t, "next_b_h", shape=(1, 8, 4))),
            r"^m.stream_tail.onnx: tail output 'next_b_h' has shape \[1, 8, 4\]",
        ),
        (
            lambda h, t: (h, dataclasses.replace(t, outputs=t.outputs[1:])),
            r"^m.stream_tail.onnx: no next_ output for state inputs \['b_h'\]$",
        ),
    ],
)
def test_each_mismatch_is_refused_with_its_line(change, message):
    head, tail = change(*_pair())
    with pytest.raises(ContractError, match=message):
        _check(head, tail)


def test_a_symbolic_batch_is_only_allowed_in_the_first_dimension():
    head, tail = _pair(head_states=(TensorSpec("b_h", FLOAT, (1, "N")),))
    with pytest.raises(ContractError, match="'b_h' needs a static shape"):
        _check(head, tail)


def test_the_onnxruntime_adapter_reads_what_the_session_declares():
    head, _ = stream_models(tiny_contract())
    session = ort.InferenceSession(head.SerializeToString(), providers=["CPUExecutionProvider"])
    half = half_of_session("head.onnx", session)
    assert half.source == "head.onnx"
    assert half.inputs == (
        TensorSpec("frame_u8", UINT8, (1, 16, 32, 3)),
        TensorSpec("b_y1", FLOAT, (1, 1)),
        TensorSpec("b_y2", FLOAT, (1, 1)),
    )
    assert half.outputs == (STEER,)


def test_the_fixture_split_follows_the_protocol_through_the_adapter():
    halves = []
    for name, model in zip(("head", "tail"), stream_models(tiny_contract()), strict=True):
        session = ort.InferenceSession(
            model.SerializeToString(), providers=["CPUExecutionProvider"]
        )
        halves.append(half_of_session(name, session))
    assert sorted(_check(*halves)) == ["a_y", "b_y1", "b_y2"]
