"""eval accumulators: conv accumulators recomputed exactly, 2^24 crossings flagged, float-path codes compared."""

import numpy as np
import pytest
from conftest import DATA, requires

pytest.importorskip("onnx", reason="needs the host extras")
import onnx  # noqa: E402
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from superpoint_dpu.cli import main  # noqa: E402


def _qdq_conv(path, channels: int, fp_x: int, fp_w: int, fp_y: int):
    """image [1, C, 8, 8] -> Q/DQ -> Conv 3x3 (weights all 127 at 2**-fp_w, bias 0) -> Q/DQ: a DPU-style QDQ layer."""
    inits = [
        numpy_helper.from_array(np.array(2.0**-fp_x, np.float32), "sx"),
        numpy_helper.from_array(np.array(2.0**-fp_w, np.float32), "sw"),
        numpy_helper.from_array(np.array(2.0**-fp_y, np.float32), "sy"),
        numpy_helper.from_array(np.array(0, np.int8), "z"),
        numpy_helper.from_array(np.full((1, channels, 3, 3), 127, np.int8), "wq"),
        numpy_helper.from_array(np.zeros(1, np.int8), "bq"),
    ]
    nodes = [
        helper.make_node("QuantizeLinear", ["image", "sx", "z"], ["xq"]),
        helper.make_node("DequantizeLinear", ["xq", "sx", "z"], ["x"]),
        helper.make_node("DequantizeLinear", ["wq", "sw", "z"], ["w"]),
        helper.make_node("DequantizeLinear", ["bq", "sw", "z"], ["b"]),
        helper.make_node("Conv", ["x", "w", "b"], ["y"], pads=[1, 1, 1, 1], kernel_shape=[3, 3], name="big"),
        helper.make_node("QuantizeLinear", ["y", "sy", "z"], ["yq"]),
        helper.make_node("DequantizeLinear", ["yq", "sy", "z"], ["out"]),
    ]
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, channels, 8, 8])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)],
        inits,
    )
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]), str(path))


@requires("torch", "onnxruntime")
def test_an_accumulator_past_2_24_is_found_exactly(tmp_path):
    from superpoint_dpu.evaluation import accumulators as acc

    path = tmp_path / "big.onnx"
    _qdq_conv(path, channels=128, fp_x=0, fp_w=0, fp_y=-18)  # 128 * 9 products of 127 * 127 at an interior pixel
    image = np.full((1, 128, 8, 8), 127.0, np.float32)
    rows = acc.accumulator_report(path, [image])
    (row,) = rows
    assert row.max_accumulator == 128 * 9 * 127 * 127 == 18_580_608 > acc.LIMIT
    assert row.fraction_at_or_above_2_24 == pytest.approx(36 / 64)  # the 6x6 interior: 9 taps each


@requires("torch", "onnxruntime", "quark")
def test_the_real_int8_model_stays_below_2_24_and_the_float_path_is_exact_there(int8_model, capsys):
    assert main(["eval", "accumulators", "--int8", str(int8_model.model), "--images", str(DATA / "tum_fr2_desk")]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("/")]
    assert len(rows) == 22 and all(" 0.0000% " in r and r.split()[-3] == "0" for r in rows), out
    assert "convs with an accumulator at or above 2^24: 0 of 22" in out
    assert "integer emulation against the float path: 0 of " in out and " 0 of " in out.split("semi and")[1], out
