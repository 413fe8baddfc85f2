"""An ONNX model cut down to the outputs a caller reads, without the ``onnx`` package (the runtime is torch- and
onnx-free: onnxruntime alone).

onnxruntime runs every node of a graph at every call, whatever outputs a call asks for: an exported qnav
model's ``ArgMax`` (the ``action`` output) costs the runtime's single step ≈ 2 µs of a ≈ 10 µs inference
although the step reads only ``q`` (docs/runtime.md, "Benchmarks"). :func:`prune_outputs` removes the graph
outputs not asked for and every node that only they need, working on the protobuf wire format directly:
the few ONNX fields it reads are named below, every other byte (weights, metadata, opsets) is copied as is.

The protobuf wire format: a message is a sequence of fields, each a varint key ``field_number << 3 |
wire_type`` and a value — a varint (type 0), 8 bytes (1), a varint length and that many bytes (2), or 4
bytes (5). Nested messages and strings are length-delimited (type 2).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

# Field numbers of onnx.proto3 that the pruning reads.
MODEL_GRAPH = 7  # ModelProto.graph
GRAPH_NODE = 1  # GraphProto.node (repeated NodeProto)
GRAPH_OUTPUT = 12  # GraphProto.output (repeated ValueInfoProto)
GRAPH_VALUE_INFO = 13  # GraphProto.value_info (repeated ValueInfoProto)
NODE_INPUT = 1  # NodeProto.input (repeated string)
NODE_OUTPUT = 2  # NodeProto.output (repeated string)
NODE_ATTRIBUTE = 5  # NodeProto.attribute (repeated AttributeProto)
ATTRIBUTE_GRAPH = 6  # AttributeProto.g
ATTRIBUTE_GRAPHS = 11  # AttributeProto.graphs
VALUE_INFO_NAME = 1  # ValueInfoProto.name

_LENGTH_DELIMITED = 2


class OnnxFormatError(ValueError):
    """Bytes that are not a well-formed ONNX model (or lack an output asked for)."""


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= len(buf) or shift > 63:
            raise OnnxFormatError("truncated or overlong varint")
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7


def _encode_varint(value: int) -> bytes:
    out = bytearray()
    while value >= 0x80:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _fields(buf: bytes) -> Iterator[tuple[int, int, bytes, bytes]]:
    """(field number, wire type, the field's whole bytes, its payload for type 2 else b"") of a message."""
    pos = 0
    while pos < len(buf):
        start = pos
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        payload = b""
        if wire == 0:
            _, pos = _varint(buf, pos)
        elif wire == 1:
            pos += 8
        elif wire == 5:
            pos += 4
        elif wire == _LENGTH_DELIMITED:
            length, pos = _varint(buf, pos)
            payload = buf[pos:pos + length]
            pos += length
        else:
            raise OnnxFormatError(f"unsupported protobuf wire type {wire}")
        if pos > len(buf) or number == 0:
            raise OnnxFormatError("truncated protobuf field")
        yield number, wire, buf[start:pos], payload


def _strings(message: bytes, number: int) -> list[str]:
    """The repeated string field ``number`` of ``message``."""
    try:
        return [p.decode() for n, w, _, p in _fields(message) if n == number and w == _LENGTH_DELIMITED]
    except UnicodeDecodeError:
        raise OnnxFormatError("a name is not UTF-8") from None


def _name(value_info: bytes) -> str:
    """A ValueInfoProto's name ("" if it has none)."""
    names = _strings(value_info, VALUE_INFO_NAME)
    return names[0] if names else ""


def _has_subgraph(node: bytes) -> bool:
    return any(
        n == NODE_ATTRIBUTE and any(m in (ATTRIBUTE_GRAPH, ATTRIBUTE_GRAPHS) for m, _, _, _ in _fields(p))
        for n, _, _, p in _fields(node)
    )


def graph_outputs(model: bytes) -> list[str]:
    """The names of the graph outputs of a serialised ModelProto."""
    return [_name(p) for n, _, _, p in _fields(_graph_of(model)) if n == GRAPH_OUTPUT]


def _graph_of(model: bytes) -> bytes:
    graphs = [p for n, w, _, p in _fields(model) if n == MODEL_GRAPH and w == _LENGTH_DELIMITED]
    if len(graphs) != 1:
        raise OnnxFormatError("not an ONNX model (no single graph)")
    return graphs[0]


def prune_outputs(model: bytes, keep: Iterable[str]) -> bytes:
    """``model`` (a serialised ModelProto) with only the graph outputs ``keep`` and the nodes they need.

    Nodes are walked from the last (ONNX lists them in topological order): a node is kept if one of its outputs
    is needed, and then its inputs are needed too. A graph with a control-flow node (a subgraph attribute,
    which may read any outer name) is returned unchanged, as is one where nothing would be removed.
    """
    keep = set(keep)
    graph = _graph_of(model)
    fields = list(_fields(graph))
    names = {_name(p) for n, _, _, p in fields if n == GRAPH_OUTPUT}
    if missing := keep - names:
        raise OnnxFormatError(f"the graph has no output {sorted(missing)[0]!r}")
    nodes = [p for n, _, _, p in fields if n == GRAPH_NODE]
    if any(_has_subgraph(node) for node in nodes):
        return model
    needed = set(keep)
    kept_nodes: set[int] = set()
    for i in range(len(nodes) - 1, -1, -1):
        if needed.intersection(_strings(nodes[i], NODE_OUTPUT)):
            kept_nodes.add(i)
            needed.update(name for name in _strings(nodes[i], NODE_INPUT) if name)
    if len(kept_nodes) == len(nodes) and names == keep:
        return model
    produced = {name for i in kept_nodes for name in _strings(nodes[i], NODE_OUTPUT)}
    out = bytearray()
    node_index = -1
    for number, _, whole, payload in fields:
        if number == GRAPH_NODE:
            node_index += 1
            wanted = node_index in kept_nodes
        elif number == GRAPH_OUTPUT:
            wanted = _name(payload) in keep
        elif number == GRAPH_VALUE_INFO:  # shape annotations of intermediate values: those still computed
            wanted = _name(payload) in produced | needed
        else:
            wanted = True
        if wanted:
            out += whole
    new_graph = _encode_varint(MODEL_GRAPH << 3 | _LENGTH_DELIMITED) + _encode_varint(len(out)) + bytes(out)
    result = bytearray()
    for number, wire, whole, _ in _fields(model):
        result += new_graph if number == MODEL_GRAPH and wire == _LENGTH_DELIMITED else whole
    return bytes(result)
