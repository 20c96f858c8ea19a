"""Bias correction of the PTQ model, and the stage table of where the INT8 model loses FP32's keypoints."""

import math

import numpy as np
import pytest

pytest.importorskip("onnx", reason="needs the host or dev extras")
import onnx
from conftest import BOAT, DATA, INT8_SIZE

from superpoint_dpu.core.contract import PostprocessConfig
from superpoint_dpu.core.fixed_point import SHIFT_CUT_RANGE, shift_bias_range
from superpoint_dpu.core.io import read_image
from superpoint_dpu.evaluation.stages import classify_lost, format_stages, kept_fraction, stage_report
from superpoint_dpu.quantize.bias_correction import _mean_outputs, correct_biases, correctable_convs
from superpoint_dpu.quantize.calibration import load_calibration_set
from superpoint_dpu.quantize.outliers import _fp32_name
from superpoint_dpu.quantize.ptq import PtqConfig, QuantizationError, check_dpu_quantization, quantize_superpoint
from superpoint_dpu.runtime.preprocess import fit_to_size, to_grey_float


@pytest.fixture(scope="module")
def corrected(tmp_path_factory, weights_path):
    out = tmp_path_factory.mktemp("int8_bc") / "sp_int8.onnx"
    return quantize_superpoint(
        [DATA / "tum_fr2_desk"],
        *INT8_SIZE,
        out,
        weights=weights_path,
        progress=False,
        config=PtqConfig(bias_correction=True),
    )


def _worst_shifts(fp32_path, model, images):
    convs = correctable_convs(model)
    ref = _mean_outputs(onnx.load(str(fp32_path)), [_fp32_name(c["output"]) for c in convs], images, False)
    got = _mean_outputs(model, [c["output"] for c in convs], images, True)
    return {c["conv"]: float(np.abs(got[c["output"]] - ref[_fp32_name(c["output"])]).max()) for c in convs}


def test_bias_correction_removes_the_mean_shift_within_the_dpu_limits(int8_model, corrected):
    assert sum("bias correction:" in r for r in corrected.rewrites) == 22  # every conv and per-channel affine
    assert not any("bias correction:" in r for r in int8_model.rewrites)  # off by default
    calib = load_calibration_set(DATA / "tum_fr2_desk", *INT8_SIZE, progress=False)
    plain = onnx.load(int8_model.model)
    report, corrected = corrected, onnx.load(corrected.model)
    before = _worst_shifts(int8_model.fp32_model, plain, calib.images)
    after = _worst_shifts(report.fp32_model, corrected, calib.images)
    # the shifts grow along the network without it (measured at 120x160: semi 0.4, convPa 1.9)
    assert before["/convPb/Conv"] > 0.1 and after["/convPb/Conv"] < 0.5 * before["/convPb/Conv"]
    assert sum(after.values()) < 0.5 * sum(before.values())
    tensors = check_dpu_quantization(corrected)
    fps = {t.name: t.fix_point for t in tensors}
    for c in correctable_convs(corrected):  # every bias within the DPU's shifts, on its int8 grid
        fp_b = next(t.fix_point for t in tensors if t.consumer == c["conv"] and t.kind == "bias")
        cut = c["fp_w"] + c["fp_in"] - c["fp_out"]
        assert SHIFT_CUT_RANGE[0] <= cut <= SHIFT_CUT_RANGE[1]
        low, high = shift_bias_range(cut)
        assert low <= c["fp_w"] + c["fp_in"] - fp_b <= high, (c["conv"], fps)
    # only biases changed: weights and activation fix points are the uncorrected model's
    plain_w = {t.name: t.fix_point for t in check_dpu_quantization(plain) if t.kind != "bias"}
    assert plain_w == {t.name: t.fix_point for t in check_dpu_quantization(corrected) if t.kind != "bias"}


def test_bias_correction_is_idempotent_on_its_own_images(corrected):
    calib = load_calibration_set(DATA / "tum_fr2_desk", *INT8_SIZE, progress=False)
    model = onnx.load(corrected.model)
    lines = correct_biases(onnx.load(corrected.fp32_model), model, calib.images)
    shifts = [float(line.split("up to ")[1].split(" ")[0]) for line in lines]
    assert len(lines) == 22 and max(shifts) < 0.2  # what is left: bias rounding and the later convs' own noise


def _images(n=2):
    return [to_grey_float(fit_to_size(read_image(BOAT / f"{k}.png"), *INT8_SIZE)[0]) for k in range(1, n + 1)]


