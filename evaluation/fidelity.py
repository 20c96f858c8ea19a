"""How faithful the INT8 model is to FP32: tensors, keypoints, descriptors, matching, per layer.

* per output tensor: SQNR (dB) and the max error in quantisation steps of the INT8 output; the SQNR again as the
  post-processing reads the output (``semi`` as the softmax's heatmap, ``desc`` normalised per cell; a QAT model is
  free to shift a cell's logits or scale its descriptor), and the share of cells where FP32's values leave the output
  grid's range (in ``desc`` mostly single large values; its right-hand corner cells, whose outliers alone decide
  its raw SQNR, among them);
* keypoints: fraction of INT8 keypoints within 1 / 3 px of an FP32 keypoint, and the reverse;
* descriptors: cosine between FP32 and INT8 descriptors sampled at the FP32 keypoints;
* homography pairs: matches, matching precision @1/@3 px and homography correctness @3 px
  (corner error, EVALUATION.md) for FP32 and INT8 with each softmax placement, and for the two heads swapped
  (``SWAPPED``): INT8's `ps` points with FP32's descriptors there, and FP32's points with INT8's descriptors there.
  Against FP32 each says what one head's quantisation costs the matching and the pose, the other head in float;
* a per-tensor sensitivity table (quantise one tensor at a time, the rest in float);
* each INT8 placement against FP32 on the same pairs: the difference of prec@3, H@3 and the matches with
  its 95 % interval from a paired bootstrap over sequences, and with ``bars`` a verdict (evaluation/paired.py).
  This interval says how much the result would move on another set of pairs like these;
* optionally the noise floor of the pair metrics: the pairs again, ``noise_repeats`` times, with
  every pixel moved by -1, 0 or +1 grey level (seeded). On a few pairs one pair decides H@3, and
  a change that small moves it for FP32 itself; the repeats say how far apart FP32 and INT8 are
  beyond that (``noise_summary``). This measures the measurement's own jitter on these very pairs,
  not the variation between pair sets, and so understates what another set of pairs would show.
"""

import hashlib
from collections import OrderedDict
from dataclasses import asdict, dataclass, field, replace
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from tqdm import tqdm

from ..core.contract import DEFAULT_THRESHOLD, PLACEMENTS
from ..core.errors import ModelError, SuperPointDpuError
from ..core.tensors import dequantize
from ..quantize.sensitivity import sqnr_db
from ..runtime.backends import OnnxBackend
from ..runtime.descriptors import sample_descriptors
from ..runtime.emulation import EmulationBackend
from ..runtime.pipeline import BackendRun, Features, SuperPoint
from ..runtime.preprocess import float_input, preprocess, quantize_input
from ..runtime.softmax import cell_probabilities
from .detector_metrics import matching_metrics
from .hpatches import grey_level_noise
from .paired import PairedDifference, compare, format_differences, mean_interval
from .stages import format_stages, nearest_distances


@dataclass
class FidelityReport:
    fp32_model: str
    int8_model: str
    rounding: str
    size: List[int]
    images: int
    tensors: Dict[str, Dict[str, float]]
    keypoints: Dict[str, float]
    descriptor_cosine: Dict[str, float]
    pairs: Dict[str, Dict[str, float]] = field(default_factory=dict)
    pair_rows: List[Dict] = field(default_factory=list)
    cells_evaluated: float = float("nan")
    sensitivity: List[Dict] = field(default_factory=list)
    constants_moved: List[str] = field(default_factory=list)  # the sensitivity rows' weights off FP32's grid values
    noise: Dict[str, Dict[str, List[float]]] = field(default_factory=dict)  # config -> metric -> per repeat
    paired: List[Dict] = field(default_factory=list)  # each INT8 placement against FP32, evaluation/paired.py
    stages: Dict = field(default_factory=dict)  # where the keypoints go, evaluation/stages.py
    keypoints_by_placement: Dict[str, Dict] = field(default_factory=dict)  # keypoints' rows for ps-int8

    def to_dict(self) -> Dict:
        return asdict(self)


