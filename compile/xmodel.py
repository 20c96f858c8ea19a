"""Read a Vitis AI xmodel (``serial_v2.Graph`` protobuf) into plain dataclasses.

The schema is built here, at import time, from a FileDescriptorProto that names only the fields
this package needs (see docs/TOOLCHAIN.md, "The xmodel file"); everything else in the file is
skipped by protobuf as unknown fields. No generated ``_pb2`` code and no ``protoc`` are needed, and
neither Xilinx's ``xir`` nor ``vart`` (which are not on PyPI).

Board-side module: imports only the standard library, numpy and protobuf.
"""

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Tuple

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message, message_factory

from ..core.errors import XModelError
from ..core.pathlike import PathLike

MAX_FILE_BYTES = 2 * 1024**3  # protobuf cannot hold a message of 2 GiB or more
MAX_SUBGRAPH_DEPTH = 32  # real files nest 3 levels (root, device subgraphs, DPU super-layers)

# Tensor.data_type. Vitis AI 3.x inserted BFLOAT before UNKNOWN, so 5 means BFLOAT there and UNKNOWN in 2.x.
DATA_TYPES = ("INT", "UINT", "XINT", "XUINT", "FLOAT")

_PACKAGE = "superpoint_dpu.xir_v2"
_FDP = descriptor_pb2.FieldDescriptorProto

# AttrValue oneof: (field name, field number, scalar type or message name). Checked against the real files:
# bool 4, int32 5, uint64 8, string 11, Bytes 12, Int32Vec 14, FloatVec 18 (empty defaults in op_defs),
# StringVec 20, map<string,int32> 22, map<string,string> 26, map<string,Bytes> 27. The other kinds follow
# XIR's numbering, unverified here: a different layout would at worst be misread or refused with XModelError.
_SCALARS = [
    ("bool_value", 4, _FDP.TYPE_BOOL),
    ("int32_value", 5, _FDP.TYPE_INT32),
    ("uint32_value", 6, _FDP.TYPE_UINT32),
    ("int64_value", 7, _FDP.TYPE_INT64),
    ("uint64_value", 8, _FDP.TYPE_UINT64),
    ("float_value", 9, _FDP.TYPE_FLOAT),
    ("double_value", 10, _FDP.TYPE_DOUBLE),
    ("string_value", 11, _FDP.TYPE_STRING),
]
_VECTORS = [  # (message name, element type or message name, AttrValue field number)
    ("BoolVec", _FDP.TYPE_BOOL, 13),
    ("Int32Vec", _FDP.TYPE_INT32, 14),
    ("Uint32Vec", _FDP.TYPE_UINT32, 15),
    ("Int64Vec", _FDP.TYPE_INT64, 16),
    ("Uint64Vec", _FDP.TYPE_UINT64, 17),
    ("FloatVec", _FDP.TYPE_FLOAT, 18),
    ("DoubleVec", _FDP.TYPE_DOUBLE, 19),
    ("StringVec", _FDP.TYPE_STRING, 20),
    ("BytesVec", "Bytes", 21),
]
_MAPS = [  # (message name, value type or message name, AttrValue field number)
    ("MapString2Int32", _FDP.TYPE_INT32, 22),
    ("MapString2Uint32", _FDP.TYPE_UINT32, 23),
    ("MapString2Int64", _FDP.TYPE_INT64, 24),
    ("MapString2Uint64", _FDP.TYPE_UINT64, 25),
    ("MapString2String", _FDP.TYPE_STRING, 26),
    ("MapString2Bytes", "Bytes", 27),
    ("MapString2Int32Vec", "Int32Vec", 28),
    ("MapString2Uint32Vec", "Uint32Vec", 29),
    ("MapString2Int64Vec", "Int64Vec", 30),
    ("MapString2Uint64Vec", "Uint64Vec", 31),
    ("MapString2StringVec", "StringVec", 32),
]


def _add_field(msg, name: str, number: int, kind, repeated: bool = False, oneof: Optional[int] = None) -> None:
    f = msg.field.add(name=name, number=number)
    f.label = _FDP.LABEL_REPEATED if repeated else _FDP.LABEL_OPTIONAL
    if isinstance(kind, str):
        f.type, f.type_name = _FDP.TYPE_MESSAGE, "." + _PACKAGE + "." + kind
    else:
        f.type = kind
    if oneof is not None:
        f.oneof_index = oneof


