"""The streaming tail in two graphs: what depends on the frame alone, and the rest.

The tail of frame t computes column 1 over x[t] (``next_a_*``: from the zero state, so from the
frame alone) and column 2 from the cached column 1 of x[t-1] (``next_b_*``: what the next head
reads). Only the second stands between this frame's command and the next head; the first is
needed by the next frame's tail only. So the runner can run the frame-only outputs on a thread
of its own, at a lower priority, while the next head runs (``runner.StreamingRunner``,
``SessionConfig.tail_thread``).

Which outputs depend on the frame alone is read off the graph, not assumed: each output's
graph inputs are found by walking the nodes in the file's order. The two graphs are written from
the tail's own bytes at the protobuf wire level (the ``onnx`` package is a training-side
dependency): every top-level field of the model as it is but its metadata, and a graph with
the nodes, initializers and value infos each set of outputs needs, field for field as in the file.
No node is changed, so each output is computed by the same operators as in the tail (the
runner's self-test checks the outputs on this CPU, as for any model).
"""

from __future__ import annotations

from dataclasses import dataclass

from .protowire import read_varint
from .session import ModelFileError

_MODEL_GRAPH, _MODEL_METADATA = 7, 14
_GRAPH_NODE, _GRAPH_INITIALIZER, _GRAPH_INPUT, _GRAPH_OUTPUT = 1, 5, 11, 12
_GRAPH_VALUE_INFO, _GRAPH_SPARSE_INITIALIZER = 13, 15
_NODE_INPUT, _NODE_OUTPUT, _NODE_ATTRIBUTE = 1, 2, 5
_ATTRIBUTE_GRAPH, _ATTRIBUTE_GRAPHS = 6, 11  # a subgraph reads outer names: not walked here
_TENSOR_NAME, _VALUE_INFO_NAME = 8, 1


@dataclass(frozen=True)
class TailParts:
    """The tail as two serialized models: ``early`` (the frame input -> ``early_outputs``) and
    ``rest`` (the tail's inputs it needs -> ``rest_outputs``)."""

    early: bytes
    rest: bytes
    early_outputs: tuple[str, ...]
    rest_outputs: tuple[str, ...]


def _fields(data: bytes, source: str) -> list[tuple[int, int, int, int]]:
    """Every top-level field of a message: (field number, wire type, start of the field's
    bytes including its key, start of its value); the value runs to the next start."""
    out, pos = [], 0
    while pos < len(data):
        start = pos
        key, pos = read_varint(data, pos, source)
        number, wire = key >> 3, key & 7
        value = pos
        if wire == 0:
            _, pos = read_varint(data, pos, source)
        elif wire in (1, 5):
            pos += 8 if wire == 1 else 4
        elif wire == 2:
            length, value = read_varint(data, pos, source)
            pos = value + length
        else:
            raise ModelFileError(f"{source}: not an ONNX model (bad protobuf at byte {pos})")
        if pos > len(data):
            raise ModelFileError(f"{source}: ONNX file truncated or corrupt (at byte {start})")
        out.append((number, wire, start, value))
    return out


@dataclass(frozen=True)
class _Field:
    number: int
    raw: bytes  # key and value, as in the file
    value: bytes  # a length-delimited field's payload (b"" for the others)


def _split_fields(data: bytes, source: str) -> list[_Field]:
    spans = _fields(data, source)
    ends = [s[2] for s in spans[1:]] + [len(data)]
    return [
        _Field(n, data[start:end], data[value:end] if wire == 2 else b"")
        for (n, wire, start, value), end in zip(spans, ends, strict=True)
    ]


def _strings(message: bytes, number: int, source: str) -> list[str]:
    return [f.value.decode("utf-8") for f in _split_fields(message, source) if f.number == number]


def _name(message: bytes, number: int, source: str) -> str:
    names = _strings(message, number, source)
    return names[-1] if names else ""  # protobuf: the last one of a singular field counts


@dataclass(frozen=True)
class _Node:
    raw: bytes
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    has_subgraph: bool


def _node(f: _Field, source: str) -> _Node:
    parts = _split_fields(f.value, source)
    attributes = [_split_fields(p.value, source) for p in parts if p.number == _NODE_ATTRIBUTE]
    return _Node(
        f.raw,
        tuple(p.value.decode() for p in parts if p.number == _NODE_INPUT),
        tuple(p.value.decode() for p in parts if p.number == _NODE_OUTPUT),
        any(a.number in (_ATTRIBUTE_GRAPH, _ATTRIBUTE_GRAPHS) for attr in attributes for a in attr),
    )