def _as_read(role: str, values: np.ndarray) -> np.ndarray:
    """An output as the post-processing reads it: ``semi`` as the heatmap (the pipeline's softmax of each cell, its 64
    pixel classes), ``desc`` (NHWC) L2-normalised per cell. Neither sees a shift of a cell's logits or the length of its
    descriptor, which a QAT model is free to change, nor a clipped dustbin logit of a flat cell."""
    if role == "semi":
        return cell_probabilities(values.reshape(-1, values.shape[-1]), None, DEFAULT_THRESHOLD, sparse=False)[1]
    values = values.astype(np.float64)
    return values / np.maximum(np.linalg.norm(values, axis=-1, keepdims=True), 1e-30)


def _tensor_errors(fp32_outputs, int8_outputs, int8: EmulationBackend) -> Dict[str, Tuple[float, ...]]:
    """Per output, of one image's INT8 output against FP32's: (SQNR in dB, max error in quantisation steps, SQNR as
    the post-processing reads them (``_as_read``), the share of cells where FP32 leaves the output grid's range)."""
    errors = {}
    for role in ("semi", "desc"):
        fp = int8.outputs[role].fix_point
        ref, got = fp32_outputs[role], int8_outputs[role]
        steps = ref * 2.0**fp
        errors[role] = (
            sqnr_db(ref, dequantize(got, fp)),
            float(np.abs(steps - got).max()),
            sqnr_db(_as_read(role, ref), _as_read(role, dequantize(got, fp))),
            float(np.mean(((steps < -128.5) | (steps > 127.5)).any(-1))),
        )
    return errors


def _tensor_summary(errors: Sequence[Dict[str, Tuple[float, ...]]], int8: EmulationBackend) -> Dict:
    """The mean and lowest SQNR (raw and as read), the largest error and the mean share of cells out of range of
    each output over the images."""
    return {
        role: {
            "sqnr_db": float(np.mean([e[role][0] for e in errors])),
            "sqnr_db_min": float(np.min([e[role][0] for e in errors])),
            "max_error_steps": float(np.max([e[role][1] for e in errors])),
            "sqnr_as_read_db": float(np.mean([e[role][2] for e in errors])),
            "sqnr_as_read_db_min": float(np.min([e[role][2] for e in errors])),
            "cells_out_of_range": float(np.mean([e[role][3] for e in errors])),
            "fix_point": int8.outputs[role].fix_point,
        }
        for role in ("semi", "desc")
    }


@dataclass
class _ImageResult:
    """What one image gives every part of the report: both models run once on it."""

    errors: Dict[str, Tuple[float, ...]]
    agreement: Dict[str, Dict[str, float]]  # placement -> {int8_within_1px, ...}
    cosines: List[float]
    cells: float
    features: Dict[str, Features]  # pair configuration -> features (``_features``)


def _image_result(sp32: SuperPoint, sp8: SuperPoint, image: np.ndarray) -> _ImageResult:
    runs = {"fp32": sp32.run_backend(image), "int8": sp8.run_backend(image)}
    features = _features(sp32, sp8, image, runs)
    if runs["fp32"].outputs is None:  # a constant image: the pipeline does not run the network, the tensors do
        errors = _tensor_errors(
            sp32.backend.run(float_input(image)),
            sp8.backend.run(quantize_input(image, sp8.backend.input.fix_point)),
            sp8.backend,
        )
    else:
        errors = _tensor_errors(runs["fp32"].outputs, runs["int8"].outputs, sp8.backend)
    f32 = features["fp32"]
    agreement = {}
    for placement in KEYPOINT_PLACEMENTS:
        k8 = features[f"int8 {placement}"].keypoints
        d_int8, d_fp32 = nearest_distances(k8, f32.keypoints), nearest_distances(f32.keypoints, k8)
        agreement[placement] = {}
        for t in (1, 3):
            agreement[placement][f"int8_within_{t}px"] = float(np.mean(d_int8 <= t)) if len(d_int8) else 1.0
            agreement[placement][f"fp32_within_{t}px"] = float(np.mean(d_fp32 <= t)) if len(d_fp32) else 1.0
    cosines = []
    if len(f32):
        d8 = features["int8 descriptors"].descriptors
        cosines = (d8 * f32.descriptors).sum(1).tolist()
    return _ImageResult(errors, agreement, cosines, features["int8 ps-sparse"].cells_evaluated, features)


