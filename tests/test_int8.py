"""INT8: deployable form, amd-quark XINT8 PTQ, the DPU-contract emulation backend, placements, fidelity."""

import math

import numpy as np
import pytest

pytest.importorskip("onnx", reason="needs the host or dev extras")
pytest.importorskip("torch", reason="needs the host or dev extras")
import onnx
import torch
from conftest import BOAT, DATA, TUM
from onnx import numpy_helper

from superpoint_dpu.core.contract import PostprocessConfig
from superpoint_dpu.core.errors import BackendError, ModelError, SuperPointDpuError
from superpoint_dpu.core.io import read_image
from superpoint_dpu.models.deployable import deployable, max_relative_difference
from superpoint_dpu.models.superpoint import MagicLeapSuperPoint
from superpoint_dpu.quantize.calibration import CalibrationError, CalibrationReader, load_calibration_set
from superpoint_dpu.quantize.ptq import QuantizationError, check_dpu_quantization, quantize_superpoint
from superpoint_dpu.runtime.emulation import EmulationBackend, with_dpu_rounding
from superpoint_dpu.runtime.pipeline import SuperPoint
from superpoint_dpu.runtime.postprocess import postprocess
from superpoint_dpu.runtime.preprocess import fit_to_size, preprocess, quantize_input

H, W = 120, 160


def test_deployable_form_is_exact_on_real_images(torch_backend):
    net = torch_backend.network
    for path in TUM[:2]:
        image = torch.from_numpy(preprocess(path).image)[None, None]
        for eq in (False, True):
            diff = max_relative_difference(net, deployable(net, equalization=eq), image)
            assert max(diff.values()) < 1e-4, diff
    ml = MagicLeapSuperPoint().eval()
    image = torch.from_numpy(preprocess(TUM[0]).image[:64, :96].copy())[None, None]
    assert max(max_relative_difference(ml, deployable(ml), image).values()) < 1e-4


def test_quantisation_gives_power_of_two_scales_and_zero_points(int8_model):
    model = onnx.load(int8_model.model)
    inits = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    qdq = [n for n in model.graph.node if n.op_type in ("QuantizeLinear", "DequantizeLinear")]
    assert len(qdq) > 40
    for node in qdq:
        scale = float(inits[node.input[1]].reshape(()))
        assert math.frexp(scale)[0] == 0.5, (node.name, scale)
        zero = inits[node.input[2]]
        assert zero.dtype == np.int8 and not zero.any()
    kinds = {t.kind for t in int8_model.tensors}
    assert kinds == {"activation", "weight", "bias"}
    assert "kept as per-channel affines" in " ".join(int8_model.rewrites)


def test_check_rejects_non_power_of_two_scales(int8_model):
    model = onnx.load(int8_model.model)
    for init in model.graph.initializer:
        if init.name.endswith("_scale") and init.dims == []:
            init.CopyFrom(numpy_helper.from_array(np.array(0.3, np.float32), init.name))
            break
    with pytest.raises(QuantizationError, match="not a power of two"):
        check_dpu_quantization(model)