def test_kept_fraction_and_lost_point_classes():
    ref = np.array([[10, 10], [20, 20], [30, 30]], np.float32)
    assert kept_fraction(ref, ref + 0.5) == 1.0 and kept_fraction(ref, ref[:1]) == pytest.approx(1 / 3)
    assert kept_fraction(np.zeros((0, 2)), ref) == 1.0 and kept_fraction(ref, np.zeros((0, 2))) == 0.0
    config = PostprocessConfig(threshold=0.1, nms_radius=4, border=4)
    heat32 = np.zeros((48, 48), np.float32)
    heat8 = np.zeros((48, 48), np.float32)
    points = np.array([[10, 10], [30, 10], [10, 30], [30, 30]], np.float32)
    heat32[points[:, 1].astype(int), points[:, 0].astype(int)] = 0.5
    heat8[10, 10] = 0.5  # kept
    heat8[10, 30] = 0.05  # below the threshold
    heat8[31, 10], heat8[33, 11] = 0.2, 0.3  # above it, but a stronger neighbour 2 px away wins the NMS
    heat8[30, 30] = 0.4  # survives NMS, but the INT8 run cut it (top-k): not among its points
    int8_points = np.array([[10, 10], [11, 33]], np.float32)
    c = classify_lost(points, heat32, int8_points, heat8, config)
    assert c["lost"].tolist() == [False, True, True, True]
    assert c["kind"][1:].tolist() == [0, 1, 2] and c["score"].tolist() == [0.5] * 4


def test_stage_table_on_the_shipped_pair(int8_model):
    model = onnx.load(int8_model.model)
    report = stage_report(
        int8_model.fp32_model,
        int8_model.model,
        check_dpu_quantization(model),
        _images(),
        per_tensor_images=1,
        progress=False,
    )
    rows = {r.stage: r for r in report.rows}
    assert list(rows) == [
        "input",
        "semi output",
        "weights and biases",
        "activations",
        "weights + activations",
        "INT8 model",
    ]
    for r in rows.values():
        assert 0.0 <= r.keypoints_kept_p10 <= r.keypoints_kept <= 1.0 and r.fp32_keypoints > 20
        low, high = r.keypoints_kept_interval  # bootstrap over the 2 images
        assert 0.0 <= low <= r.keypoints_kept <= high <= 1.0
    # one grid alone costs less than all of them
    assert rows["input"].keypoints_kept > rows["INT8 model"].keypoints_kept
    assert rows["semi output"].keypoints_kept > rows["INT8 model"].keypoints_kept
    s = report.lost
    assert s["lost"] == s["below_threshold"] + s["suppressed_by_nms"] + s["cut_by_top_k_or_border"]
    assert s["fp32_points"] == pytest.approx(2 * rows["INT8 model"].fp32_keypoints)
    kept = 1 - s["lost"] / s["fp32_points"]  # pooled over points, the row is a mean over images
    assert abs(kept - rows["INT8 model"].keypoints_kept) < 0.1
    assert sum(b["points"] for b in report.by_score) == s["fp32_points"]
    assert sum(b["lost"] for b in report.by_score) == s["lost"]
    assert len(report.per_tensor) == len({t.name for t in check_dpu_quantization(model)}) - 2  # not semi/desc
    assert report.per_tensor[0]["keypoints_kept"] <= report.per_tensor[-1]["keypoints_kept"]
    text = format_stages(report)
    assert "weights and biases" in text and "suppressed by NMS" in text and "lose the most" in text
    assert math.isfinite(report.to_dict()["rows"][0]["keypoints_kept"])


