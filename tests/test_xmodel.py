"""The xmodel reader and the SuperPoint deployment verdict, on real Vitis AI files and on built ones.

The real files (data/xmodels, Apache-2.0, from Xilinx/Vitis-AI) are checked against the values in their
README and against an independent wire-format walk; the built ones cover what the real ones cannot (a deployable
SuperPoint, pathological nesting). Mutated copies must either parse or raise XModelError, quickly.
"""

import json
import random
import time
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from xmodel_factory import superpoint_graph

from superpoint_dpu.compile import xmodel as xm
from superpoint_dpu.compile.inspect_xmodel import BOARDS, deployment_verdict, format_summary, graph_inputs, to_json
from superpoint_dpu.compile.xmodel import GraphProto, parse_xmodel, read_xmodel
from superpoint_dpu.core.errors import ConfigError, SuperPointDpuError, XModelError

DATA = Path(__file__).parent.parent / "data"  # the sample data, shipped in the package
XMODELS = DATA / "xmodels"
TF2_25 = XMODELS / "tf2_custom_op_vai25_kv260.xmodel"
TF2_30 = XMODELS / "tf2_custom_op_vai30_kv260.xmodel"
POINTPILLARS = XMODELS / "pointpillars_custom_op_vai30_kv260.xmodel"
VOXELNET_INT = XMODELS / "VoxelNet_int_vai30.xmodel"
REAL = [TF2_25, TF2_30, POINTPILLARS, VOXELNET_INT]
FP_25, FP_30 = 0x101000016010407, 0x101000056010407


@pytest.fixture(scope="module")
def models():
    return {path.name: read_xmodel(path) for path in REAL}


@pytest.fixture(scope="module")
def raw():
    return {path: path.read_bytes() for path in REAL}


def devices(model):
    return [s.device for s in model.subgraphs]


# ---------------------------------------------------------------------------------------------------------------
# An independent check of the field numbers: a hand-written wire walk, no protobuf package


def _varint(data: bytes, i: int):
    value = shift = 0
    while True:
        byte = data[i]
        i += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if not byte & 0x80:
            return value, i