def test_emulation_backend_presents_the_dpu_contract(int8_model):
    backend = EmulationBackend(int8_model.model)
    assert backend.input.dtype == "int8" and backend.input.shape == (1, H, W, 1)
    assert backend.outputs["semi"].shape == (1, H // 8, W // 8, 65)
    assert backend.outputs["desc"].shape == (1, H // 8, W // 8, 256)
    assert set(backend.outputs) == {"semi", "desc"} and backend.softmax.fix_point_out == 7
    fps = {t.name: t.fix_point for t in int8_model.tensors}
    assert backend.input.fix_point == fps["image"]
    image, _ = fit_to_size(read_image(BOAT / "1.png"), H, W)
    out = backend.run(quantize_input(preprocess(image).image, backend.input.fix_point))
    assert set(out) == {"semi", "desc"}
    for role in ("semi", "desc"):
        assert out[role].dtype == np.int8 and out[role].shape == backend.outputs[role].shape
        assert out[role].flags.c_contiguous
    prob = backend.softmax(out["semi"])
    assert prob.dtype == np.int8 and prob.shape == out["semi"].shape
    with pytest.raises(BackendError, match="int8 NHWC"):
        backend.run(np.zeros((1, H, W, 1), np.float32))


def test_ps_int8_placement_is_on_the_2_to_minus_7_grid(int8_model):
    sp = SuperPoint(EmulationBackend(int8_model.model), softmax="ps-int8")
    image, _ = fit_to_size(read_image(BOAT / "1.png"), H, W)
    feats = sp.detect(image)
    assert len(feats) > 10
    codes = feats.scores * 128
    np.testing.assert_array_equal(codes, np.round(codes))
    assert feats.scores.max() <= 127 / 128


def test_sparse_equals_dense_on_emulated_int8_logits(int8_model):
    backend = EmulationBackend(int8_model.model)
    fps = {r: i.fix_point for r, i in backend.outputs.items()}
    for path in TUM + [BOAT / "1.png"]:
        image, _ = fit_to_size(read_image(path), H, W)
        out = backend.run(quantize_input(preprocess(image).image, backend.input.fix_point))
        dense = postprocess(out, fps, PostprocessConfig(softmax="ps", max_keypoints=None))
        sparse = postprocess(out, fps, PostprocessConfig(softmax="ps-sparse", max_keypoints=None))
        np.testing.assert_array_equal(dense.keypoints, sparse.keypoints)
        np.testing.assert_array_equal(dense.scores, sparse.scores)
        assert sparse.cells_evaluated < 1.0


def test_dpu_rounding_rewrite_changes_only_the_rounding(int8_model):
    import onnxruntime as ort

    model = onnx.load(int8_model.model)
    rewritten = with_dpu_rounding(model)
    # the same rewrite with ties-to-even rounding reproduces onnxruntime's QuantizeLinear exactly
    even = onnx.ModelProto()
    even.CopyFrom(rewritten)
    for node in even.graph.node:
        if node.op_type == "Floor":
            node.op_type = "Round"
        if node.op_type == "Add" and node.input[1].endswith("_half"):
            node.op_type = "Identity"
            del node.input[1]
    image, _ = fit_to_size(read_image(BOAT / "2.png"), H, W)
    x = {"image": (quantize_input(preprocess(image).image, 7).astype(np.float32) / 128).reshape(1, 1, H, W)}

    def run(m):
        return ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, x)

    for a, b in zip(run(even), run(model)):
        np.testing.assert_array_equal(a, b)
    # and with the DPU's half-up rounding the codes differ somewhere (ties do occur)
    assert any(np.any(a != b) for a, b in zip(run(rewritten), run(model)))


def test_calibration_reader_and_bad_folders(tmp_path):
    (tmp_path / "sub").mkdir()
    for i, path in enumerate(TUM[:3]):
        (tmp_path / "sub" / f"{i}.png").write_bytes(path.read_bytes())
    (tmp_path / "broken.png").write_text("not an image")
    calib = load_calibration_set(tmp_path, 64, 80, progress=False)
    assert len(calib) == 3 and len(calib.skipped) == 1 and "broken.png" in calib.skipped[0][0]
    reader = CalibrationReader(calib)
    batches = list(reader)
    assert len(batches) == 3 and batches[0]["image"].shape == (1, 1, 64, 80)
    assert reader.get_next() is None
    reader.rewind()
    assert reader.get_next() is not None
    again = load_calibration_set(tmp_path, 64, 80, num_images=2, seed=3, progress=False)
    assert again.paths == load_calibration_set(tmp_path, 64, 80, num_images=2, seed=3, progress=False).paths
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CalibrationError, match="no image files"):
        load_calibration_set(empty, 64, 80)
    only_bad = tmp_path / "bad"
    only_bad.mkdir()
    (only_bad / "x.jpg").write_text("nope")
    with pytest.raises(CalibrationError, match="could be read"):
        load_calibration_set(only_bad, 64, 80, progress=False)


def test_quantize_refuses_a_model_of_another_size(tmp_path, int8_model):
    with pytest.raises(QuantizationError, match="120x160"):
        quantize_superpoint(
            [DATA / "tum_fr2_desk"], 64, 80, tmp_path / "x.onnx", fp32_path=int8_model.fp32_model, progress=False
        )


def test_emulation_refuses_models_that_are_not_int8_superpoint(tmp_path, int8_model):
    with pytest.raises(ModelError, match="not quantised"):
        EmulationBackend(int8_model.fp32_model)
    path = tmp_path / "other.onnx"
    net = torch.nn.Conv2d(1, 3, 3)
    torch.onnx.export(net, torch.zeros(1, 1, 16, 16), str(path), dynamo=False)
    with pytest.raises(ModelError, match="SuperPoint raw-head"):
        EmulationBackend(path)


