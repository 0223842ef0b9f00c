"""Load an exported model, verify its contract against its graph, build its sessions.

A model file is refused (``ContractError``) when it has no ``stlstm.*`` contract in its
``metadata_props``, when its graph (weights and ops) does not hash to the contract's
``stlstm.graph_sha256`` (a damaged or modified file: checked before any session is built, so
before the first frame), or when the contract contradicts the graph as onnxruntime sees it
(``session.get_inputs()`` / ``get_outputs()``: names, dtypes, shapes). A file that is not a
readable ONNX model raises ``ModelFileError``. Nothing the model states is hard-coded here.

Why the graph and not the file: a file cannot carry its own hash, and its metadata changes
without touching the weights (``tools/make_hil_model.py --retime``); ``graph_sha256`` is the
sha256 of the serialized ``GraphProto`` (``ModelProto`` field 7, byte for byte as in the file),
written by ``stlstm-export`` (``export/metadata.write_contract``) or stamped onto an existing
file by ``tools/stamp_graph_hash.py``. The whole file's sha256 is logged as well.

The contract is read straight from the file's protobuf wire format (the ``onnx`` package is a
training-side dependency), so the runtime builds ORT sessions only for the graphs it runs:
the streaming head and tail, or the unrolled graph (``stream=False`` or no split exported).
"""

from __future__ import annotations

import hashlib
import mmap
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import onnxruntime as ort

from .core.config import SessionConfig
from .core.contract import (
    GRAPH_STREAM_HEAD,
    GRAPH_STREAM_TAIL,
    GRAPH_UNROLLED,
    INPUT_LAYOUT_CLIP,
    INPUT_LAYOUT_FRAME,
    ContractError,
    ModelContract,
    check_same_model,
)
from .core.errors import not_a_regular_file
from .protowire import read_varint
from .session import ModelFileError, build_session, random_feeds, warm_up
from .stream_spec import STATE_OUTPUT_PREFIX, check_stream_protocol, half_of_session
from .tail_split import split_tail

_MODEL_GRAPH_FIELD = 7  # onnx.ModelProto.graph
_MODEL_METADATA_FIELD = 14  # onnx.ModelProto.metadata_props (StringStringEntryProto)


@dataclass(frozen=True)
class GraphFile:
    """One ONNX file of a model: where it is, its hash, its contract, its session (if built)."""

    path: Path
    sha256: str
    contract: ModelContract
    session: ort.InferenceSession | None = None

    def live_session(self) -> ort.InferenceSession:
        """The graph's session; raises ModelFileError when only its contract was read."""
        if self.session is None:
            raise ModelFileError(f"{self.path}: no onnxruntime session built for this graph")
        return self.session


@dataclass(frozen=True)
class LoadedModel:
    """A verified model: the unrolled reference and, when used, the streaming split.

    ``unrolled.session`` is None when the split is used (only head and tail are loaded).
    """

    unrolled: GraphFile
    head: GraphFile | None = None
    tail: GraphFile | None = None
    # the tail's frame-only part and the rest, as sessions of their own (SessionConfig.tail_thread)
    tail_parts: tuple[ort.InferenceSession, ort.InferenceSession] | None = None
    # the start-up self-test's result on this CPU (runtime/selftest.py), once it ran
    selftest: dict[str, str] = field(default_factory=dict)

    @property
    def contract(self) -> ModelContract:
        return self.unrolled.contract

    @property
    def streaming(self) -> bool:
        return self.head is not None

    def metadata_record(self) -> dict[str, str]:
        """The model's contract, file names and sha256 hashes, for the MCAP metadata record."""
        out = dict(self.contract.to_metadata())
        out["path"] = str(self.unrolled.path)
        out["sha256"] = self.unrolled.sha256
        out["runner"] = "streaming" if self.streaming else "unrolled"
        for name, graph in (("stream_head", self.head), ("stream_tail", self.tail)):
            if graph is not None:
                out[f"{name}.path"] = str(graph.path)
                out[f"{name}.sha256"] = graph.sha256
        out.update({f"selftest.{k}": v for k, v in self.selftest.items()})
        return out


