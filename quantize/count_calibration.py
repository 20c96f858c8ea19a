"""Point-count calibration of an INT8 model: its detector bias moved by whole codes until it finds FP32's points.

A QAT INT8 model can follow FP32's heatmap closely and still sit a little below it near the detection
threshold, so it finds a few per cent fewer points, and FP32 points it misses count against it in the
keypoints-kept measure (docs/HELD_OUT.md, "The indoor validation"); another can sit above it and find more,
less precise ones (a soup of seeds found 4.6 % more: docs/HELD_OUT.md, "A soup of three seeds"). Adding the same
number of bias codes to the 64 pixel classes of the detector head's last conv (not the dustbin), or taking it away,
moves every pixel's probability against the dustbin by the same factor, which moves points across the threshold
without reordering the pixels of a cell. Only int8 bias codes change, never a fix point, so the model is still
exactly what the DPU computes. The number of codes is chosen on images the model was trained or calibrated on,
never on the pairs it is evaluated on.
"""

from dataclasses import dataclass
from typing import Callable, Dict, Sequence

import numpy as np

from ..core.contract import CELL
from .bias_correction import correctable_convs
from .ptq import QuantizationError

PIXEL_CLASSES = CELL * CELL  # the detector head's 65 outputs: 64 pixels of a cell, then the dustbin


@dataclass
class CountCalibration:
    """The codes added (negative: taken away) and the mean point count each tried number of codes gave."""

    codes: int
    points: Dict[int, float]
    fp32_points: float


def detector_bias(model) -> str:
    """The name of the int8 bias codes of the conv that outputs the 65 detector logits."""
    from onnx import numpy_helper

    inits = {t.name: t for t in model.graph.initializer}
    found = [
        c["bias"] for c in correctable_convs(model) if numpy_helper.to_array(inits[c["bias"]]).size == PIXEL_CLASSES + 1
    ]
    if len(found) != 1:
        raise QuantizationError(
            f"expected one quantised conv with {PIXEL_CLASSES + 1} biases (the detector head), found {len(found)}"
        )
    return found[0]


def shift_detector_bias(model, codes: int):
    """A copy of the INT8 QDQ ``model`` (onnx.ModelProto) with ``codes`` added to its 64 pixel-class bias codes."""
    from onnx import numpy_helper

    out = type(model)()
    out.CopyFrom(model)
    name = detector_bias(out)
    tensor = next(t for t in out.graph.initializer if t.name == name)
    values = numpy_helper.to_array(tensor).astype(np.int32)
    values[:PIXEL_CLASSES] += int(codes)
    if values.min() < -128 or values.max() > 127:
        raise QuantizationError(
            f"adding {codes} codes to the detector bias leaves the int8 range ({values.min()}..{values.max()}); "
            "the model is too far from FP32's point count for this calibration"
        )
    tensor.CopyFrom(numpy_helper.from_array(values.astype(np.int8), name))
    return out


def calibrate_point_count(
    model, count: Callable[[object], float], fp32_points: float, max_codes: int = 8
) -> CountCalibration:
    """The smallest number of codes in -``max_codes``..``max_codes`` for which ``count(shifted model)`` (a mean point
    count on the calibration images, which grows with the codes) reaches ``fp32_points``: up from 0 while the model
    finds fewer points than FP32, down from 0 while it finds as many or more. QuantizationError if no number in
    the range reaches the count; a model that finds more points than FP32 even at -``max_codes`` gets that.
    """
    points = {0: float(count(model))}
    step = 1 if points[0] < fp32_points else -1
    codes = 0
    while abs(codes) < max_codes:
        nxt = codes + step
        points[nxt] = float(count(shift_detector_bias(model, nxt)))
        if step > 0 and points[nxt] >= fp32_points:
            return CountCalibration(nxt, points, float(fp32_points))
        if step < 0 and points[nxt] < fp32_points:
            return CountCalibration(codes, points, float(fp32_points))
        codes = nxt
    if step > 0:
        raise QuantizationError(
            f"{max_codes} codes on the detector bias still find {points[codes]:.1f} points against FP32's "
            f"{fp32_points:.1f}"
        )
    return CountCalibration(codes, points, float(fp32_points))


def mean_points(detect: Callable[[np.ndarray], int], images: Sequence[np.ndarray]) -> float:
    """The mean number of points ``detect`` finds on ``images``."""
    return float(np.mean([detect(image) for image in images]))


def calibrate_model_file(int8_model, images: Sequence[np.ndarray], weights=None, max_codes: int = 8):
    """``calibrate_point_count`` of the INT8 QDQ model file ``int8_model`` on ``images`` (grey [0, 1] arrays at
    its size) against the FP32 network of ``weights`` (`ps`, no top-k). The caller exports the chosen codes
    (``qat_export.export_qat(..., detector_bias_codes=)``), so that the Vitis AI hand-off carries them too."""
    import tempfile
    from pathlib import Path

    import onnx

    from ..runtime.backends import make_backend
    from ..runtime.emulation import EmulationBackend
    from ..runtime.pipeline import SuperPoint

    def points(sp) -> float:
        return mean_points(lambda image: len(sp.detect(image).keypoints), images)

    fp32 = points(SuperPoint(make_backend("onnx", weights=weights), max_keypoints=None, descriptors=False))
    with tempfile.TemporaryDirectory() as tmp:

        def count(model) -> float:
            path = Path(tmp) / "shifted.onnx"
            onnx.save(model, str(path))
            return points(SuperPoint(EmulationBackend(path), max_keypoints=None, descriptors=False))

        source = onnx.load(str(int8_model))
        result = calibrate_point_count(source, count, fp32, max_codes)
    return result
