"""The streaming split's state protocol, checked once, on plain data.

A split is two graphs, the head and the tail, that share one frame input; every other input of
either is a state (see ``runner.StreamingRunner`` for how the runtime drives them). The head
gives the steering output; every tail output is ``next_<state>`` for a state one of the halves
reads, of that state's dtype and shape, and every state has one. States are float32, or uint8
for a quantized split, and static but for a symbolic batch dimension (taken as 1): the runtime
allocates them.

``check_stream_protocol`` checks this on :class:`StreamHalf` values (names, dtypes, shapes),
whatever read them: ``half_of_session`` here (onnxruntime's ``NodeArg``s, for the runtime's
loader and runner) or ``stlstm.export.verify``'s adapter (onnx's ``ValueInfoProto``s, for the
exporter's check of the files it wrote). Every refusal is one line naming the file, the input or
output, what was expected and what was found.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .core.contract import ContractError

STATE_OUTPUT_PREFIX = "next_"  # tail output next_<name> becomes state <name>

# The dtypes a state may have, by onnxruntime's name for the element type.
STATE_DTYPES: dict[str, np.dtype] = {
    "tensor(float)": np.dtype(np.float32),
    "tensor(uint8)": np.dtype(np.uint8),
}

Dim = int | str | None  # a fixed size, a symbolic name, or unknown (as onnxruntime gives them)
StateSpec = tuple[tuple[int, ...], np.dtype]  # what the runtime allocates for one state


@dataclass(frozen=True)
class TensorSpec:
    """One graph input or output: its name, element type as onnxruntime names it
    (``"tensor(float)"``) and shape."""

    name: str
    dtype: str
    shape: tuple[Dim, ...]


@dataclass(frozen=True)
class StreamHalf:
    """The inputs and outputs of one half of a split, and how errors name it (its file)."""

    source: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]


class _Arg(Protocol):  # onnxruntime.NodeArg, as far as the check reads it
    @property
    def name(self) -> str: ...
    @property
    def type(self) -> str: ...
    @property
    def shape(self) -> list[Dim]: ...


class _Session(Protocol):  # onnxruntime.InferenceSession, as far as the check reads it
    def get_inputs(self) -> list[_Arg]: ...
    def get_outputs(self) -> list[_Arg]: ...


def half_of_session(source: str, session: _Session) -> StreamHalf:
    """The adapter for onnxruntime: a session's inputs and outputs as a ``StreamHalf``."""

    def spec(arg: _Arg) -> TensorSpec:
        return TensorSpec(arg.name, arg.type, tuple(arg.shape))

    inputs = tuple(spec(a) for a in session.get_inputs())
    return StreamHalf(source, inputs, tuple(spec(a) for a in session.get_outputs()))


def check_stream_protocol(
    head: StreamHalf, tail: StreamHalf, frame_input: str, output: str
) -> dict[str, StateSpec]:
    """Check that ``head`` and ``tail`` follow the state protocol, with ``frame_input`` the
    frame both read and ``output`` the head's steering output.

    Returns every state's (shape, dtype) by name, a symbolic batch dimension as 1. Raises
    ContractError naming the half's source and the first input or output that does not fit.
    """
    states: dict[str, StateSpec] = {}
    for half in (head, tail):
        names = [t.name for t in half.inputs]
        if frame_input not in names:
            raise ContractError(f"{half.source}: no frame input {frame_input!r} (found {names})")
        for t in half.inputs:
            if t.name == frame_input:
                continue
            spec = _state_spec(half.source, t)
            if t.name in states and states[t.name] != spec:
                raise ContractError(
                    f"{half.source}: state input {t.name!r} is {_show(spec)}, "
                    f"the head reads it as {_show(states[t.name])}"
                )
            states[t.name] = spec
    if output not in [t.name for t in head.outputs]:
        found = [t.name for t in head.outputs]
        raise ContractError(f"{head.source}: no steering output {output!r} (found {found})")
    produced = set()
    for t in tail.outputs:
        name = t.name.removeprefix(STATE_OUTPUT_PREFIX)
        if not t.name.startswith(STATE_OUTPUT_PREFIX) or name not in states:
            raise ContractError(
                f"{tail.source}: tail output {t.name!r} is not next_<state input> "
                f"(state inputs: {sorted(states)})"
            )
        _check_next(tail.source, t, name, states[name])
        produced.add(name)
    missing = sorted(set(states) - produced)
    if missing:
        raise ContractError(f"{tail.source}: no next_ output for state inputs {missing}")
    return states


def _state_spec(source: str, t: TensorSpec) -> StateSpec:
    """A state input's (shape, dtype); it must be float32 or uint8 and static (but a symbolic
    batch dimension, taken as 1)."""
    if t.dtype not in STATE_DTYPES:
        raise ContractError(
            f"{source}: state input {t.name!r} must be float32 or uint8, found {t.dtype}"
        )
    shape = _batch_as_one(t.shape)
    if not all(isinstance(d, int) and d > 0 for d in shape):
        raise ContractError(
            f"{source}: state input {t.name!r} needs a static shape, found {list(t.shape)}"
        )
    return tuple(d for d in shape if isinstance(d, int)), STATE_DTYPES[t.dtype]


def _check_next(source: str, t: TensorSpec, state: str, spec: StateSpec) -> None:
    """A tail output ``t`` must have the dtype and shape of the state it becomes."""
    shape, dtype = spec
    if STATE_DTYPES.get(t.dtype) != dtype:
        raise ContractError(
            f"{source}: tail output {t.name!r} is {t.dtype}, "
            f"state input {state!r} is {_onnxruntime_name(dtype)}"
        )
    if _batch_as_one(t.shape) != shape:
        raise ContractError(
            f"{source}: tail output {t.name!r} has shape {list(t.shape)}, "
            f"state input {state!r} has {list(shape)}"
        )


def _batch_as_one(shape: tuple[Dim, ...]) -> tuple[Dim, ...]:
    return tuple(1 if i == 0 and not isinstance(d, int) else d for i, d in enumerate(shape))


def _onnxruntime_name(dtype: np.dtype) -> str:
    return next(name for name, d in STATE_DTYPES.items() if d == dtype)


def _show(spec: StateSpec) -> str:
    return f"{_onnxruntime_name(spec[1])} {list(spec[0])}"