def load_model(path: str | Path, config: SessionConfig, stream: bool = True) -> LoadedModel:
    """Load and verify the model at ``path`` (the unrolled ``MODEL.onnx``), warm it up.

    With ``stream`` and a split named in the contract, builds the head and tail sessions;
    otherwise the unrolled one. Raises ModelFileError (unreadable file) or ContractError.
    """
    unrolled = read_graph_file(path, GRAPH_UNROLLED)
    contract = unrolled.contract
    if stream and contract.stream_head_file and contract.stream_tail_file:
        base = unrolled.path.parent
        head = read_graph_file(base / contract.stream_head_file, GRAPH_STREAM_HEAD)
        tail = read_graph_file(base / contract.stream_tail_file, GRAPH_STREAM_TAIL)
        for part in (head, tail):
            check_same_model(contract, part.contract, str(part.path))
        head = _with_session(head, config)
        tail = _with_session(tail, config)
        check_stream_graphs(head, tail)
        parts = _tail_parts(head, tail, config) if config.tail_thread else None
        for session in (head.live_session(), tail.live_session(), *(parts or ())):
            warm_up(session, config.warmup_runs)
        return LoadedModel(unrolled=unrolled, head=head, tail=tail, tail_parts=parts)
    unrolled = _with_session(unrolled, config)
    check_unrolled_graph(unrolled)
    warm_up(unrolled.live_session(), config.warmup_runs)
    return LoadedModel(unrolled=unrolled)


def read_graph_file(path: str | Path, graph_kind: str) -> GraphFile:
    """Hash ``path`` and parse its contract (no session yet); checks the graph kind."""
    path = Path(path)
    if (why := not_a_regular_file(path)) is not None:
        raise ModelFileError(f"{path}: {why}; a model is an .onnx file")
    try:
        with open(path, "rb") as f:
            if os.fstat(f.fileno()).st_size == 0:
                raise ModelFileError(f"{path}: empty model file")
            # Mapped, not read: the paper preset's weights are ~300 MB.
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
                props, graph_span = read_onnx_fields(data, str(path))
                sha256 = hashlib.sha256(data).hexdigest()
                with memoryview(data) as view:
                    graph_sha256 = hashlib.sha256(view[graph_span[0] : graph_span[1]]).hexdigest()
    except OSError as exc:
        raise ModelFileError(f"{path}: cannot read model file: {exc.strerror}") from None
    contract = ModelContract.from_metadata(props, str(path))
    check_graph_hash(contract, graph_sha256, str(path))
    if contract.graph_kind != graph_kind:
        raise ContractError(
            f"{path}: contract graph_kind is {contract.graph_kind!r}, expected {graph_kind!r}"
        )
    return GraphFile(path=path, sha256=sha256, contract=contract)


def check_graph_hash(contract: ModelContract, found: str, source: str) -> None:
    """Raise ContractError unless the graph hashes to the contract's ``graph_sha256``."""
    if not contract.graph_sha256:
        raise ContractError(
            f"{source}: the contract has no stlstm.graph_sha256, so its weights cannot be "
            f"checked; re-export it with stlstm-export, or stamp it: python "
            f"tools/stamp_graph_hash.py {source}"
        )
    if contract.graph_sha256 != found:
        raise ContractError(
            f"{source}: the weights do not match the contract (graph sha256 {found[:16]}..., "
            f"stlstm.graph_sha256 {contract.graph_sha256[:16]}...): the file is damaged or was "
            f"modified; refusing it"
        )


def read_onnx_metadata(data: bytes | mmap.mmap, source: str) -> dict[str, str]:
    """``metadata_props`` of a serialized ``onnx.ModelProto``, read from the wire format."""
    return read_onnx_fields(data, source)[0]