def _graph(model: bytes, source: str) -> tuple[list[_Field], int]:
    fields = _split_fields(model, source)
    graphs = [i for i, f in enumerate(fields) if f.number == _MODEL_GRAPH]
    if len(graphs) != 1:
        raise ModelFileError(f"{source}: not an ONNX model we read ({len(graphs)} graphs)")
    return fields, graphs[0]


def _key(number: int, length: int) -> bytes:
    out = bytearray()
    for v in (number << 3 | 2, length):
        while True:
            byte = v & 0x7F
            v >>= 7
            out.append(byte | (0x80 if v else 0))
            if not v:
                break
    return bytes(out)


def split_tail(
    model: bytes, frame_input: str, source: str, read_next: frozenset[str] = frozenset()
) -> TailParts | None:
    """The tail ``model`` in its frame-only part and the rest; None when there is nothing to
    split (no output depends on ``frame_input`` alone, or every one does, or the graph has
    subgraphs, sparse initializers or nodes out of order, which this walk does not follow).
    The rest keeps every input of the tail. Outputs in
    ``read_next`` (what the next head reads) stay in the rest, frame-only or not: the part may
    still run when the next head does."""
    fields, gi = _graph(model, source)
    graph = _split_fields(fields[gi].value, source)
    if any(f.number == _GRAPH_SPARSE_INITIALIZER for f in graph):
        return None
    nodes = [_node(f, source) for f in graph if f.number == _GRAPH_NODE]
    if any(n.has_subgraph for n in nodes):
        return None
    constants = {
        _name(f.value, _TENSOR_NAME, source) for f in graph if f.number == _GRAPH_INITIALIZER
    }
    graph_inputs = [
        _name(f.value, _VALUE_INFO_NAME, source) for f in graph if f.number == _GRAPH_INPUT
    ]
    outputs = [_name(f.value, _VALUE_INFO_NAME, source) for f in graph if f.number == _GRAPH_OUTPUT]
    if frame_input not in graph_inputs:
        raise ModelFileError(f"{source}: no graph input {frame_input!r} to split the tail on")
    reads: dict[str, frozenset[str]] = {n: frozenset({n}) for n in graph_inputs}
    for n in constants:
        reads[n] = frozenset()
    for node in nodes:
        if any(i and i not in reads for i in node.inputs):
            return None  # read before it is made: not in the order this walk needs
        used = frozenset().union(*(reads[i] for i in node.inputs if i))
        for o in node.outputs:
            reads[o] = used
    if any(o not in reads for o in outputs):
        return None
    early = tuple(o for o in outputs if o not in read_next and reads[o] == {frame_input})
    rest = tuple(o for o in outputs if o not in early)
    if not early or not rest:
        return None
    return TailParts(
        _submodel(fields, gi, graph, nodes, early, source),
        _submodel(fields, gi, graph, nodes, rest, source, keep_inputs=True),
        early,
        rest,
    )


def _submodel(
    fields: list[_Field],
    gi: int,
    graph: list[_Field],
    nodes: list[_Node],
    outputs: tuple[str, ...],
    source: str,
    keep_inputs: bool = False,
) -> bytes:
    """The model with a graph of only what ``outputs`` need, every kept field as it was, and
    without the file's metadata (its contract, whose hash is the whole graph's)."""
    needed = set(outputs)
    kept_nodes = set()
    for k in range(len(nodes) - 1, -1, -1):
        if needed.intersection(nodes[k].outputs):
            kept_nodes.add(k)
            needed.update(i for i in nodes[k].inputs if i)
    node_raw = {nodes[k].raw for k in kept_nodes}
    if keep_inputs:  # an initializer may also be listed as a graph input (IR < 4)
        needed.update(
            _name(f.value, _VALUE_INFO_NAME, source) for f in graph if f.number == _GRAPH_INPUT
        )
    body = bytearray()
    for f in graph:
        keep = True
        if f.number == _GRAPH_NODE:
            keep = f.raw in node_raw
        elif f.number == _GRAPH_INITIALIZER:
            keep = _name(f.value, _TENSOR_NAME, source) in needed
        elif f.number == _GRAPH_INPUT:
            keep = keep_inputs or _name(f.value, _VALUE_INFO_NAME, source) in needed
        elif f.number == _GRAPH_VALUE_INFO:
            keep = _name(f.value, _VALUE_INFO_NAME, source) in needed
        elif f.number == _GRAPH_OUTPUT:
            keep = _name(f.value, _VALUE_INFO_NAME, source) in outputs
        if keep:
            body += f.raw
    out = bytearray()
    for i, f in enumerate(fields):
        if f.number != _MODEL_METADATA:
            out += _key(_MODEL_GRAPH, len(body)) + body if i == gi else f.raw
    return bytes(out)