def test_fidelity_cli_prints_and_writes_the_stage_table(int8_model, tmp_path, capsys):
    import json
    import shutil

    from superpoint_dpu.cli import main

    images = tmp_path / "refs"
    images.mkdir()
    shutil.copy(BOAT / "1.png", images / "1.png")
    out = tmp_path / "fid.json"
    assert (
        main(
            [
                "fidelity",
                "--fp32",
                int8_model.fp32_model,
                "--int8",
                int8_model.model,
                "--images",
                str(images),
                "--sensitivity-images",
                "0",
                "--stages",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "where the keypoints go (1 images" in text and "INT8 model" in text
    saved = json.loads(out.read_text())
    assert [r["stage"] for r in saved["stages"]["rows"]][-1] == "INT8 model" and saved["stages"]["per_tensor"] == []
    assert saved["stages"]["rows"][-1]["keypoints_kept"] == pytest.approx(saved["keypoints"]["fp32_within_1px"])
    # the same agreement for the ps-int8 placement, against the two pipelines run here
    from superpoint_dpu.evaluation.stages import nearest_distances
    from superpoint_dpu.runtime.backends import OnnxBackend
    from superpoint_dpu.runtime.emulation import EmulationBackend
    from superpoint_dpu.runtime.pipeline import SuperPoint

    fp32 = OnnxBackend(int8_model.fp32_model)
    emulation = EmulationBackend(int8_model.model)
    image = fit_to_size(read_image(BOAT / "1.png"), *emulation.fixed_size)[0]
    k32 = SuperPoint(fp32, max_keypoints=1000).detect(image).keypoints
    k8 = SuperPoint(emulation, max_keypoints=1000, softmax="ps-int8").detect(image).keypoints
    ps_int8 = saved["keypoints_by_placement"]["ps-int8"]
    assert ps_int8["fp32_within_1px"] == pytest.approx(np.mean(nearest_distances(k32, k8) <= 1))
    assert ps_int8["int8_within_3px"] == pytest.approx(np.mean(nearest_distances(k8, k32) <= 3))
    assert "keypoints (ps-int8): INT8 within 1/3 px" in text


def _with_codes_negated(int8_model, path, name="convs.conv1a.weight"):
    """The PTQ model with one weight's int8 codes negated: far from FP32's rounding, as training could move it."""
    from onnx import numpy_helper

    model = onnx.load(int8_model.model)
    init = next(t for t in model.graph.initializer if t.name == name + "_quantized")
    codes = -numpy_helper.to_array(init).astype(np.int16)
    init.CopyFrom(numpy_helper.from_array(np.clip(codes, -128, 127).astype(np.int8), init.name))
    onnx.save(model, str(path))
    return model


def test_int8_constants_are_the_models_own_dequantised_values(int8_model, tmp_path):
    from onnx import numpy_helper

    from superpoint_dpu.quantize.sensitivity import constants_moved, int8_constants, with_quantized

    model = onnx.load(int8_model.model)
    tensors = check_dpu_quantization(model)
    constants = int8_constants(model)
    inits = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    for t in (t for t in tensors if t.kind != "activation"):
        assert np.array_equal(constants[t.name], inits[t.name + "_quantized"].astype(np.float32) * 2.0**-t.fix_point)
    fp32 = onnx.load(int8_model.fp32_model)
    assert constants_moved(fp32, constants, tensors) == []  # plain PTQ: FP32's values on the grid
    moved = _with_codes_negated(int8_model, tmp_path / "moved.onnx")
    assert constants_moved(fp32, int8_constants(moved), tensors) == ["convs.conv1a.weight"]
    one = [t for t in tensors if t.name == "convs.conv1a.weight"]
    with pytest.raises(QuantizationError, match="pass the FP32 model the INT8 model was made from"):
        with_quantized(fp32, one, {"convs.conv1a.weight": np.zeros((3, 3), np.float32)})  # another network's


def test_int8_constants_round_float_weights_behind_a_quantizer_half_to_even():
    from onnx import TensorProto, helper, numpy_helper

    from superpoint_dpu.quantize.sensitivity import int8_constants

    w = np.array([0.3, 0.375, 0.625, -0.625, 40.0], np.float32)  # codes 1.2, 1.5, 2.5, -2.5, 160 at fix point 2
    nodes = [
        helper.make_node("QuantizeLinear", ["w", "s", "z"], ["wq"]),
        helper.make_node("DequantizeLinear", ["wq", "s", "z"], ["wd"]),
        helper.make_node("Add", ["x", "wd"], ["y"]),
    ]
    inits = [
        numpy_helper.from_array(w, "w"),
        numpy_helper.from_array(np.array(0.25, np.float32), "s"),
        numpy_helper.from_array(np.array(0, np.int8), "z"),
    ]
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [5])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [5])],
        inits,
    )
    constants = int8_constants(helper.make_model(graph))
    assert list(constants) == ["w"]
    assert constants["w"].tolist() == [0.25, 0.5, 0.5, -0.5, 31.75]  # ties to even, 160 clipped to 127
    assert constants["w"].dtype == np.float32


def test_the_weight_stage_and_sensitivity_rows_use_the_int8_models_own_values(int8_model, tmp_path):
    from superpoint_dpu.quantize.sensitivity import int8_constants, sensitivity_table

    path = tmp_path / "moved.onnx"
    moved = _with_codes_negated(int8_model, path)
    tensors = check_dpu_quantization(moved)
    images = _images()
    plain = {
        r.stage: r for r in stage_report(int8_model.fp32_model, int8_model.model, tensors, images, progress=False).rows
    }
    report = stage_report(int8_model.fp32_model, path, tensors, images, progress=False)
    rows = {r.stage: r for r in report.rows}
    # negated first-layer weights wreck the INT8 model, and the weights stage now shows it too
    assert plain["weights and biases"].keypoints_kept > 0.6 and plain["INT8 model"].keypoints_kept > 0.5
    assert rows["INT8 model"].keypoints_kept < 0.3 and rows["weights and biases"].keypoints_kept < 0.3
    assert rows["activations"].keypoints_kept == plain["activations"].keypoints_kept  # FP32's weights there
    assert report.constants_moved == ["convs.conv1a.weight"]
    assert "more than one grid step from FP32's" in format_stages(report)
    one = [t for t in tensors if t.name == "convs.conv1a.weight"]
    own = sensitivity_table(int8_model.fp32_model, one, np.stack(images), False, int8_constants(moved))
    rounded = sensitivity_table(int8_model.fp32_model, one, np.stack(images), False)
    assert own[0].desc_cosine < 0.5 < rounded[0].desc_cosine