def _add_map(msg, name: str, number: int, value_kind) -> None:
    """A proto3 ``map<string, value_kind> name = number`` field: a nested *Entry message plus a repeated field."""
    entry_name = "".join(part.capitalize() for part in name.split("_")) + "Entry"
    entry = msg.nested_type.add(name=entry_name)
    entry.options.map_entry = True
    _add_field(entry, "key", 1, _FDP.TYPE_STRING)
    _add_field(entry, "value", 2, value_kind)
    _add_field(msg, name, number, msg.name + "." + entry_name, repeated=True)


def _snake(name: str) -> str:
    """XIR's field names: "MapString2Int32Vec" -> "map_string_2_int32_vec"."""
    return re.sub(r"(?<=[a-z0-9])(?=[A-Z])|(?<=[a-z])(?=2)", "_", name).lower()


def _schema() -> descriptor_pb2.FileDescriptorProto:
    """The minimal ``graph_proto_v2`` schema: Graph, OPNode, Tensor, SubGraph, AttrValue and its kinds."""
    fdp = descriptor_pb2.FileDescriptorProto(name="superpoint_dpu_xir_v2.proto", package=_PACKAGE, syntax="proto3")
    _add_field(fdp.message_type.add(name="Bytes"), "value", 1, _FDP.TYPE_BYTES)
    for name, element, _ in _VECTORS:
        _add_field(fdp.message_type.add(name=name), "value", 1, element, repeated=True)
    for name, value, _ in _MAPS:
        _add_map(fdp.message_type.add(name=name), "value", 1, value)

    attr = fdp.message_type.add(name="AttrValue")
    attr.oneof_decl.add(name="value")
    for name, number, kind in _SCALARS:
        _add_field(attr, name, number, kind, oneof=0)
    _add_field(attr, "bytes_value", 12, "Bytes", oneof=0)
    for name, _, number in _VECTORS + _MAPS:
        _add_field(attr, _snake(name) + "_value", number, name, oneof=0)

    arg = fdp.message_type.add(name="OpArg")
    _add_field(arg, "arg_name", 1, _FDP.TYPE_STRING)
    _add_field(arg, "arg_ops", 2, _FDP.TYPE_STRING, repeated=True)

    tensor = fdp.message_type.add(name="Tensor")
    _add_field(tensor, "tensor_name", 1, _FDP.TYPE_STRING)
    _add_field(tensor, "tensor_dim", 2, _FDP.TYPE_INT32, repeated=True)
    _add_field(tensor, "data_type", 5, _FDP.TYPE_INT32)
    _add_field(tensor, "tensor_bit_width", 6, _FDP.TYPE_INT32)
    _add_map(tensor, "tensor_attr", 10, "AttrValue")

    op = fdp.message_type.add(name="OPNode")
    _add_field(op, "op_name", 1, _FDP.TYPE_STRING)
    _add_field(op, "op_type", 2, _FDP.TYPE_STRING)
    _add_map(op, "op_attr", 3, "AttrValue")
    _add_field(op, "args", 4, "OpArg", repeated=True)
    _add_field(op, "output_tensor", 5, "Tensor")

    subgraph = fdp.message_type.add(name="SubGraph")
    _add_field(subgraph, "subgraph_name", 1, _FDP.TYPE_STRING)
    _add_field(subgraph, "op_name", 3, _FDP.TYPE_STRING, repeated=True)
    _add_map(subgraph, "subg_attr", 5, "AttrValue")
    _add_field(subgraph, "subg_child", 10, "SubGraph", repeated=True)

    op_def = fdp.message_type.add(name="OpDef")
    _add_field(op_def, "name", 1, _FDP.TYPE_STRING)
    _add_field(op_def, "annotation", 4, _FDP.TYPE_STRING)

    graph = fdp.message_type.add(name="Graph")
    _add_field(graph, "graph_name", 1, _FDP.TYPE_STRING)
    _add_field(graph, "op_node", 5, "OPNode", repeated=True)
    _add_field(graph, "subg_root", 10, "SubGraph")
    _add_map(graph, "graph_attr", 11, "AttrValue")
    _add_field(graph, "op_defs", 101, "OpDef", repeated=True)
    return fdp


def _graph_class():
    pool = descriptor_pool.DescriptorPool()
    pool.Add(_schema())
    descriptor = pool.FindMessageTypeByName(_PACKAGE + ".Graph")
    if hasattr(message_factory, "GetMessageClass"):  # protobuf >= 4.21
        return message_factory.GetMessageClass(descriptor)
    return message_factory.MessageFactory(pool).GetPrototype(descriptor)  # protobuf 3.20 (the board's)