def _image_results(sp32: SuperPoint, sp8: SuperPoint, images, progress: bool, desc: str):
    """``_image_result`` of each image in turn. An image equal to one of the last two distinct images is not run
    again: a sequence's reference, read again for each of its pairs (reference, view 2, reference, view 3, ...)."""
    recent: "OrderedDict[Tuple, _ImageResult]" = OrderedDict()
    for image in tqdm(images, desc=desc, unit="img", disable=not progress):
        key = (image.shape, hashlib.sha1(np.ascontiguousarray(image).view(np.uint8)).digest())
        if key not in recent:
            recent[key] = _image_result(sp32, sp8, image)
            if len(recent) > 2:
                recent.popitem(last=False)
        recent.move_to_end(key)
        yield recent[key]


def _pair_row(features1, features2, h, height, width) -> Dict[str, float]:
    row = {"keypoints": (len(features1) + len(features2)) / 2}
    row.update(
        matching_metrics(
            features1.keypoints,
            features1.descriptors,
            features2.keypoints,
            features2.descriptors,
            h,
            height,
            width,
            correctness_thresholds=(3.0,),
        )
    )
    return row


KEYPOINT_PLACEMENTS = ("ps", "ps-int8")  # the keypoint agreement is measured for each (ps: FidelityReport.keypoints)


def _agreement(rows: Dict[str, List[float]]) -> Dict:
    """Means over the images of each agreement fraction, and a 95 % interval of the 1 px ones."""
    return {
        **{k: float(np.mean(v)) for k, v in rows.items()},
        **{f"{k}_interval": list(mean_interval(v)) for k, v in rows.items() if k.endswith("1px")},
    }