def test_int8_backend_by_name_needs_a_model():
    with pytest.raises(BackendError, match="--model"):
        SuperPoint("int8")


def test_fidelity_report_on_the_shipped_pair(int8_model):
    from superpoint_dpu.evaluation.fidelity import fidelity, format_report
    from superpoint_dpu.evaluation.hpatches import load_pairs

    report = fidelity(
        int8_model.fp32_model,
        int8_model.model,
        pairs=list(load_pairs(BOAT, (H, W))),
        sensitivity_images=1,
        progress=False,
        bars={"prec@3": 0.02, "H@3": 0.03},
    )
    assert set(report.pairs) == {"fp32", "int8 ps", "int8 ps-sparse", "int8 ps-int8", "int8 points", "int8 descriptors"}
    paired = {(d["b"], d["metric"]): d for d in report.paired}
    assert len(paired) == 15 and paired["int8 ps", "prec@3"]["sequences"] == 1
    # the swapped heads: each takes its keypoints from one model and its descriptors from the other
    row = report.pair_rows[0]
    assert row["int8 points"]["keypoints"] == row["int8 ps"]["keypoints"] != row["fp32"]["keypoints"]
    assert row["int8 descriptors"]["keypoints"] == row["fp32"]["keypoints"]
    assert paired["int8 ps", "H@3"]["verdict"] in ("within", "outside", "undecided")
    assert paired["int8 ps", "matches"]["bar"] is None
    assert report.pairs["int8 ps"] == report.pairs["int8 ps-sparse"]
    # INT8 keeps the matching precision of FP32 on the shipped pair (measured: 0.854 vs 0.796 at 120x160)
    for placement in ("int8 ps", "int8 ps-int8"):
        assert report.pairs[placement]["precision@3px"] >= report.pairs["fp32"]["precision@3px"] - 0.05
    assert -5 < report.tensors["semi"]["sqnr_db"] < 60
    assert report.sensitivity and {"tensor", "sqnr_semi_db", "desc_cosine"} <= set(report.sensitivity[0])
    text = format_report(report)
    assert "int8 ps-int8" in text and "most harmful" in text and "int8 ps vs fp32: prec@3" in text


def test_the_swapped_heads_sample_the_other_models_descriptors_at_these_points(int8_model):
    import cv2

    from superpoint_dpu.evaluation.fidelity import _features
    from superpoint_dpu.runtime.backends import OnnxBackend
    from superpoint_dpu.runtime.descriptors import sample_descriptors
    from superpoint_dpu.runtime.emulation import EmulationBackend
    from superpoint_dpu.runtime.pipeline import SuperPoint

    image = cv2.resize(cv2.imread(str(BOAT / "1.png"), cv2.IMREAD_GRAYSCALE), (W + 5, H + 3))  # cropped to H x W
    sp32, sp8 = SuperPoint(OnnxBackend(int8_model.fp32_model)), SuperPoint(EmulationBackend(int8_model.model))
    same = _features(sp8, sp8, image)  # one model as both: swapping changes nothing
    assert len(same["fp32"]) > 10
    for config in ("int8 points", "int8 descriptors"):
        assert np.array_equal(same[config].keypoints, same["fp32"].keypoints)
        assert np.allclose(same[config].descriptors, same["fp32"].descriptors, atol=1e-5)
    f = _features(sp32, sp8, image)
    run8, run32 = sp8.run_backend(image), sp32.run_backend(image)
    offset = np.array(run8.pre.offset, np.float32)
    assert np.any(offset > 0)
    expected = sample_descriptors(run8.outputs["desc"][0], f["fp32"].keypoints - offset)
    assert np.array_equal(f["int8 descriptors"].descriptors, expected)
    assert np.array_equal(f["int8 points"].keypoints, f["int8 ps"].keypoints)
    expected = sample_descriptors(run32.outputs["desc"][0], f["int8 ps"].keypoints - offset)
    assert np.array_equal(f["int8 points"].descriptors, expected)