GraphProto = _graph_class()


# ---------------------------------------------------------------------------------------------------------------
# The decoded model

AttrDict = Dict[str, object]


@dataclass(frozen=True)
class XTensor:
    """An op's output tensor: shape as stored (NHWC for feature maps), type, and fix point if quantised.

    ``fix_point`` comes from the tensor's own ``fix_point`` attribute (compiled xmodels) or, for the output of
    a ``fix`` op in a quantised ``*_int.xmodel``, from that op's attribute: real = q * 2**-fix_point.
    """

    name: str
    shape: Tuple[int, ...]
    data_type: str  # "XINT8", "FLOAT32", ...
    bit_width: int
    fix_point: Optional[int]
    producer: str  # the op whose output this is
    attrs: AttrDict = field(default_factory=dict, repr=False, compare=False)


@dataclass
class XOp:
    """One op of the graph: name, XIR type (``conv2d-fix``, ``fix``, ``const``, ...), attributes, inputs."""

    name: str
    type: str
    attrs: AttrDict
    inputs: Dict[str, Tuple[str, ...]]  # argument name -> names of the ops feeding it
    output: XTensor

    @property
    def input_ops(self) -> Tuple[str, ...]:
        return tuple(name for names in self.inputs.values() for name in names)


@dataclass
class XSubgraph:
    """A node of the subgraph tree; ``device`` is USER, DPU or CPU on the root's children of a compiled model."""

    name: str
    device: str  # "" where the file does not say (the root, quantised models)
    attrs: AttrDict
    op_names: Tuple[str, ...]  # the ops listed on this node itself (leaves list theirs)
    children: List["XSubgraph"]
    all_ops: Tuple[str, ...] = ()  # every op of this subgraph and its descendants, in graph order
    inputs: List[XTensor] = field(default_factory=list)
    outputs: List[XTensor] = field(default_factory=list)

    @property
    def dpu_fingerprint(self) -> Optional[int]:
        value = self.attrs.get("dpu_fingerprint")
        return value if isinstance(value, int) and not isinstance(value, bool) else None

    @property
    def dpu_name(self) -> Optional[str]:
        value = self.attrs.get("dpu_name")
        return value if isinstance(value, str) else None

    def walk(self) -> Iterator[Tuple[int, "XSubgraph"]]:
        """(depth, subgraph) for this node and all below it, depth first."""
        stack = [(0, self)]
        while stack:
            depth, node = stack.pop()
            yield depth, node
            stack.extend((depth + 1, child) for child in reversed(node.children))


@dataclass
class XModel:
    """A whole xmodel: graph name and attributes, ops in file order, and the subgraph tree."""

    path: Path
    size: int
    graph_name: str
    attrs: AttrDict
    ops: Dict[str, XOp]
    root: XSubgraph
    op_defs: Dict[str, str]  # op type -> its annotation (custom ops say "This operator is not defined by XIR.")

    @property
    def compiled(self) -> bool:
        """True for a vai_c_xir output (the root has device subgraphs); False for a quantised ``*_int.xmodel``."""
        return bool(self.root.children)

    @property
    def subgraphs(self) -> List[XSubgraph]:
        """The root's children: USER, DPU and CPU subgraphs in file order."""
        return list(self.root.children)

    def by_device(self, device: str) -> List[XSubgraph]:
        return [s for s in self.root.children if s.device == device]

    @property
    def compiler_version(self) -> Optional[str]:
        """The xcompiler version from ``libs_info`` (e.g. "2.5.0"), or None for files that do not record it."""
        libs = self.attrs.get("libs_info")
        if isinstance(libs, dict):
            for key in libs:
                if isinstance(key, str) and key.startswith("xcompiler."):
                    return key.split(" ", 1)[0][len("xcompiler.") :] or None
        return None

    def consumers(self) -> Dict[str, List[str]]:
        """op name -> names of the ops that take its output."""
        users: Dict[str, List[str]] = {name: [] for name in self.ops}
        for op in self.ops.values():
            for src in op.input_ops:
                users[src].append(op.name)
        return users

    @property
    def graph_outputs(self) -> List[XTensor]:
        """Tensors nobody consumes, or listed in the ``return_ops`` graph attribute."""
        users = self.consumers()
        returned = self.attrs.get("return_ops")
        returned = set(returned) if isinstance(returned, list) else set()
        return [op.output for op in self.ops.values() if not users[op.name] or op.name in returned]

    def const_data(self, name: str) -> np.ndarray:
        """The data of a ``const``/``const-fix`` op as an array of its shape (float32 weights in *_int.xmodel)."""
        op = self.ops.get(name)
        if op is None or "data" not in op.attrs:
            raise XModelError(f"{self.path}: op {name!r} does not exist or holds no data")
        return _array(self.path, op)


