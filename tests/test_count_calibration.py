"""Point-count calibration: whole bias codes on the detector's 64 pixel classes, chosen by point count."""

import numpy as np
import pytest
from conftest import DATA, INT8_SIZE

from superpoint_dpu.quantize.ptq import QuantizationError

pytest.importorskip("onnx", reason="the INT8 model needs the host extras")


def _model(int8_model):
    import onnx

    return onnx.load(str(int8_model.model))


def _inits(model):
    from onnx import numpy_helper

    return {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}


def test_the_shift_adds_codes_to_the_64_pixel_classes_and_nothing_else(int8_model):
    from superpoint_dpu.quantize.count_calibration import detector_bias, shift_detector_bias

    model = _model(int8_model)
    name = detector_bias(model)
    before = _inits(model)
    after = _inits(shift_detector_bias(model, 3))
    assert before[name].dtype == after[name].dtype == np.int8 and before[name].shape == (65,)
    assert np.array_equal(after[name][:64].astype(int), before[name][:64].astype(int) + 3)
    assert after[name][64] == before[name][64]  # the dustbin keeps its bias
    assert all(np.array_equal(before[k], after[k]) for k in before if k != name)
    assert np.array_equal(_inits(model)[name], before[name])  # the source model is left as it was
    with pytest.raises(QuantizationError, match="int8 range"):
        shift_detector_bias(model, 300)


def test_the_shifted_model_raises_the_pixel_logits_on_the_dpu_grid_and_finds_more_points(int8_model, tmp_path):
    import onnx

    from superpoint_dpu.quantize.count_calibration import shift_detector_bias
    from superpoint_dpu.runtime.emulation import EmulationBackend
    from superpoint_dpu.runtime.pipeline import SuperPoint
    from superpoint_dpu.runtime.preprocess import preprocess, quantize_input

    path = tmp_path / "shifted.onnx"
    onnx.save(shift_detector_bias(_model(int8_model), 2), str(path))
    plain, shifted = EmulationBackend(int8_model.model), EmulationBackend(path)
    frames = sorted((DATA / "tum_fr2_desk").glob("*.png"))
    counts = []
    for frame in frames:
        image = preprocess(frame, INT8_SIZE).image
        x = quantize_input(image, plain.input.fix_point)
        a, b = plain.run(x)["semi"].astype(int), shifted.run(x)["semi"].astype(int)
        assert np.all(b[..., :64] >= a[..., :64]) and np.any(b[..., :64] > a[..., :64])
        assert np.array_equal(b[..., 64], a[..., 64])
        counts.append([len(SuperPoint(e, max_keypoints=None).detect(image).keypoints) for e in (plain, shifted)])
    counts = np.array(counts)
    assert np.all(counts[:, 1] >= counts[:, 0]) and counts[:, 1].sum() > counts[:, 0].sum()


def test_calibration_takes_the_fewest_codes_that_reach_fp32s_count_up_or_down(int8_model):
    from superpoint_dpu.quantize.count_calibration import calibrate_point_count, detector_bias

    model = _model(int8_model)
    name = detector_bias(model)
    base = int(_inits(model)[name][:64].astype(int).sum())

    def count(shifted):  # a stand-in count that grows by 10 points per code
        return 100.0 + (int(_inits(shifted)[name][:64].astype(int).sum()) - base) / 64 * 10

    result = calibrate_point_count(model, count, fp32_points=125.0)
    assert result.codes == 3 and result.points == {0: 100.0, 1: 110.0, 2: 120.0, 3: 130.0}
    assert result.fp32_points == 125.0
    assert calibrate_point_count(model, count, fp32_points=100.0).codes == 0
    # a model that finds more points than FP32: codes taken away while it still finds at least FP32's count
    lowered = calibrate_point_count(model, count, fp32_points=85.0)
    assert lowered.codes == -1 and lowered.points == {0: 100.0, -1: 90.0, -2: 80.0}
    assert calibrate_point_count(model, count, fp32_points=10.0, max_codes=2).codes == -2
    with pytest.raises(QuantizationError, match="2 codes on the detector bias still find 120.0 points"):
        calibrate_point_count(model, count, fp32_points=500.0, max_codes=2)