def test_fidelity_noise_repeats_perturb_by_one_grey_level(int8_model):
    from superpoint_dpu.evaluation.fidelity import fidelity, format_report, noise_summary
    from superpoint_dpu.evaluation.hpatches import grey_level_noise, load_pairs

    pair = list(load_pairs(BOAT, (H, W)))[0]
    noisy = grey_level_noise(pair.image1, np.random.default_rng(0))
    step = noisy.astype(int) - pair.image1.astype(int)
    assert noisy.dtype == pair.image1.dtype and set(np.unique(step)) <= {-1, 0, 1} and np.mean(step != 0) > 0.5
    assert np.array_equal(noisy, grey_level_noise(pair.image1, np.random.default_rng(0)))  # seeded
    assert grey_level_noise(np.zeros((2, 2), np.uint8), np.random.default_rng(0)).min() == 0  # clipped
    report = fidelity(int8_model.fp32_model, int8_model.model, pairs=[pair], progress=False, noise_repeats=2)
    assert set(report.noise) == set(report.pairs)
    assert all(len(v) == 2 for m in report.noise.values() for v in m.values())
    summary = noise_summary(report)
    h = summary["int8 ps"]["homography@3px"]
    runs = [report.pairs["int8 ps"]["homography@3px"]] + report.noise["int8 ps"]["homography@3px"]
    assert h["runs"] == 3 and h["mean"] == pytest.approx(np.mean(runs)) and h["min"] <= h["mean"] <= h["max"]
    assert summary["fp32"]["precision@3px"]["vs_fp32"] == 0.0
    assert "noise floor" in format_report(report)
    with pytest.raises(SuperPointDpuError, match="noise repeats"):
        fidelity(int8_model.fp32_model, int8_model.model, pairs=[pair], progress=False, noise_repeats=-1)


def test_outlier_aware_fix_points_respect_the_dpu_shift_limits(int8_model, tmp_path):
    from superpoint_dpu.quantize.outliers import conv_shift_cuts, fix_points, interior_fix_points

    model = onnx.load(int8_model.model)
    cuts = conv_shift_cuts(model)
    assert len(cuts) == 22 and all(0 <= cut <= 16 for _, cut in cuts)
    calib = load_calibration_set(DATA / "tum_fr2_desk", H, W, progress=False)
    choices = interior_fix_points(int8_model.fp32_model, model, calib.images)
    assert {"desc_QuantizeLinear_Input", "semi_QuantizeLinear_Input"} <= set(choices)
    for tensor, (old, new, mse_old, mse_new) in choices.items():
        assert new >= old and mse_new <= mse_old
        assert fix_points(model)[tensor] == old  # choosing changes nothing by itself


def test_bench_on_int8_heads_is_exact_and_sparse(int8_model):
    from superpoint_dpu.evaluation.bench_postprocess import network_outputs, run_bench

    outputs, fix_points = network_outputs(TUM[0], H, W, int8_model=int8_model.model)
    assert outputs["semi"].dtype == np.int8 and fix_points["semi"] is not None
    result = run_bench(outputs, "tum", repeats=1, rounds=1, warmup=0, fix_points=fix_points)
    assert all(result.identical.values()) and result.tensors == "int8"
    assert 0 < result.cells_evaluated < 1


def test_the_input_rounding_is_the_quantizers_and_any_rule_agrees_on_pixels():
    """vai_q_pytorch's DPU quantizer rounds the network input half up, like every activation (torchquantizer.py@v2.5
    l. 130-136: method 2; method 3, std::round, is for parameters only; docs/TOOLCHAIN.md, "DPU numerics"). For
    the non-negative pixel values the two rules give the same codes, so quantize_input is right either way."""
    from superpoint_dpu.core.fixed_point import float2fix

    pixels = (np.arange(256, dtype=np.float32) / 255.0).reshape(16, 16)
    for fp in range(-2, 9):
        half_up = quantize_input(pixels, fp)[0, ..., 0]
        assert np.array_equal(half_up, float2fix(pixels, fp, 8, "STD_ROUND"))
        assert np.array_equal(half_up, np.clip(np.floor(pixels * np.float32(2.0**fp) + 0.5), -128, 127))