def _fields(data: bytes):
    i = 0
    while i < len(data):
        key, i = _varint(data, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(data, i)
        elif wire == 2:
            n, i = _varint(data, i)
            value, i = data[i : i + n], i + n
        else:
            width = 8 if wire == 1 else 4
            value, i = data[i : i + width], i + width
        yield number, value


def _wire_subgraphs(data: bytes):
    """(name, device) of the root's children, read straight from the bytes."""
    root = next(v for n, v in _fields(data) if n == 10)
    result = []
    for number, child in _fields(root):
        if number != 10:
            continue
        name, device = "", ""
        for n, v in _fields(child):
            if n == 1:
                name = v.decode()
            elif n == 5:
                entry = dict(_fields(v))
                if entry[1] == b"device":
                    device = dict(_fields(entry[2]))[11].decode()
        result.append((name, device))
    return result


@pytest.mark.parametrize("path", REAL[:3], ids=lambda p: p.name)
def test_subgraph_tree_agrees_with_a_wire_walk(path, models, raw):
    assert [(s.name, s.device) for s in models[path.name].subgraphs] == _wire_subgraphs(raw[path])


# ---------------------------------------------------------------------------------------------------------------
# The real files


@pytest.mark.parametrize(
    "path, fingerprint, compiler", [(TF2_25, FP_25, "2.5.0"), (TF2_30, FP_30, "3.0.0")], ids=["vai25", "vai30"]
)
def test_tf2_custom_op(path, fingerprint, compiler, models):
    model = models[path.name]
    assert model.graph_name == "functional_1" and model.compiled and len(model.ops) == 26
    assert devices(model) == ["USER", "DPU", "CPU", "DPU", "CPU"]
    assert model.compiler_version == compiler
    dpus = model.by_device("DPU")
    assert [s.dpu_fingerprint for s in dpus] == [fingerprint, fingerprint]
    assert {s.dpu_name for s in dpus} == {"DPUCZDX8G_ISA1_B4096"}
    assert [len(s.children) for s in dpus] == [5, 5]
    first = dpus[0]
    assert len(first.inputs) == 1
    x = first.inputs[0]
    assert (x.name, x.shape, x.data_type, x.bit_width, x.fix_point) == ("quant_input_1", (1, 28, 28, 1), "XINT8", 8, -2)
    assert x.producer == "input_1" and model.ops["input_1"].type == "data-fix"
    assert [(t.name, t.shape, t.fix_point) for t in first.outputs] == [("quant_max_pooling2d_1_fix", (1, 2, 2, 64), 3)]
    custom = model.subgraphs[2]
    assert "Mylayer" in {model.ops[n].type for n in custom.all_ops}
    assert "not defined by XIR" in model.op_defs["Mylayer"]
    assert custom.inputs == first.outputs and custom.outputs == dpus[1].inputs
    last = model.subgraphs[4]
    assert [(t.shape, t.data_type, t.fix_point) for t in last.outputs] == [((1, 10), "FLOAT32", None)]
    assert model.graph_outputs == last.outputs


def test_2_5_and_3_0_builds_are_told_apart(models):
    v25 = deployment_verdict(models[TF2_25.name], "kv260")
    v30 = deployment_verdict(models[TF2_30.name], "kv260")
    assert v25.fingerprint_ok is True and v25.vitis_ai == "2.5"
    assert not any("fingerprint 0x" in p for p in v25.problems)
    assert v30.fingerprint_ok is False and v30.vitis_ai == "3.0/3.5"
    refusal = next(p for p in v30.problems if "fingerprint" in p)
    for words in (
        "0x101000056010407",
        "0x101000016010407",
        "Vitis AI 3.0/3.5",
        "CHECK fingerprint fail",
        "killing the Python process",
        "Vitis AI 2.5 docker",
    ):
        assert words in refusal
    assert deployment_verdict(models[TF2_30.name], "kv260", overlay_vitis_ai="3.0").fingerprint_ok is True
    assert deployment_verdict(models[TF2_25.name], "zcu104", overlay_vitis_ai="3.5").fingerprint_ok is False


def test_tf2_verdict_reports_the_superpoint_shape_problems(models):
    verdict = deployment_verdict(models[TF2_25.name], "kv260")
    assert not verdict.ok
    text = " | ".join(verdict.problems)
    assert "2 DPU subgraphs" in text and "asserts exactly one" in text
    assert "28x28" in text and "multiple of 8" in text
    assert "0 outputs with 65 channels" in text and "0 outputs with 256 channels" in text
    assert "custom op 'Mylayer'" in text and "silently ignores" in text
    assert any("fix2float" in n and "harmless" in n for n in verdict.notes)
    assert verdict.input is not None and verdict.input.shape == (1, 28, 28, 1)


def test_pointpillars(models):
    model = models[POINTPILLARS.name]
    assert devices(model) == ["USER", "USER", "DPU", "CPU", "DPU", "CPU", "CPU", "CPU"]
    dpus = model.by_device("DPU")
    assert [s.dpu_fingerprint for s in dpus] == [FP_30, FP_30]
    assert [(t.name, t.shape, t.data_type, t.fix_point) for t in dpus[0].inputs] == [
        ("VoxelNet__input_0_fix", (1, 12000, 100, 4), "XINT8", 6)
    ]
    assert sorted((t.shape[-1], t.fix_point) for t in dpus[1].outputs) == [(12, 4), (18, 3), (42, 6)]
    assert all(t.shape[:3] == (1, 248, 216) for t in dpus[1].outputs)
    assert sorted(t.shape for t in model.graph_outputs) == [(1, 248, 216, 12), (1, 248, 216, 18), (1, 248, 216, 42)]
    assert all(t.data_type == "FLOAT32" for t in model.graph_outputs)
    scatter = model.subgraphs[3]
    assert {model.ops[n].type for n in scatter.all_ops} >= {"PPScatterV2", "transpose"}
    assert sorted(t.name for t in scatter.inputs) == sorted([dpus[0].outputs[0].name, "VoxelNet__input_1"])
    verdict = deployment_verdict(model, "kv260")
    assert not verdict.ok and verdict.fingerprint_ok is False
    assert any("custom op 'PPScatterV2'" in p and "buffer nobody fills" in p for p in verdict.problems)


def test_quantised_voxelnet_int(models):
    model = models[VOXELNET_INT.name]
    assert not model.compiled and model.subgraphs == [] and model.root.name == "root"
    assert model.compiler_version is None and len(model.ops) == 166
    assert model.root.all_ops == tuple(model.ops)
    fixes = [op for op in model.ops.values() if op.type == "fix"]
    assert len(fixes) == 70
    assert all(isinstance(op.attrs["fix_point"], int) and op.output.fix_point == op.attrs["fix_point"] for op in fixes)
    assert {op.attrs["round_mode"] for op in fixes} == {"DPU_ROUND"}
    assert [(t.name, t.shape, fp) for t, fp in graph_inputs(model)] == [
        ("VoxelNet__input_0", (1, 12000, 100, 4), 6),
        ("VoxelNet__input_1", (1, 12000, 4), None),
    ]
    users = model.consumers()
    consts = [op for op in model.ops.values() if op.type == "const"]
    assert len(consts) == 46
    for op in consts:
        data = model.const_data(op.name).astype(np.float64)
        (fix,) = [model.ops[u] for u in users[op.name]]
        assert fix.type == "fix"
        q = data * 2.0 ** fix.attrs["fix_point"]
        assert np.array_equal(q, np.round(q)) and q.min() >= -128 and q.max() <= 127, op.name
    weight = model.const_data("VoxelNet__rpn_conv_box_weight")
    assert weight.shape == (42, 1, 1, 192) and weight.dtype == np.float32  # OHWI
    verdict = deployment_verdict(model)
    assert not verdict.ok and "not compiled" in verdict.problems[0] and "vai_c_xir" in verdict.problems[0]


@pytest.mark.parametrize("path", REAL, ids=lambda p: p.name)
def test_summary_and_json(path, models):
    model = models[path.name]
    verdict = deployment_verdict(model, "kv260")
    text = format_summary(model, verdict)
    assert model.graph_name in text and "NOT DEPLOYABLE" in text
    report = json.loads(json.dumps(to_json(model, verdict)))
    assert report["graph_name"] == model.graph_name and report["verdict"]["ok"] is False
    assert [s["device"] for s in report["subgraphs"]] == devices(model)
    if model.compiled:
        assert "fingerprint 0x1010000" in text
        assert {s["dpu_fingerprint"] for s in report["subgraphs"] if s["device"] == "DPU"} <= {hex(FP_25), hex(FP_30)}
    else:
        assert "quantised, not compiled" in text and "fix_point 6" in text


def test_boards():
    assert set(BOARDS) >= {"kv260", "kr260", "zcu102", "zcu104"}
    assert all(BOARDS[b].expected_fingerprint() == FP_25 for b in ("kv260", "kr260", "zcu102", "zcu104"))
    assert BOARDS["kv260"].cores == 1 and BOARDS["zcu104"].cores == 2


def test_unknown_board_or_version_is_refused(models):
    with pytest.raises(ConfigError, match="unknown board 'ultra97'"):
        deployment_verdict(models[TF2_25.name], "ultra97")
    with pytest.raises(ConfigError, match="Vitis AI '1.4'"):
        deployment_verdict(models[TF2_25.name], "kv260", overlay_vitis_ai="1.4")


# ---------------------------------------------------------------------------------------------------------------
# Built xmodels: a deployable SuperPoint and its variants


def built(graph) -> xm.XModel:
    return parse_xmodel(graph.SerializeToString(), "built.xmodel")


@pytest.mark.parametrize("swap", [False, True])
def test_a_superpoint_xmodel_passes(swap):
    model = built(superpoint_graph(swap=swap))
    verdict = deployment_verdict(model, "kv260")
    assert verdict.ok, verdict.problems
    assert verdict.input.shape == (1, 480, 640, 1) and verdict.input.fix_point == 6
    assert verdict.semi.shape == (1, 60, 80, 65) and verdict.desc.shape == (1, 60, 80, 256)
    assert any("softmax" in n and "'ps'" in n for n in verdict.notes)
    assert "OK" in format_summary(model, verdict)


def test_superpoint_shape_problems():
    bad_size = deployment_verdict(built(superpoint_graph(h=484, w=640)))
    assert any("484x640" in p for p in bad_size.problems)
    two_semi = deployment_verdict(built(superpoint_graph(heads=(65, 65))))
    assert any("2 outputs with 65 channels" in p for p in two_semi.problems)
    extra = deployment_verdict(built(superpoint_graph(heads=(65, 256, 3))))
    assert any("beyond semi and desc" in p for p in extra.problems)
    foreign = deployment_verdict(built(superpoint_graph(fingerprint=0x100002022010103)))
    assert foreign.fingerprint_ok is False and any("0x100002022010103" in p for p in foreign.problems)


def test_a_dpu_subgraph_without_a_fingerprint_is_a_problem():
    g = superpoint_graph()
    del g.subg_root.subg_child[1].subg_attr["dpu_fingerprint"]
    verdict = deployment_verdict(built(g))
    assert verdict.fingerprint_ok is False and any("without a dpu_fingerprint" in p for p in verdict.problems)


# ---------------------------------------------------------------------------------------------------------------
# Files that are not (valid) xmodels


def _write(tmp_path, name, data: bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def test_non_xmodel_files_are_refused(tmp_path):
    other = descriptor_pb2.FileDescriptorProto(name="other.proto", package="other")
    other.message_type.add(name="Message").field.add(name="x", number=1, type=5, label=1)
    other.enum_type.add(name="Kind").value.add(name="A", number=0)
    rng = random.Random(7)
    files = {
        "empty.xmodel": b"",
        "image.xmodel": (DATA / "boat_gf" / "1.png").read_bytes(),
        "text.xmodel": b"This is a README, not an xmodel.\n" * 20,
        "random.xmodel": bytes(rng.randrange(256) for _ in range(4096)),
        "other_message.xmodel": other.SerializeToString(),
        "graph_without_ops.xmodel": GraphProto(graph_name="g").SerializeToString(),
    }
    for name, data in files.items():
        path = _write(tmp_path, name, data)
        with pytest.raises(XModelError) as info:
            read_xmodel(path)
        assert str(path) in str(info.value) and isinstance(info.value, SuperPointDpuError)
    for missing in (tmp_path / "missing.xmodel", tmp_path):
        with pytest.raises(XModelError, match=str(missing)):
            read_xmodel(missing)


def test_truncated_copy_is_refused_with_a_reason(tmp_path, raw):
    path = _write(tmp_path, "cut.xmodel", raw[TF2_25][:100_000])
    with pytest.raises(XModelError, match=r"cut\.xmodel is not a readable xmodel: its 100000 bytes"):
        read_xmodel(path)


def test_dangling_references_are_refused():
    g = superpoint_graph()
    g.op_node[2].args[0].arg_ops[0] = "nowhere"
    with pytest.raises(XModelError, match="'nowhere', which is not in the graph"):
        built(g)
    g = superpoint_graph()
    g.subg_root.subg_child[0].op_name.append("ghost")
    with pytest.raises(XModelError, match="lists op 'ghost'"):
        built(g)
    g = superpoint_graph()
    g.op_node.add().CopyFrom(g.op_node[0])
    with pytest.raises(XModelError, match="appears twice"):
        built(g)


def test_oversized_file_is_refused_without_reading_it(monkeypatch):
    monkeypatch.setattr(xm, "MAX_FILE_BYTES", 1000)
    with pytest.raises(XModelError, match="under 2 GiB"):
        read_xmodel(TF2_25)


@pytest.mark.parametrize(
    "depth, match",
    [(xm.MAX_SUBGRAPH_DEPTH + 5, "nested deeper than"), (300, "not a readable xmodel|nested deeper than")],
)
def test_deep_subgraph_nesting_is_refused(depth, match):
    g = superpoint_graph()
    node = g.subg_root.subg_child[1]
    for i in range(depth):
        node = node.subg_child.add(subgraph_name=f"level{i}")
    with pytest.raises(XModelError, match=match):
        built(g)


# ---------------------------------------------------------------------------------------------------------------
# Mutations of the real files: parse or XModelError, never anything else, each well under a second


def mutate(data: bytes, rng: random.Random) -> bytes:
    """A truncation, bit flips, an insertion or a deletion; positions favour the structured head and tail."""
    out = bytearray(data)
    region = rng.random()

    def pos() -> int:
        if region < 0.4:
            return rng.randrange(min(len(out), 4096))
        if region < 0.6:
            return len(out) - 1 - rng.randrange(min(len(out), 8192))
        return rng.randrange(len(out))

    kind = rng.randrange(4)
    if kind == 0:
        return bytes(out[: pos()])
    if kind == 1:
        for _ in range(rng.randint(1, 8)):
            out[pos()] ^= 1 << rng.randrange(8)
    elif kind == 2:
        at = pos()
        out[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
    else:
        at = pos()
        del out[at : at + rng.randint(1, 16)]
    return bytes(out)


def parse_or_refuse(data: bytes) -> bool:
    """True if it parsed (and the verdict and reports work on it), False on XModelError; other errors propagate."""
    try:
        model = parse_xmodel(data, "mutant.xmodel")
    except XModelError as exc:
        assert "mutant.xmodel" in str(exc)
        return False
    verdict = deployment_verdict(model, "kv260")
    format_summary(model, verdict)
    json.dumps(to_json(model, verdict))
    return True


def test_one_thousand_seeded_mutations(raw, record_property):
    rng = random.Random(20240613)
    originals = list(raw.values())
    parsed = refused = 0
    worst = 0.0
    for i in range(1000):
        data = mutate(originals[i % len(originals)], rng)
        start = time.perf_counter()
        if parse_or_refuse(data):
            parsed += 1
        else:
            refused += 1
        worst = max(worst, time.perf_counter() - start)
    record_property("parsed", parsed)
    record_property("refused", refused)
    record_property("max_seconds", worst)
    print(f"1000 mutations: {parsed} parsed, {refused} XModelError, max {worst * 1000:.1f} ms")
    assert parsed + refused == 1000 and refused > 0 and parsed > 0
    # a guard against a mutation that makes the parser hang (a length field read as a loop count), not a speed
    # claim: one parse takes milliseconds, and a loaded 2-core CI machine once took 1.2 s
    assert worst < 10.0


_POSITIONS = st.one_of(st.integers(0, 4095), st.integers(-8192, -1), st.floats(0, 1, exclude_max=True))


def _at(data: bytes, where) -> int:
    """A position in data from a head offset (>= 0), a tail offset (< 0) or a fraction of the length."""
    if isinstance(where, float):
        return int(where * len(data))
    return min(where, len(data) - 1) if where >= 0 else max(len(data) + where, 0)


@settings(max_examples=300, deadline=1000, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    index=st.integers(0, len(REAL) - 1),
    kind=st.sampled_from(["truncate", "flip", "insert", "delete"]),
    where=_POSITIONS,
    payload=st.binary(min_size=1, max_size=16),
    bit=st.integers(0, 7),
)
def test_hypothesis_mutations(raw, index, kind, where, payload, bit):
    data = bytearray(raw[REAL[index]])
    at = _at(data, where)
    if kind == "truncate":
        del data[at:]
    elif kind == "flip":
        data[at] ^= 1 << bit
    elif kind == "insert":
        data[at:at] = payload
    else:
        del data[at : at + len(payload)]
    parse_or_refuse(bytes(data))


_INT_FIELDS = ("data_type", "tensor_bit_width")


@settings(max_examples=200, deadline=1000)
@given(st.data())
def test_hypothesis_structural_edits(data):
    """Well-formed protobuf with odd contents (lost subgraphs, odd shapes and kinds): the verdict never crashes."""
    g = superpoint_graph(softmax=data.draw(st.booleans()))
    for _ in range(data.draw(st.integers(1, 4))):
        edit = data.draw(st.sampled_from(["dims", "int", "device", "drop_child", "fingerprint_kind", "drop_op"]))
        op = g.op_node[data.draw(st.integers(0, len(g.op_node) - 1))]
        if edit == "dims":
            del op.output_tensor.tensor_dim[:]
            op.output_tensor.tensor_dim.extend(data.draw(st.lists(st.integers(-(2**31), 2**31 - 1), max_size=5)))
        elif edit == "int":
            setattr(op.output_tensor, data.draw(st.sampled_from(_INT_FIELDS)), data.draw(st.integers(-9, 99)))
        elif edit == "device" and g.subg_root.subg_child:
            child = g.subg_root.subg_child[data.draw(st.integers(0, len(g.subg_root.subg_child) - 1))]
            child.subg_attr["device"].string_value = data.draw(st.sampled_from(["DPU", "CPU", "USER", "", "GPU"]))
        elif edit == "drop_child" and g.subg_root.subg_child:
            del g.subg_root.subg_child[data.draw(st.integers(0, len(g.subg_root.subg_child) - 1))]
        elif edit == "fingerprint_kind":
            for child in g.subg_root.subg_child:
                if "dpu_fingerprint" in child.subg_attr:
                    child.subg_attr["dpu_fingerprint"].string_value = "0x101000016010407"
        elif edit == "drop_op" and len(g.op_node) > 1:
            del g.op_node[data.draw(st.integers(0, len(g.op_node) - 1))]
    parse_or_refuse(g.SerializeToString())


# ---------------------------------------------------------------------------------------------------------------
# Board side: numpy, protobuf and the standard library only


def test_reader_imports_nothing_heavy():
    from conftest import heavy_imports

    assert (
        heavy_imports(
            ["superpoint_dpu.compile.xmodel", "superpoint_dpu.compile.inspect_xmodel"],
            ("cv2", "torch", "onnx", "onnxruntime", "tqdm", "matplotlib"),
        )
        == []
    )
