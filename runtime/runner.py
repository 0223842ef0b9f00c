"""Model runners: the unrolled 3-step graph, or the streaming split (head now, tail later).

Both take the preallocated :class:`~stlstm.runtime.window.FrameWindow` and give the raw model
output in degrees. ``infer()`` is the critical path (between the frame and the CAN command);
``after_send()`` runs after the command is on the bus (the streaming tail; nothing for the
unrolled graph).

Streaming state protocol (docs/design.md, "Streaming"; no model knowledge here; checked once,
in ``stream_spec.check_stream_protocol``, which gives the specs of the states): the runner keeps
a dict S of arrays, zeros at start, one per non-frame input of the head and the tail, of the
dtype and shape the graphs declare (float32, or uint8 for a quantized split). Head: frame + its
inputs from S -> the steering output. Tail: frame + its inputs from S -> outputs
``next_<name>``; then S[<name>] = output. The head's output is valid once the state holds
``clip_len - 1`` frames, and then equals the unrolled graph's on the last ``clip_len`` frames
(the state's starting value never reaches a valid output, so zeros do for any dtype).

:class:`StreamingRunner` is the one implementation of that protocol: the edge loop, replay, the
exporter's split check and the shipped-model test all drive it. Its state lives in two
preallocated sets of buffers bound to the sessions once (``io_binding``): the tail writes the
next state straight into the set the head and the tail read on the next frame, so no array is
allocated or copied per frame.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import onnxruntime as ort

from .core.errors import StlstmError
from .model_file import LoadedModel
from .session import ORT_ERRORS, first_line
from .stream_spec import STATE_OUTPUT_PREFIX, check_stream_protocol, half_of_session
from .window import FrameWindow

RUNNER_UNROLLED = "unrolled"
RUNNER_STREAMING = "streaming"


class InferenceError(StlstmError, RuntimeError):
    """onnxruntime raised while running the model (the loop turns it into a fault)."""


@dataclass(frozen=True)
class Inference:
    """One raw model output: ``angle_deg`` (nan when not run) and whether it is valid."""

    angle_deg: float
    valid: bool


class Runner(ABC):
    """Runs a model over the window; owns any recurrent state."""

    kind: str

    @abstractmethod
    def infer(self, window: FrameWindow) -> Inference:
        """The critical path; raises InferenceError."""

    def after_send(self, window: FrameWindow) -> None:
        """Work that can wait until the command is sent; raises InferenceError, after which the
        state is not to be trusted: the caller resets (``perception.Perception`` does)."""

    def reset(self) -> None:
        """Forget all state (the next outputs are invalid until the window refills)."""


class UnrolledRunner(Runner):
    """The single unrolled graph on the whole (1, clip_len, H, W, 3) window."""

    kind = RUNNER_UNROLLED

    def __init__(self, model: LoadedModel) -> None:
        self.contract = model.contract
        self._session = model.unrolled.live_session()
        self._input = self.contract.input_name
        self._outputs = [self.contract.output_name]

    def infer(self, window: FrameWindow) -> Inference:
        if not window.full:
            return Inference(math.nan, False)  # zero-padded clip: not worth running
        try:
            out = self._session.run(self._outputs, {self._input: window.clip})[0]
        except ORT_ERRORS as exc:
            raise InferenceError(f"unrolled graph: {first_line(exc)}") from exc
        return Inference(float(out.reshape(-1)[0]), True)


@dataclass(frozen=True)
class StreamGraphs:
    """What a ``StreamingRunner`` runs: the two sessions, the clip length, the frame input and
    the steering output names, and how errors name each half."""

    head: ort.InferenceSession
    tail: ort.InferenceSession
    clip_len: int
    frame_input: str
    output: str
    head_src: str = "stream head"
    tail_src: str = "stream tail"

    @staticmethod
    def of_model(model: LoadedModel) -> StreamGraphs:
        if model.head is None or model.tail is None:
            raise ValueError("StreamingRunner needs a model loaded with its streaming split")
        return StreamGraphs(
            model.head.live_session(),
            model.tail.live_session(),
            model.contract.clip_len,
            model.head.contract.input_name,
            model.head.contract.output_name,
            str(model.head.path),
            str(model.tail.path),
        )


class StreamingRunner(Runner):
    """Head on the critical path, tail after the command; the state between them.

    Built from a loaded model (``StreamingRunner(model)``, what the loop does) or from two
    sessions (``from_sessions``: the exporter's check of graphs it has not written yet).
    ``steer(frame)`` / ``advance(frame)`` take the model input frame, (1, H, W, 3) or (H, W, 3)
    uint8; ``infer`` / ``after_send`` take it from the window.
    """

    kind = RUNNER_STREAMING

    def __init__(self, source: LoadedModel | StreamGraphs) -> None:
        g = source if isinstance(source, StreamGraphs) else StreamGraphs.of_model(source)
        self._setup(g.head, g.tail, g.clip_len, g.frame_input, g.output, g.head_src, g.tail_src)

    @classmethod
    def from_sessions(
        cls,
        head: ort.InferenceSession,
        tail: ort.InferenceSession,
        clip_len: int,
        frame_input: str,
        output: str,
    ) -> StreamingRunner:
        """A runner over two sessions that follow the state protocol; raises ContractError
        (naming "stream head"/"stream tail") when they do not."""
        return cls(StreamGraphs(head, tail, clip_len, frame_input, output))

    def _setup(
        self,
        head: ort.InferenceSession,
        tail: ort.InferenceSession,
        clip_len: int,
        frame_input: str,
        output: str,
        head_src: str,
        tail_src: str,
    ) -> None:
        self.clip_len = clip_len
        self._frame_input = frame_input
        specs = check_stream_protocol(
            half_of_session(head_src, head), half_of_session(tail_src, tail), frame_input, output
        )
        produced = [a.name for a in tail.get_outputs()]
        # Two sets of state buffers: the head and the tail read set `_front`, the tail writes
        # the other one, then they swap. Each set is bound to both sessions once (onnxruntime
        # reads and writes the numpy buffers in place, on the CPU provider).
        self._buffers = [
            {n: np.zeros(shape, dtype) for n, (shape, dtype) in specs.items()} for _ in range(2)
        ]
        self._steering = np.zeros((1, 1), np.float32)
        head_states = [a.name for a in head.get_inputs() if a.name != frame_input]
        tail_states = [a.name for a in tail.get_inputs() if a.name != frame_input]
        self._head_bindings, self._tail_bindings = [], []
        for k in range(2):
            hb = head.io_binding()
            for name in head_states:
                hb.bind_cpu_input(name, self._buffers[k][name])
            hb.bind_ortvalue_output(output, ort.OrtValue.ortvalue_from_numpy(self._steering))
            tb = tail.io_binding()
            for name in tail_states:
                tb.bind_cpu_input(name, self._buffers[k][name])
            for name in produced:
                out = self._buffers[1 - k][name.removeprefix(STATE_OUTPUT_PREFIX)]
                tb.bind_ortvalue_output(name, ort.OrtValue.ortvalue_from_numpy(out))
            self._head_bindings.append(hb)
            self._tail_bindings.append(tb)
        self._head, self._tail = head, tail
        self._front = 0
        self._frames_in_state = 0

    @property
    def state(self) -> dict[str, np.ndarray]:
        """The current state arrays (what the next head and tail runs read), by name."""
        return self._buffers[self._front]

    @property
    def frames_in_state(self) -> int:
        return self._frames_in_state

    @staticmethod
    def _batch(frame: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(frame[None] if frame.ndim == 3 else frame)

    def steer(self, frame: np.ndarray) -> Inference:
        """The head on ``frame`` and the state; raises InferenceError."""
        binding = self._head_bindings[self._front]
        try:
            binding.bind_cpu_input(self._frame_input, self._batch(frame))
            self._head.run_with_iobinding(binding)
        except ORT_ERRORS as exc:
            raise InferenceError(f"stream head: {first_line(exc)}") from exc
        valid = self._frames_in_state >= self.clip_len - 1
        return Inference(float(self._steering[0, 0]), valid)

    def advance(self, frame: np.ndarray) -> None:
        """The tail on ``frame`` and the state: the next state; raises InferenceError. The
        state is then one frame behind: the caller resets the runner (``perception.Perception``
        does, in one place, and replay mirrors it there)."""
        binding = self._tail_bindings[self._front]
        try:
            binding.bind_cpu_input(self._frame_input, self._batch(frame))
            self._tail.run_with_iobinding(binding)
        except ORT_ERRORS as exc:  # the caller resets (perception.Perception: one place)
            raise InferenceError(f"stream tail: {first_line(exc)}") from exc
        self._front = 1 - self._front
        self._frames_in_state += 1

    def step(self, frame: np.ndarray) -> Inference:
        """``steer`` then ``advance``: one frame through the whole protocol."""
        result = self.steer(frame)
        self.advance(frame)
        return result

    def infer(self, window: FrameWindow) -> Inference:
        return self.steer(window.newest)

    def after_send(self, window: FrameWindow) -> None:
        self.advance(window.newest)

    def reset(self) -> None:
        for buffers in self._buffers:
            for value in buffers.values():
                value.fill(0)
        self._frames_in_state = 0


def make_runner(model: LoadedModel) -> Runner:
    """The streaming runner when ``model`` was loaded with its split, else the unrolled one."""
    return StreamingRunner(model) if model.streaming else UnrolledRunner(model)