def test_fidelity_runs_each_sequence_reference_once_and_gives_each_pair_its_own_row(int8_model, tmp_path, monkeypatch):
    import shutil

    import cv2

    from superpoint_dpu.evaluation.fidelity import fidelity
    from superpoint_dpu.evaluation.hpatches import load_pairs

    seq = tmp_path / "pairs" / "boat"
    seq.mkdir(parents=True)
    shutil.copy(BOAT / "1.png", seq / "1.png")
    view = cv2.imread(str(BOAT / "2.png"), cv2.IMREAD_GRAYSCALE)
    for k, gain in ((2, 1.0), (3, 0.8), (4, 0.6)):  # three views: the same geometry, other brightness
        cv2.imwrite(str(seq / f"{k}.png"), np.clip(view * gain, 0, 255).astype(np.uint8))
        shutil.copy(BOAT / "H_1_2", seq / f"H_1_{k}")
    pairs = list(load_pairs(seq.parent, (H, W)))
    assert len(pairs) == 3
    runs = []
    original = EmulationBackend.run
    monkeypatch.setattr(EmulationBackend, "run", lambda self, x: runs.append(1) or original(self, x))
    report = fidelity(int8_model.fp32_model, int8_model.model, pairs=pairs, progress=False)
    assert len(runs) == 4  # the reference once, each view once
    assert report.images == 6 and len(report.pair_rows) == 3  # every pair's two images still count
    for pair, row in zip(pairs, report.pair_rows):  # each row as if its pair were scored alone
        alone = fidelity(int8_model.fp32_model, int8_model.model, pairs=[pair], progress=False).pair_rows[0]
        assert row == alone


def test_a_stale_quark_build_lock_is_an_error_naming_the_file(tmp_path, monkeypatch):
    import os
    import sys
    import time

    from superpoint_dpu.quantize.ptq import STALE_BUILD_LOCK_S, PtqConfig, _quark_config, check_quark_build_lock

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    check_quark_build_lock()  # no build folder yet
    lock = tmp_path / "quark_custom_ops_stable_abi" / "lock"
    lock.parent.mkdir()
    lock.touch()
    check_quark_build_lock()  # a build under way: torch's own wait is right
    old = time.time() - STALE_BUILD_LOCK_S - 60
    os.utime(lock, (old, old))
    with pytest.raises(QuantizationError, match="quark_custom_ops_stable_abi/lock is 11 min old.*delete that file"):
        check_quark_build_lock()
    monkeypatch.delitem(sys.modules, "quark.onnx", raising=False)
    with pytest.raises(QuantizationError, match="killed while amd-quark built its kernels"):
        _quark_config(PtqConfig(), 4)  # before amd-quark is imported, not after a hang


def test_the_outputs_sqnr_as_read_ignores_what_the_post_processing_ignores():
    """A cell's logits shifted alike and a cell's descriptor scaled change nothing downstream: their raw SQNR says
    otherwise, the as-read one does not; an FP32 value beyond the int8 range is counted in its cell."""
    from types import SimpleNamespace

    from superpoint_dpu.evaluation.fidelity import _format_tensor, _tensor_errors, _tensor_summary

    rng = np.random.default_rng(0)
    fix = {"semi": 3, "desc": 7}
    int8 = SimpleNamespace(outputs={r: SimpleNamespace(fix_point=f) for r, f in fix.items()})
    semi = np.round(rng.normal(0, 2, (1, 6, 8, 65)) * 8) / 8
    desc = np.round(rng.uniform(-0.3, 0.3, (1, 6, 8, 256)) * 128) / 128
    shifted = semi + rng.integers(-3, 4, (1, 6, 8, 1))  # whole logits, still on the 2^-3 grid
    scaled = desc * 2.0  # on the grid, within range
    codes = {"semi": shifted * 8, "desc": scaled * 128}
    desc_ref = desc.copy()
    desc_ref[0, 0, 0, 5] = 3.0  # beyond the 2^-7 grid's [-1, 127/128] in one cell of 48
    errors = _tensor_errors({"semi": semi, "desc": desc_ref}, codes, int8)
    for role in ("semi", "desc"):
        raw, _, as_read, _ = errors[role]
        assert raw < 10 and as_read > raw + 10
    assert errors["semi"][2] > 100 and errors["semi"][3] == 0.0  # equal up to the float32 softmax's rounding
    assert errors["desc"][3] == pytest.approx(1 / 48)
    summary = _tensor_summary([errors], int8)
    line = _format_tensor("desc", summary["desc"])
    assert "as matching reads it" in line and "2.08 % of the cells" in line
    old = {k: summary["semi"][k] for k in ("sqnr_db", "sqnr_db_min", "max_error_steps", "fix_point")}
    assert _format_tensor("semi", old) == "semi: SQNR %.1f dB (min %.1f); max error %.0f steps of 2^-3" % (
        old["sqnr_db"],
        old["sqnr_db_min"],
        old["max_error_steps"],
    )