# ---------------------------------------------------------------------------------------------------------------
# Decoding

_DTYPES = {
    "FLOAT32": np.float32,
    "FLOAT64": np.float64,
    "XINT8": np.int8,
    "INT8": np.int8,
    "XUINT8": np.uint8,
    "UINT8": np.uint8,
    "INT16": np.int16,
    "INT32": np.int32,
    "INT64": np.int64,
    "UINT32": np.uint32,
}


def _array(path: Path, op: XOp) -> np.ndarray:
    data, dtype = op.attrs["data"], _DTYPES.get(str(op.attrs.get("data_type", op.output.data_type)).upper())
    if not isinstance(data, bytes) or dtype is None:
        raise XModelError(f"{path}: op {op.name!r} has data of an unsupported type {op.attrs.get('data_type')!r}")
    shape = op.output.shape
    itemsize = np.dtype(dtype).itemsize
    if len(data) != itemsize * int(np.prod(shape, dtype=np.int64)) or any(d < 0 for d in shape):
        raise XModelError(f"{path}: op {op.name!r} holds {len(data)} bytes, which is not a {shape} array of {dtype}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _attr_value(value) -> object:
    """A Python value for one AttrValue: scalars as they are, vectors as lists, maps as dicts, bytes as bytes."""
    kind = value.WhichOneof("value")
    if kind is None:
        return None
    inner = getattr(value, kind)
    if kind == "bytes_value":
        return inner.value
    if kind.startswith("map_"):
        return {k: _plain(v) for k, v in inner.value.items()}
    if kind.endswith("_vec_value"):
        return [_plain(v) for v in inner.value]
    return inner


def _plain(value) -> object:
    """Vector/map element: a Bytes or *Vec message becomes bytes or a list, a scalar stays as it is."""
    if isinstance(value, message.Message):
        inner = value.value
        return inner if isinstance(inner, bytes) else list(inner)
    return value


def _attrs(proto_map) -> AttrDict:
    return {key: _attr_value(value) for key, value in proto_map.items()}


def _data_type(code: int, bit_width: int, legacy: bool) -> str:
    """``XINT`` + 8 -> "XINT8"; 5 is BFLOAT in Vitis AI 3.x and UNKNOWN in 2.x; anything else is UNKNOWN."""
    if 0 <= code < len(DATA_TYPES):
        name = DATA_TYPES[code]
    elif code == 5 and not legacy:
        name = "BFLOAT"
    else:
        return "UNKNOWN"
    return f"{name}{bit_width}"


def _int_attr(attrs: AttrDict, key: str) -> Optional[int]:
    value = attrs.get(key)
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _op(proto, legacy: bool) -> XOp:
    attrs = _attrs(proto.op_attr)
    t = proto.output_tensor
    tensor_attrs = _attrs(t.tensor_attr)
    fix_point = _int_attr(tensor_attrs, "fix_point")
    if fix_point is None and proto.op_type == "fix":
        fix_point = _int_attr(attrs, "fix_point")
    tensor = XTensor(
        name=t.tensor_name,
        shape=tuple(t.tensor_dim),
        data_type=_data_type(t.data_type, t.tensor_bit_width, legacy),
        bit_width=t.tensor_bit_width,
        fix_point=fix_point,
        producer=proto.op_name,
        attrs=tensor_attrs,
    )
    inputs: Dict[str, Tuple[str, ...]] = {}
    for arg in proto.args:
        inputs[arg.arg_name] = inputs.get(arg.arg_name, ()) + tuple(arg.arg_ops)
    return XOp(name=proto.op_name, type=proto.op_type, attrs=attrs, inputs=inputs, output=tensor)


def _subgraph(path: Path, proto, depth: int) -> XSubgraph:
    if depth > MAX_SUBGRAPH_DEPTH:
        raise XModelError(
            f"{path}: subgraph tree is nested deeper than {MAX_SUBGRAPH_DEPTH} levels; "
            "this is not an xmodel vai_c_xir or vai_q writes"
        )
    attrs = _attrs(proto.subg_attr)
    device = attrs.get("device")
    return XSubgraph(
        name=proto.subgraph_name,
        device=device if isinstance(device, str) else "",
        attrs=attrs,
        op_names=tuple(proto.op_name),
        children=[_subgraph(path, child, depth + 1) for child in proto.subg_child],
    )


def _parse(path: Path, data: bytes):
    graph = GraphProto()
    try:
        graph.ParseFromString(data)
    except Exception:  # DecodeError; some protobuf builds raise RuntimeError or ValueError instead
        raise XModelError(
            f"{path} is not a readable xmodel: its {len(data)} bytes do not parse as the protobuf "
            "message serial_v2.Graph (the file is truncated, corrupted, or of another kind)"
        ) from None
    return graph


def _link(path: Path, model: XModel) -> None:
    """Check op references, then fill each subgraph's op set and its input and output tensors."""
    order = {name: i for i, name in enumerate(model.ops)}
    for op in model.ops.values():
        for src in op.input_ops:
            if src not in model.ops:
                raise XModelError(
                    f"{path}: op {op.name!r} takes input from {src!r}, which is not in the graph; the file is corrupted"
                )
    users = model.consumers()
    graph_outputs = {t.producer for t in model.graph_outputs}

    def fill(node: XSubgraph) -> set:
        ops = set()
        for name in node.op_names:
            if name not in model.ops:
                raise XModelError(
                    f"{path}: subgraph {node.name!r} lists op {name!r}, which is not in the graph; "
                    "the file is corrupted"
                )
            ops.add(name)
        for child in node.children:
            ops |= fill(child)
        node.all_ops = tuple(sorted(ops, key=order.__getitem__))
        inputs = {src for name in node.all_ops for src in model.ops[name].input_ops if src not in ops}
        node.inputs = [model.ops[name].output for name in sorted(inputs, key=order.__getitem__)]
        node.outputs = [
            model.ops[name].output
            for name in node.all_ops
            if name in graph_outputs or any(user not in ops for user in users[name])
        ]
        return ops

    fill(model.root)


def read_xmodel(path: PathLike) -> XModel:
    """Parse the xmodel at ``path``; XModelError (saying what is wrong with which file) if it is not one."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise XModelError(f"cannot read xmodel {path}: {exc.strerror or exc}") from None
    if not path.is_file():
        raise XModelError(f"{path} is not a file; give the path of a .xmodel file")
    if size >= MAX_FILE_BYTES:
        raise XModelError(
            f"{path} is {size} bytes; an xmodel is a single protobuf message, which is always "
            "under 2 GiB, so this is not an xmodel"
        )
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise XModelError(f"cannot read xmodel {path}: {exc.strerror or exc}") from None
    return parse_xmodel(data, path)


def parse_xmodel(data: bytes, path: PathLike = "<bytes>") -> XModel:
    """Parse xmodel bytes (``path`` names them in error messages); see read_xmodel."""
    path = Path(path)
    if not data:
        raise XModelError(f"{path} is empty (0 bytes), not an xmodel")
    graph = _parse(path, data)
    if not graph.graph_name:
        raise XModelError(f"{path} is not an xmodel: it parses as protobuf but has no graph name (field 1)")
    if not graph.op_node:
        raise XModelError(f"{path} is not an xmodel: graph {graph.graph_name!r} has no ops (field 5)")
    if not graph.HasField("subg_root"):
        raise XModelError(f"{path} is not an xmodel: graph {graph.graph_name!r} has no root subgraph (field 10)")
    attrs = _attrs(graph.graph_attr)
    libs = attrs.get("libs_info")
    legacy = isinstance(libs, dict) and any(isinstance(k, str) and k.startswith("xcompiler.2.") for k in libs)
    ops: Dict[str, XOp] = {}
    for proto in graph.op_node:
        if not proto.op_name or not proto.op_type or not proto.HasField("output_tensor"):
            raise XModelError(
                f"{path} is not a valid xmodel: op {proto.op_name!r} of type {proto.op_type!r} "
                "lacks a name, a type or an output tensor"
            )
        if proto.op_name in ops:
            raise XModelError(f"{path} is not a valid xmodel: op {proto.op_name!r} appears twice")
        ops[proto.op_name] = _op(proto, legacy)
    model = XModel(
        path=path,
        size=len(data),
        graph_name=graph.graph_name,
        attrs=attrs,
        ops=ops,
        root=_subgraph(path, graph.subg_root, 0),
        op_defs={d.name: d.annotation for d in graph.op_defs},
    )
    _link(path, model)
    return model