def read_onnx_fields(
    data: bytes | mmap.mmap, source: str
) -> tuple[dict[str, str], tuple[int, int]]:
    """(``metadata_props``, (start, end) byte span of the graph's serialized bytes) of a
    serialized ``onnx.ModelProto``, read from the wire format.

    Walks the top-level fields only (skipping the graph by its length). Raises
    ModelFileError when the bytes are not a complete protobuf message with one graph.
    """
    props: dict[str, str] = {}
    pos, end, has_graph = 0, len(data), False
    graph_span = (0, 0)
    while pos < end:
        key, pos = read_varint(data, pos, source)
        field_no, wire = key >> 3, key & 7
        if wire == 0:
            _, pos = read_varint(data, pos, source)
        elif wire == 1 or wire == 5:
            pos += 8 if wire == 1 else 4
        elif wire == 2:
            length, pos = read_varint(data, pos, source)
            if pos + length > end:
                break
            if field_no == _MODEL_METADATA_FIELD:
                k, v = _string_pair(data[pos : pos + length], source)
                props[k] = v
            if field_no == _MODEL_GRAPH_FIELD:
                if has_graph:
                    raise ModelFileError(f"{source}: not an ONNX model we read (two graphs)")
                has_graph, graph_span = True, (pos, pos + length)
            pos += length
        else:
            raise ModelFileError(f"{source}: not an ONNX model (bad protobuf at byte {pos})")
    if pos != end:
        raise ModelFileError(
            f"{source}: ONNX file truncated or corrupt ({end} bytes, a field runs past the end)"
        )
    if not has_graph:
        raise ModelFileError(f"{source}: not an ONNX model (no graph in the file)")
    return props, graph_span


def check_unrolled_graph(graph: GraphFile) -> None:
    """The unrolled graph's single input and its output must be what the contract says."""
    c, src, session = graph.contract, str(graph.path), graph.live_session()
    if c.input_layout != INPUT_LAYOUT_CLIP:
        raise ContractError(
            f"{src}: unrolled graph layout must be {INPUT_LAYOUT_CLIP}, "
            f"contract says {c.input_layout}"
        )
    inputs = session.get_inputs()
    if len(inputs) != 1:
        raise ContractError(f"{src}: expected 1 graph input, found {[i.name for i in inputs]}")
    want = ("batch", c.clip_len, c.input_height_px, c.input_width_px, 3)
    _check_arg(src, "input", inputs[0], c.input_name, "tensor(uint8)", want)
    _check_output(src, session, c.output_name)


def check_stream_graphs(head: GraphFile, tail: GraphFile) -> None:
    """Each half's frame input and the head's output must be what its contract says, and the
    pair must follow the state protocol (``stream_spec.check_stream_protocol``)."""
    for graph in (head, tail):
        c, src = graph.contract, str(graph.path)
        if c.input_layout != INPUT_LAYOUT_FRAME:
            raise ContractError(
                f"{src}: streaming graph layout must be {INPUT_LAYOUT_FRAME}, "
                f"contract says {c.input_layout}"
            )
        inputs = {arg.name: arg for arg in graph.live_session().get_inputs()}
        if c.input_name not in inputs:
            raise ContractError(
                f"{src}: contract input {c.input_name!r} is not a graph input "
                f"(found {sorted(inputs)})"
            )
        want: tuple[str | int, ...] = ("batch", c.input_height_px, c.input_width_px, 3)
        _check_arg(src, "input", inputs[c.input_name], c.input_name, "tensor(uint8)", want)
    _check_output(str(head.path), head.live_session(), head.contract.output_name)
    check_stream_protocol(
        half_of_session(str(head.path), head.live_session()),
        half_of_session(str(tail.path), tail.live_session()),
        head.contract.input_name,
        head.contract.output_name,
    )


def _tail_parts(
    head: GraphFile, tail: GraphFile, config: SessionConfig
) -> tuple[ort.InferenceSession, ort.InferenceSession]:
    """The verified tail's frame-only part (one intra-op thread: it has a thread of its own)
    and the rest, as sessions, checked to give the tail's outputs bit for bit. What the next
    head reads stays in the rest. Raises ContractError when the tail cannot be split so."""
    frame_input = head.contract.input_name
    head_reads = frozenset(
        STATE_OUTPUT_PREFIX + a.name
        for a in head.live_session().get_inputs()
        if a.name != frame_input
    )
    data = tail.path.read_bytes()
    if hashlib.sha256(data).hexdigest() != tail.sha256:
        raise ContractError(f"{tail.path}: the file changed after it was verified; refusing it")
    parts = split_tail(data, frame_input, str(tail.path), head_reads)
    if parts is None:
        raise ContractError(
            f"{tail.path}: --tail-thread: no output of this tail depends on the frame alone "
            f"(or its graph has subgraphs); run without --tail-thread"
        )
    prefix = config.profile_prefix
    early_config = replace(config, intra_op_threads=1, optimized_model_path=None)
    rest_config = replace(config, optimized_model_path=None)
    if prefix is not None:  # one profile file per session
        kind = tail.contract.graph_kind
        early_config = replace(early_config, profile_prefix=f"{prefix}{kind}_early")
        rest_config = replace(rest_config, profile_prefix=f"{prefix}{kind}_rest")
    source = str(tail.path)
    early = build_session(parts.early, early_config, f"{source} (frame-only part)")
    rest = build_session(parts.rest, rest_config, f"{source} (rest)")
    _check_parts(tail, early, rest)
    return early, rest


