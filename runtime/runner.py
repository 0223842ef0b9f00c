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

With ``StreamGraphs.early`` (the tail's frame-only outputs as a graph of their own:
``tail_split``), the tail is run in two: the rest (what the next head reads) after the command as
before, and the frame-only part on a thread of its own (:class:`_EarlyWorker`, at the priority
of the thread that runs the tail), beside the rest and the next head. The next tail needs it:
when it is not done by then, it is stopped (onnxruntime's ``RunOptions.terminate``) and run at
once on the calling thread. The states it writes are the tail's, into the same buffers, so the
protocol and every output are the same (checked bit for bit when the model is loaded).
"""

from __future__ import annotations

import atexit
import math
import threading
import weakref
from abc import ABC, abstractmethod
from dataclasses import dataclass, replace

import numpy as np
import onnxruntime as ort

from .core.errors import StlstmError
from .model_file import LoadedModel
from .session import ORT_ERRORS, first_line
from .stream_spec import (
    STATE_OUTPUT_PREFIX,
    StreamHalf,
    check_stream_protocol,
    half_of_session,
)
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

    def close(self) -> None:
        """Stop any thread of the runner's own (it is not used after)."""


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
    # the tail's frame-only part (``tail_split``): then ``tail`` is the rest of it
    early: ort.InferenceSession | None = None

    @staticmethod
    def of_model(model: LoadedModel) -> StreamGraphs:
        if model.head is None or model.tail is None:
            raise ValueError("StreamingRunner needs a model loaded with its streaming split")
        graphs = StreamGraphs(
            model.head.live_session(),
            model.tail.live_session(),
            model.contract.clip_len,
            model.head.contract.input_name,
            model.head.contract.output_name,
            str(model.head.path),
            str(model.tail.path),
        )
        if model.tail_parts is None:
            return graphs
        early, rest = model.tail_parts
        return replace(graphs, tail=rest, early=early)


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
        self._setup(
            g.head, g.tail, g.clip_len, g.frame_input, g.output, g.head_src, g.tail_src, g.early
        )
        self._early: _EarlyWorker | None = None
        if g.early is not None:
            self._early = _EarlyWorker(g.early, self._buffers, frame_input=g.frame_input)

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
        early: ort.InferenceSession | None = None,
    ) -> None:
        self.clip_len = clip_len
        self._frame_input = frame_input
        tail_half = half_of_session(tail_src, tail)
        if early is not None:  # the protocol is the whole tail's: both parts together
            extra = half_of_session(tail_src, early)
            known = {t.name for t in tail_half.inputs}
            tail_half = StreamHalf(
                tail_src,
                tail_half.inputs + tuple(t for t in extra.inputs if t.name not in known),
                tail_half.outputs + extra.outputs,
            )
        specs = check_stream_protocol(
            half_of_session(head_src, head), tail_half, frame_input, output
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
        """The current state arrays (what the next head and tail runs read), by name; waits
        for the frame-only part of the tail still running (raises InferenceError if it failed)."""
        if self._early is not None:
            self._early.finish()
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
        batch = self._batch(frame)
        try:
            if self._early is not None:
                self._early.finish()  # the previous frame's part: this tail reads it
                self._early.start(batch, 1 - self._front)  # this frame's, into the next state
            binding.bind_cpu_input(self._frame_input, batch)  # the rest keeps every input
            self._tail.run_with_iobinding(binding)
        except ORT_ERRORS as exc:  # the caller resets (perception.Perception: one place)
            raise InferenceError(f"stream tail: {first_line(exc)}") from exc
        except TypeError as exc:  # a frame np.copyto refuses (shape, dtype)
            raise InferenceError(f"stream tail: {exc}") from exc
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

    @property
    def early_stats(self) -> dict[str, int] | None:
        """The frame-only part's runs: ``runs``, and ``inline``: those not done when the next
        tail needed them, so stopped and run on the caller's thread; None without it."""
        return None if self._early is None else dict(self._early.stats)

    def close(self) -> None:
        """Stop the frame-only part's thread (the runner is not used after)."""
        if self._early is not None:
            self._early.close()

    def reset(self) -> None:
        if self._early is not None:
            self._early.discard()  # it writes into the buffers about to be zeroed
        for buffers in self._buffers:
            for value in buffers.values():
                value.fill(0)
        self._frames_in_state = 0


_LIVE_WORKERS: weakref.WeakSet[_EarlyWorker] = weakref.WeakSet()


@atexit.register
def _stop_live_workers() -> None:
    """A part still running as the interpreter ends would outlive its session: stop it."""
    for worker in list(_LIVE_WORKERS):
        worker.discard()


class _EarlyWorker:
    """The tail's frame-only part on a thread of its own, one frame at a time.

    ``start(frame, k)`` copies the frame (the window's slot is overwritten by the next push)
    and runs the part into state set ``k``; ``finish()`` returns once it is done, raising
    InferenceError if it failed. When ``finish`` finds the run not done, it stops it
    (``RunOptions.terminate``: onnxruntime checks it between nodes, so the wait is at most one
    node) and runs it on the calling thread.

    The thread is made by the first ``start``, so it inherits the scheduling of the thread that
    runs the tail (the perception thread: SCHED_FIFO under ``--rt-priority``, like every thread
    of the loop). Not lower: a Python thread takes the GIL between its runs, and one kept off the
    CPU while it holds it would stall the control thread.
    """

    def __init__(
        self,
        session: ort.InferenceSession,
        buffers: list[dict[str, np.ndarray]],
        frame_input: str,
    ) -> None:
        self._session = session
        frame_arg = next(a for a in session.get_inputs() if a.name == frame_input)
        self._frame = np.zeros([d if isinstance(d, int) else 1 for d in frame_arg.shape], np.uint8)
        self._bindings = []
        for k in range(2):
            binding = session.io_binding()
            binding.bind_cpu_input(frame_input, self._frame)
            for arg in session.get_outputs():
                out = buffers[k][arg.name.removeprefix(STATE_OUTPUT_PREFIX)]
                binding.bind_ortvalue_output(arg.name, ort.OrtValue.ortvalue_from_numpy(out))
            self._bindings.append(binding)
        self.stats = {"runs": 0, "inline": 0}
        self._cond = threading.Condition()
        self._job: int | None = None  # the state set of the run asked for and not yet done
        self._running = False
        self._options: ort.RunOptions | None = None
        self._error: str | None = None
        self._closed = False
        self._thread: threading.Thread | None = None
        _LIVE_WORKERS.add(self)

    def start(self, frame: np.ndarray, k: int) -> None:
        with self._cond:
            if self._closed:
                raise InferenceError("stream tail (frame-only part): its thread was closed")
            np.copyto(self._frame, frame, casting="no")
            self._job, self._error = k, None
            self.stats["runs"] += 1
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._serve, name="stlstm-tail-early", daemon=True
                )
                self._thread.start()
            self._cond.notify_all()

    def finish(self) -> None:
        with self._cond:
            if self._job is None:
                return self._raise_error()
            if self._running and self._options is not None:
                self._options.terminate = True
            k = self._job
            self._job = None  # the thread will not start it, or gives up its run
            while self._running:
                self._cond.wait()
            self.stats["inline"] += 1
            self._error = None
        self._run(k)  # on this thread: the next tail reads it now
        self._raise_error()

    def discard(self) -> None:
        """Forget the pending run (the state is about to be reset)."""
        with self._cond:
            if self._running and self._options is not None:
                self._options.terminate = True
            self._job = None
            while self._running:
                self._cond.wait()
            self._error = None

    def close(self) -> None:
        self.discard()
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(5.0)

    def _raise_error(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise InferenceError(f"stream tail (frame-only part): {error}")

    def _run(self, k: int, options: ort.RunOptions | None = None) -> bool:
        """One run into state set ``k``; False when it was stopped (``options.terminate``)."""
        try:
            self._session.run_with_iobinding(self._bindings[k], options)
        except ORT_ERRORS as exc:
            if options is not None and options.terminate:
                return False
            self._error = first_line(exc)
        except Exception as exc:  # anything else fails the part, not the thread
            self._error = f"{type(exc).__name__}: {exc}"
        return True

    def _serve(self) -> None:
        while True:
            with self._cond:
                while self._job is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                k, self._running = self._job, True
                self._options = options = ort.RunOptions()
            done = False
            try:
                assert k is not None
                done = self._run(k, options)
            finally:
                with self._cond:
                    self._running, self._options = False, None
                    if done and self._job == k:
                        self._job = None  # finished before anyone asked for it
                    self._cond.notify_all()


def make_runner(model: LoadedModel) -> Runner:
    """The streaming runner when ``model`` was loaded with its split, else the unrolled one."""
    return StreamingRunner(model) if model.streaming else UnrolledRunner(model)
