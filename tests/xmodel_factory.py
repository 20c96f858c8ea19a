"""Build compiled-xmodel look-alikes with the reader's own protobuf schema, for tests that need a deployable one.

The same construction as tests/test_xmodel.py (no real SuperPoint xmodel can be stored here): a USER input, one
DPU subgraph holding the two heads, and a CPU subgraph converting them to float (plus an optional softmax).
"""

from pathlib import Path

from superpoint_dpu.compile.xmodel import GraphProto

FP_25, FP_30 = 0x101000016010407, 0x101000056010407


def _attr(entry, value) -> None:
    if isinstance(value, bool):
        entry.bool_value = value
    elif isinstance(value, int):
        if value >= 2**31:
            entry.uint64_value = value
        else:
            entry.int32_value = value
    else:
        entry.string_value = value


def _op(graph, name, kind, shape, inputs=(), fix_point=None, data_type=2, bit_width=8) -> None:
    op = graph.op_node.add(op_name=name, op_type=kind)
    if inputs:
        op.args.add(arg_name="input", arg_ops=list(inputs))
    t = op.output_tensor
    t.tensor_name, t.data_type, t.tensor_bit_width = name, data_type, bit_width
    t.tensor_dim.extend(shape)
    if fix_point is not None:
        _attr(t.tensor_attr["fix_point"], fix_point)


def _subgraph(parent, name, device, ops, **attrs):
    s = parent.subg_child.add(subgraph_name=name, op_name=ops)
    for key, value in dict(device=device, **attrs).items():
        _attr(s.subg_attr[key], value)
    return s


def superpoint_graph(
    h=480,
    w=640,
    fingerprint=FP_25,
    heads=(65, 256),
    softmax=True,
    swap=False,
    input_fix_point=6,
    fix_points=None,
    softmax_fix_point=None,
):
    """A compiled-xmodel look-alike: USER image, one DPU subgraph with the heads, CPU fix2float (+ softmax,
    + float2fix to ``softmax_fix_point`` when given). ``fix_points`` maps a head's channel count to its fix point
    (default: 3 + 2 * position)."""
    g = GraphProto(graph_name="SuperPoint")
    _op(g, "image", "data-fix", (1, h, w, 1), fix_point=input_fix_point)
    _op(g, "image_upload", "upload", (1, h, w, 1), ["image"], fix_point=input_fix_point)
    channels = list(reversed(heads) if swap else heads)
    for i, c in enumerate(channels):
        fp = (fix_points or {}).get(c, 3 + 2 * i)
        _op(g, f"head{i}", "conv2d-fix", (1, h // 8, w // 8, c), ["image_upload"], fix_point=fp)
        _op(g, f"head{i}_download", "download", (1, h // 8, w // 8, c), [f"head{i}"], fix_point=fp)
        _op(g, f"head{i}_float", "fix2float", (1, h // 8, w // 8, c), [f"head{i}_download"], None, 4, 32)
    cpu_extra = []
    if softmax:
        semi = channels.index(65) if 65 in channels else 0
        _op(g, "prob", "softmax", (1, h // 8, w // 8, channels[semi]), [f"head{semi}_float"], None, 4, 32)
        g.op_node[-1].op_attr["axis"].int32_value = -1
        cpu_extra.append("prob")
        if softmax_fix_point is not None:
            _op(g, "prob_fix", "float2fix", (1, h // 8, w // 8, channels[semi]), ["prob"], softmax_fix_point)
            g.op_node[-1].op_attr["fix_point"].int32_value = softmax_fix_point
            g.op_node[-1].op_attr["round_mode"].string_value = "DPU_ROUND"
            cpu_extra.append("prob_fix")
    root = g.subg_root
    root.subgraph_name = "root"
    _subgraph(root, "subgraph_image", "USER", ["image"])
    dpu_ops = ["image_upload"] + [f"head{i}{s}" for i in range(len(channels)) for s in ("", "_download")]
    _subgraph(root, "subgraph_dpu", "DPU", dpu_ops, dpu_fingerprint=fingerprint, dpu_name="DPUCZDX8G_ISA1_B4096")
    cpu_ops = [f"head{i}_float" for i in range(len(channels))] + cpu_extra
    _subgraph(root, "subgraph_cpu", "CPU", cpu_ops)
    return g


def write_superpoint_xmodel(path: Path, **options) -> Path:
    """Write ``superpoint_graph(**options)`` to ``path`` and return it."""
    path = Path(path)
    path.write_bytes(superpoint_graph(**options).SerializeToString())
    return path