def _check_parts(tail: GraphFile, early: ort.InferenceSession, rest: ort.InferenceSession) -> None:
    """The two parts on a random frame and state give every output of the whole tail, bit for
    bit (each part is optimised on its own: a fusion the cut allowed would show here)."""
    whole = tail.live_session()
    feeds = random_feeds(whole, seed=0)
    want = dict(zip([a.name for a in whole.get_outputs()], whole.run(None, feeds), strict=True))
    for part in (early, rest):
        names = [a.name for a in part.get_outputs()]
        got = part.run(names, {a.name: feeds[a.name] for a in part.get_inputs()})
        for name, value in zip(names, got, strict=True):
            if not np.array_equal(value, want[name]):
                diff = float(np.max(np.abs(value.astype(np.float64) - want[name])))
                raise ContractError(
                    f"{tail.path}: --tail-thread: its split gives {name} {diff:.3g} away from "
                    f"the whole tail's; run without --tail-thread"
                )


def _with_session(graph: GraphFile, config: SessionConfig) -> GraphFile:
    """``graph`` with its session; a profile file prefix gets the graph kind appended (one
    model's graphs are loaded within a second, and onnxruntime names profiles by the second)."""
    if config.profile_prefix is not None:
        kind = graph.contract.graph_kind
        config = replace(config, profile_prefix=f"{config.profile_prefix}{kind}")
    return GraphFile(graph.path, graph.sha256, graph.contract, build_session(graph.path, config))


def _check_output(source: str, session: ort.InferenceSession, name: str) -> None:
    outputs = {arg.name: arg for arg in session.get_outputs()}
    if name not in outputs:
        raise ContractError(
            f"{source}: contract output {name!r} is not a graph output (found {sorted(outputs)})"
        )
    _check_arg(source, "output", outputs[name], name, "tensor(float)", ("batch", 1))


def _check_arg(
    source: str, what: str, arg: ort.NodeArg, name: str, dtype: str, shape: tuple[str | int, ...]
) -> None:
    """``arg`` must be called ``name``, of ``dtype``, of ``shape`` ("batch": symbolic or 1)."""
    if arg.name != name:
        raise ContractError(f"{source}: graph {what} is {arg.name!r}, contract says {name!r}")
    if arg.type != dtype:
        raise ContractError(f"{source}: graph {what} {name!r} is {arg.type}, expected {dtype}")
    found = tuple(arg.shape)
    ok = len(found) == len(shape) and all(
        ((w == "batch" and (not isinstance(f, int) or f in (1, -1))) or f == w)
        for f, w in zip(found, shape, strict=False)
    )
    if not ok:
        want = tuple("N" if w == "batch" else w for w in shape)
        raise ContractError(
            f"{source}: graph {what} {name!r} has shape {list(found)}, "
            f"the contract implies {list(want)}"
        )


def _string_pair(entry: bytes, source: str) -> tuple[str, str]:
    """A StringStringEntryProto: field 1 key, field 2 value."""
    out = {1: "", 2: ""}
    pos = 0
    while pos < len(entry):
        key, pos = read_varint(entry, pos, source)
        if key & 7 != 2:
            raise ModelFileError(f"{source}: malformed metadata_props entry")
        length, pos = read_varint(entry, pos, source)
        out[key >> 3] = entry[pos : pos + length].decode("utf-8", errors="replace")
        pos += length
    return out[1], out[2]