def fidelity(
    fp32_model,
    int8_model,
    images: Sequence[np.ndarray] = (),
    pairs=(),
    max_keypoints: int = 1000,
    sensitivity_images: int = 0,
    progress: bool = True,
    rounding: str = "dpu",
    noise_repeats: int = 0,
    bars: Optional[Dict[str, float]] = None,
    stages: bool = False,
) -> FidelityReport:
    """The full report. ``images``: preprocessed-size arrays at the models' size; ``pairs``:
    HomographyPair objects at that size (evaluation/hpatches.py, ``fit`` mode); ``rounding``
    of the emulation ("dpu": half up as on the board, or "onnxruntime": ties to even);
    ``noise_repeats``: pair metrics again on that many grey-level-perturbed copies of the pairs; ``bars``:
    the largest losses allowed ({"prec@3": 0.02, ...}), for a verdict per INT8 placement (evaluation/paired.py);
    ``stages``: the stage table of evaluation/stages.py (its per-tensor rows on ``sensitivity_images`` images).

    Each model runs once per image, and once per sequence's reference: the tensors, keypoints, descriptors and pair
    rows all come from that one run (a pair's two images follow each other, so its row is made as they arrive)."""
    if noise_repeats < 0:
        raise SuperPointDpuError(f"noise repeats must be 0 or more, got {noise_repeats}")
    fp32 = OnnxBackend(fp32_model)
    int8 = EmulationBackend(int8_model, rounding=rounding)
    if fp32.fixed_size != int8.fixed_size:
        raise ModelError(f"the FP32 model takes {fp32.fixed_size} but the INT8 model {int8.fixed_size}")
    pairs = list(pairs)
    pair_images = [preprocess(im).image for p in pairs for im in (p.image1, p.image2)]
    pre_images = [preprocess(im).image for im in images] + pair_images
    if not pre_images:
        raise SuperPointDpuError("fidelity needs images or homography pairs")
    sp32 = SuperPoint(fp32, max_keypoints=max_keypoints)
    sp8 = SuperPoint(int8, max_keypoints=max_keypoints)
    agree = {p: {f"{a}_within_{t}px": [] for a in ("int8", "fp32") for t in (1, 3)} for p in KEYPOINT_PLACEMENTS}
    errors, cosines, cells, pair_rows = [], [], [], []
    first, previous = len(pre_images) - len(pair_images), None  # the pairs' images come last, two by two
    for k, result in enumerate(_image_results(sp32, sp8, pre_images, progress, "images")):
        errors.append(result.errors)
        for placement, rows in agree.items():
            for key, value in result.agreement[placement].items():
                rows[key].append(value)
        cosines.extend(result.cosines)
        cells.append(result.cells)
        if k >= first and (k - first) % 2:
            pair_rows.append(pair_row(pairs[(k - first) // 2], previous.features, result.features))
        previous = result
    report = FidelityReport(
        str(fp32_model),
        str(int8_model),
        rounding,
        list(int8.fixed_size),
        len(pre_images),
        _tensor_summary(errors, int8),
        _agreement(agree["ps"]),
        {
            "median": float(np.median(cosines)) if cosines else float("nan"),
            "mean": float(np.mean(cosines)) if cosines else float("nan"),
        },
        cells_evaluated=float(np.mean(cells)),
        keypoints_by_placement={p: _agreement(rows) for p, rows in agree.items() if p != "ps"},
    )
    if pairs:
        report.pair_rows, report.pairs = pair_rows, pair_means(pair_rows)
        metrics = list(dict.fromkeys(list(PAIRED_METRICS) + list(bars or {})))
        for config in report.pairs:
            if config != "fp32":
                report.paired += [d.to_dict() for d in compare(report.pair_rows, "fp32", config, metrics, bars)]
        for k in range(noise_repeats):
            rng = np.random.default_rng(k)
            noisy = [preprocess(grey_level_noise(im, rng)).image for p in pairs for im in (p.image1, p.image2)]
            results = _image_results(sp32, sp8, noisy, progress, f"noise {k + 1}")
            rows = [pair_row(pair, next(results).features, next(results).features) for pair in pairs]
            for config, m in pair_means(rows).items():
                for metric in NOISE_METRICS:
                    report.noise.setdefault(config, {}).setdefault(metric, []).append(m[metric])
    if sensitivity_images:
        import onnx

        from ..quantize.ptq import check_dpu_quantization
        from ..quantize.sensitivity import constants_moved, int8_constants, sensitivity_table

        int8_proto = onnx.load(str(int8_model))
        quantized, constants = check_dpu_quantization(int8_proto), int8_constants(int8_proto)
        rows = sensitivity_table(fp32_model, quantized, np.stack(pre_images[:sensitivity_images]), progress, constants)
        report.sensitivity = [r.to_dict() for r in rows]
        report.constants_moved = constants_moved(onnx.load(str(fp32_model)), constants, quantized)
    if stages:
        import onnx

        from ..quantize.ptq import check_dpu_quantization
        from .stages import stage_report

        quantized = check_dpu_quantization(onnx.load(str(int8_model)))
        report.stages = stage_report(
            fp32_model, int8_model, quantized, pre_images, per_tensor_images=sensitivity_images, progress=progress
        ).to_dict()
    return report


NOISE_METRICS = ("precision@3px", "homography@3px")
PAIRED_METRICS = ("prec@3", "H@3", "matches")


# the heads swapped: configuration -> (whose keypoints, whose descriptor map is sampled at them)
SWAPPED = {"int8 points": ("int8", "fp32"), "int8 descriptors": ("fp32", "int8")}


def _swapped(points: Features, run: BackendRun) -> Features:
    """``points``' keypoints with descriptors sampled at them from another backend's ``run`` of the same image."""
    if run.outputs is None:
        return points
    xy = points.keypoints - np.array(run.pre.offset, np.float32)
    return replace(points, descriptors=sample_descriptors(run.outputs["desc"][0], xy))


def _features(sp32: SuperPoint, sp8: SuperPoint, image: np.ndarray, runs=None) -> Dict[str, Features]:
    """One image's features for every pair configuration: fp32, int8 PLACEMENT, and the SWAPPED ones. ``runs``:
    both backends' runs of ``image`` ({"fp32": ..., "int8": ...}) when already made."""
    runs = runs or {"fp32": sp32.run_backend(image), "int8": sp8.run_backend(image)}
    out = {"fp32": sp32.report(runs["fp32"])}
    out.update({f"int8 {p}": f for p, f in sp8.finish(runs["int8"], PLACEMENTS).items()})
    for config, (points, descriptors) in SWAPPED.items():
        out[config] = _swapped(out["fp32" if points == "fp32" else "int8 ps"], runs[descriptors])
    return out


def pair_row(pair, features1: Dict[str, Features], features2: Dict[str, Features]) -> Dict:
    """One pair's row: the metrics of each configuration (FP32, INT8 x each placement, the SWAPPED heads) from its
    two images' ``_features``."""
    height, width = pair.image1.shape[:2]
    row = {"pair": pair.name}
    row.update({c: _pair_row(features1[c], features2[c], pair.h, height, width) for c in features1})
    return row


def pair_means(rows: Sequence[Dict]) -> Dict[str, Dict[str, float]]:
    """The mean of each metric per configuration over the pair rows."""
    configs = [k for k in rows[0] if k != "pair"]
    return {c: {m: float(np.mean([r[c][m] for r in rows])) for m in rows[0][c] if m != "corner_error"} for c in configs}


def _interval_text(interval) -> str:
    """ " (FP32 kept within 1 px: 95 % [low, high] over images)" when there is one."""
    if not interval or not np.all(np.isfinite(interval)):
        return ""
    return f" (FP32 within 1 px: 95 % interval over the images [{interval[0]:.3f}, {interval[1]:.3f}])"


READ_AS = {"semi": "as the heatmap (softmax)", "desc": "per cell normalised, as matching reads it"}


def _format_tensor(role: str, t: Dict) -> str:
    """One output's line; a report written before the as-read SQNR existed gives the raw one only."""
    line = f"{role}: SQNR {t['sqnr_db']:.1f} dB (min {t['sqnr_db_min']:.1f})"
    if "sqnr_as_read_db" in t:
        line += f", {t['sqnr_as_read_db']:.1f} dB (min {t['sqnr_as_read_db_min']:.1f}) {READ_AS[role]}"
    line += f"; max error {t['max_error_steps']:.0f} steps of 2^{-t['fix_point']}"
    if t.get("cells_out_of_range"):
        line += f", FP32 beyond the grid's range in {100 * t['cells_out_of_range']:.2f} % of the cells"
    return line


def format_report(report: FidelityReport) -> str:
    t = report.tensors
    lines = [
        f"fidelity of {report.int8_model} against {report.fp32_model} at {report.size[0]}x{report.size[1]}, "
        f"{report.images} images, emulation rounding {report.rounding}",
        *(_format_tensor(role, t[role]) for role in ("semi", "desc")),
        *(
            "keypoints{}: INT8 within 1/3 px of FP32 {:.3f}/{:.3f}; FP32 within 1/3 px of INT8 {:.3f}/{:.3f}{}".format(
                "" if placement == "ps" else f" ({placement})",
                k["int8_within_1px"],
                k["int8_within_3px"],
                k["fp32_within_1px"],
                k["fp32_within_3px"],
                _interval_text(k.get("fp32_within_1px_interval")),
            )
            for placement, k in {"ps": report.keypoints, **report.keypoints_by_placement}.items()
        ),
        f"descriptor cosine at FP32 keypoints: median {report.descriptor_cosine['median']:.3f}, "
        f"mean {report.descriptor_cosine['mean']:.3f}; ps-sparse evaluated "
        f"{100 * report.cells_evaluated:.1f} % of the INT8 cells",
    ]
    if report.pairs:
        lines.append(f"{'configuration':<16} {'matches':>8} {'all-prec@1':>10} {'all-prec@3':>10} {'H@3px':>7}")
        for config, m in report.pairs.items():
            lines.append(
                f"{config:<16} {m['matches']:>8.1f} {m['precision@1px']:>10.3f} {m['precision@3px']:>10.3f} "
                f"{m['homography@3px']:>7.3f}"
            )
        lines.append(
            "all-prec@t: fraction of all mutual-nearest-neighbour matches (between every detected point, up to "
            "--max-keypoints) within t px of the ground truth, mean over pairs; not eval hpatches's shared-prec"
        )
    if report.paired:
        lines.append("INT8 against FP32 on the same pairs (paired bootstrap over sequences, evaluation/paired.py):")
        lines += ["  " + line for line in format_differences([PairedDifference(**d) for d in report.paired])]
    if report.noise:
        lines += format_noise(report)
    if report.stages:
        from .stages import StageReport, StageRow

        stages = dict(report.stages, rows=[StageRow(**r) for r in report.stages["rows"]])
        lines.append(format_stages(StageReport(**stages)))
    if report.sensitivity:
        from ..quantize.sensitivity import Sensitivity, constants_note, format_table

        lines.append("most harmful single tensors (the rest in float):")
        if report.constants_moved:
            lines.append(constants_note(report.constants_moved))
        lines.append(format_table([Sensitivity(**r) for r in report.sensitivity], limit=10))
    return "\n".join(lines)


def noise_summary(report: FidelityReport) -> Dict[str, Dict[str, Dict[str, float]]]:
    """Per configuration and metric: the mean over the clean run and the repeats, their min and
    max, and the mean's difference to FP32 (negative: INT8 below FP32)."""
    out: Dict[str, Dict[str, Dict[str, float]]] = {}
    for config, metrics in report.noise.items():
        for metric, values in metrics.items():
            runs = [report.pairs[config][metric]] + list(values)
            out.setdefault(config, {})[metric] = {
                "mean": float(np.mean(runs)),
                "min": float(np.min(runs)),
                "max": float(np.max(runs)),
                "runs": len(runs),
            }
    for config in out:
        for metric in out[config]:
            out[config][metric]["vs_fp32"] = out[config][metric]["mean"] - out["fp32"][metric]["mean"]
    return out


def format_noise(report: FidelityReport) -> List[str]:
    summary = noise_summary(report)
    runs = next(iter(next(iter(summary.values())).values()))["runs"]
    lines = [
        f"noise floor: the pairs as they are and {runs - 1} times with every pixel moved by -1/0/+1 grey "
        f"level (mean [min-max] over {runs} runs; vs fp32: difference of the means)",
        f"{'configuration':<16} {'prec@3px':>22} {'vs fp32':>8} {'H@3px':>22} {'vs fp32':>8}",
    ]
    for config, m in summary.items():
        cells = []
        for metric in NOISE_METRICS:
            v = m[metric]
            cells.append(f"{v['mean']:.3f} [{v['min']:.3f}-{v['max']:.3f}]".rjust(22) + f" {v['vs_fp32']:>+8.3f}")
        lines.append(f"{config:<16} " + " ".join(cells))
    return lines
