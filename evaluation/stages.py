"""Where the INT8 model loses FP32's keypoints: one quantisation stage at a time, and why each lost point is lost.

Stages, each applied alone to the FP32 model (the rest stays float), then together:

* ``input``: the image on the INT8 model's input grid (fix point 7: 128 levels for [0, 1]);
* ``semi output``: the FP32 logits on the INT8 model's semi grid;
* ``weights and biases``: every conv weight and bias (and per-channel affine) at the INT8 model's own value:
  FP32's rounded to the grid for plain PTQ, the trained values for QAT (``constants_moved`` lists the ones
  more than a grid step from FP32's);
* ``activations``: every inner activation on its grid (half up, as the DPU rounds);
* ``weights + activations``: both, the input and the semi output still float (for QAT: the INT8 model but for
  those two);
* ``INT8 model``: the model itself, run by the emulation.

Each row gives the FP32 keypoints with a keypoint of the stage within 1 px ("kept"), the mean and the
10th percentile over the images, and the keypoint counts. For the INT8 model, every lost FP32 point
(no INT8 point within 1 px) is put in one of three classes, read off the INT8 heatmap in its 3x3
neighbourhood: below the detection threshold, above it but suppressed by NMS (a stronger neighbour
won), or kept by NMS but cut by the top-k or the border. The lost points are also binned by their FP32
score: points near the threshold flip first when the logits move. Optionally, a per-tensor table gives
the keypoints kept with only that tensor quantised (quantize/sensitivity.py builds the variants).
"""

from dataclasses import asdict, dataclass, field
from typing import Dict, List, Sequence

import numpy as np
from tqdm import tqdm

from ..core.contract import CELL, PostprocessConfig
from ..core.fixed_point import fix2float, float2fix
from ..quantize.sensitivity import constants_moved, constants_note, heads_session, int8_constants, with_quantized
from ..runtime.emulation import EmulationBackend
from ..runtime.nms import nms
from ..runtime.postprocess import postprocess
from ..runtime.preprocess import quantize_input
from ..runtime.softmax import cell_probabilities
from .paired import mean_interval

SCORE_BINS = (0.015, 0.03, 0.06, 0.12, 1.0)  # FP32 score bins of the lost-point table (the threshold first)


@dataclass
class StageRow:
    stage: str
    keypoints_kept: float  # mean over images of the FP32 points with a point of this stage within 1 px
    keypoints_kept_p10: float
    keypoints: float  # mean keypoints of this stage
    fp32_keypoints: float
    keypoints_kept_interval: List[float] = field(default_factory=lambda: [float("nan")] * 2)  # 95 %, over images


@dataclass
class StageReport:
    images: int
    rows: List[StageRow]
    lost: Dict[str, int]  # fp32_points, lost, below_threshold, suppressed_by_nms, cut_by_top_k_or_border
    by_score: List[Dict[str, float]]  # per FP32 score bin: low, high, points, lost
    per_tensor: List[Dict] = field(default_factory=list)  # tensor, kind, fix_point, keypoints_kept
    constants_moved: List[str] = field(default_factory=list)  # weights / biases > 1 grid step from FP32's

    def to_dict(self) -> Dict:
        return asdict(self)


def nearest_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For each point of a, the distance to the nearest point of b (inf if b is empty)."""
    if len(a) == 0:
        return np.zeros(0)
    if len(b) == 0:
        return np.full(len(a), np.inf)
    d = np.sqrt(((a[:, None, :].astype(np.float64) - b[None, :, :]) ** 2).sum(-1))
    return d.min(axis=1)


def kept_fraction(reference: np.ndarray, test: np.ndarray, radius: float = 1.0) -> float:
    """Share of the ``reference`` keypoints with a ``test`` keypoint within ``radius`` px (1 if none)."""
    d = nearest_distances(reference, test)
    return float(np.mean(d <= radius)) if len(d) else 1.0


def _keypoints(semi_nchw: np.ndarray, config: PostprocessConfig) -> np.ndarray:
    semi = np.ascontiguousarray(semi_nchw.transpose(0, 2, 3, 1), dtype=np.float32)
    return postprocess({"semi": semi}, {}, config, descriptors=False).keypoints


def _heatmap(semi_nhwc: np.ndarray, fix_point, threshold: float) -> np.ndarray:
    """[H, W] point probabilities of one frame's [Hc, Wc, 65] logits (int8 with ``fix_point``, or float)."""
    hc, wc = semi_nhwc.shape[:2]
    _, probs = cell_probabilities(np.ascontiguousarray(semi_nhwc.reshape(-1, 65)), fix_point, threshold, False)
    return probs.reshape(CELL, CELL, hc, wc).transpose(2, 0, 3, 1).reshape(hc * CELL, wc * CELL)


def classify_lost(
    fp32_points: np.ndarray,
    fp32_heat: np.ndarray,
    int8_points: np.ndarray,
    int8_heat: np.ndarray,
    config: PostprocessConfig,
) -> Dict[str, np.ndarray]:
    """Per FP32 point: lost (no INT8 point within 1 px), its class (0 below threshold, 1 suppressed by NMS,
    2 cut by top-k or border) and its FP32 score."""
    height, width = int8_heat.shape
    ys, xs = np.nonzero(int8_heat >= np.float32(config.threshold))
    scores = int8_heat[ys, xs]
    survivors = np.zeros((height, width), bool)
    kept = nms(ys, xs, scores, (height, width), config.nms_radius)
    survivors[ys[kept], xs[kept]] = True
    px = fp32_points.astype(np.int64)
    lost = nearest_distances(fp32_points, int8_points) > 1.0
    padded_heat = np.pad(int8_heat, 1)
    padded_surv = np.pad(survivors, 1)
    window = [(dy, dx) for dy in range(3) for dx in range(3)]
    best = np.max([padded_heat[px[:, 1] + dy, px[:, 0] + dx] for dy, dx in window], axis=0) if len(px) else np.zeros(0)
    survived = (
        np.any([padded_surv[px[:, 1] + dy, px[:, 0] + dx] for dy, dx in window], axis=0)
        if len(px)
        else np.zeros(0, bool)
    )
    kind = np.where(best < np.float32(config.threshold), 0, np.where(survived, 2, 1))
    return {"lost": lost, "kind": kind, "score": fp32_heat[px[:, 1], px[:, 0]] if len(px) else np.zeros(0)}


def stage_report(
    fp32_path,
    int8_path,
    tensors,
    images: Sequence[np.ndarray],
    per_tensor_images: int = 0,
    config: PostprocessConfig = PostprocessConfig(),
    progress: bool = True,
) -> StageReport:
    """The stage table on preprocessed ``images`` [H, W] at the models' size; ``tensors``: the INT8 model's
    quantised tensors (quantize.ptq.check_dpu_quantization); per-tensor rows on the first
    ``per_tensor_images`` images."""
    import onnx

    fp32 = onnx.load(str(fp32_path))
    constants = int8_constants(onnx.load(str(int8_path)))
    int8 = EmulationBackend(int8_path)
    fp_in, fp_semi = int8.input.fix_point, int8.outputs["semi"].fix_point
    inputs = {i.name for i in fp32.graph.input}
    inner = [t for t in tensors if t.name not in inputs]  # the input is a stage of its own
    constant = [t for t in inner if t.kind != "activation"]
    variants = {
        "weights and biases": heads_session(with_quantized(fp32, constant, constants)),
        "activations": heads_session(with_quantized(fp32, [t for t in inner if t.kind == "activation"])),
        "weights + activations": heads_session(with_quantized(fp32, inner, constants)),
    }
    reference = heads_session(fp32)
    kept: Dict[str, List[float]] = {}
    counts: Dict[str, List[int]] = {}
    fp32_counts, classes = [], []
    for image in tqdm(images, desc="stages", unit="img", disable=not progress):
        semi32 = reference(image)
        points32 = _keypoints(semi32, config)
        fp32_counts.append(len(points32))
        on_input_grid = fix2float(float2fix(image, fp_in, 8, "DPU_ROUND"), fp_in)
        stage_points = {
            "input": _keypoints(reference(on_input_grid), config),
            "semi output": _keypoints(fix2float(float2fix(semi32, fp_semi, 8, "DPU_ROUND"), fp_semi), config),
        }
        for name, run in variants.items():
            stage_points[name] = _keypoints(run(image), config)
        raw = int8.run(quantize_input(image, fp_in))
        detections = postprocess(raw, {"semi": fp_semi}, config, descriptors=False)
        stage_points["INT8 model"] = detections.keypoints
        for name, points in stage_points.items():
            kept.setdefault(name, []).append(kept_fraction(points32, points))
            counts.setdefault(name, []).append(len(points))
        classes.append(
            classify_lost(
                points32,
                _heatmap(semi32[0].transpose(1, 2, 0), None, config.threshold),
                detections.keypoints,
                _heatmap(raw["semi"][0], fp_semi, config.threshold),
                config,
            )
        )
    rows = [
        StageRow(
            name,
            float(np.mean(v)),
            float(np.percentile(v, 10)),
            float(np.mean(counts[name])),
            float(np.mean(fp32_counts)),
            list(mean_interval(v)),
        )
        for name, v in kept.items()
    ]
    lost = np.concatenate([c["lost"] for c in classes])
    kind = np.concatenate([c["kind"] for c in classes])
    score = np.concatenate([c["score"] for c in classes])
    summary = {
        "fp32_points": int(len(lost)),
        "lost": int(lost.sum()),
        "below_threshold": int((lost & (kind == 0)).sum()),
        "suppressed_by_nms": int((lost & (kind == 1)).sum()),
        "cut_by_top_k_or_border": int((lost & (kind == 2)).sum()),
    }
    by_score = []
    for low, high in zip(SCORE_BINS[:-1], SCORE_BINS[1:]):
        inside = (score >= low) & (score < high) if high < 1.0 else score >= low
        by_score.append({"low": low, "high": high, "points": int(inside.sum()), "lost": int((inside & lost).sum())})
    report = StageReport(
        len(images), rows, summary, by_score, constants_moved=constants_moved(fp32, constants, constant)
    )
    if per_tensor_images:
        report.per_tensor = per_tensor_table(fp32, tensors, images[:per_tensor_images], config, progress, constants)
    return report


def per_tensor_table(
    fp32,
    tensors,
    images: Sequence[np.ndarray],
    config: PostprocessConfig,
    progress: bool = True,
    constants=None,
) -> List[Dict]:
    """Keypoints kept with one tensor alone on its grid (a weight or bias at its ``constants`` value); sorted from
    the most harmful."""
    reference = heads_session(fp32)
    points32 = [_keypoints(reference(image), config) for image in images]
    rows = []
    unique = list({t.name: t for t in tensors}.values())
    for tensor in tqdm(unique, desc="per-tensor keypoints", unit="tensor", disable=not progress):
        model = with_quantized(fp32, [tensor], constants)
        if model is fp32:
            continue
        run = heads_session(model)
        kept = [kept_fraction(p, _keypoints(run(image), config)) for p, image in zip(points32, images)]
        rows.append(
            {
                "tensor": tensor.name,
                "kind": tensor.kind,
                "fix_point": tensor.fix_point,
                "keypoints_kept": float(np.mean(kept)),
            }
        )
    return sorted(rows, key=lambda r: r["keypoints_kept"])


def format_stages(report: StageReport, limit: int = 10) -> str:
    lines = [
        f"where the keypoints go ({report.images} images; kept: FP32 points with a point within 1 px)",
        f"{'stage (alone, the rest float)':<30} {'kept':>6} {'95 % over the images':>20} {'p10':>6} {'points':>7} "
        f"{'FP32':>6}",
    ]
    for r in report.rows:
        low, high = r.keypoints_kept_interval
        lines.append(
            f"{r.stage:<30} {r.keypoints_kept:>6.3f} {f'[{low:.3f}, {high:.3f}]':>20} {r.keypoints_kept_p10:>6.3f} "
            f"{r.keypoints:>7.0f} {r.fp32_keypoints:>6.0f}"
        )
    s = report.lost
    total = max(s["lost"], 1)
    lines.append(
        f"INT8 model: {s['lost']} of {s['fp32_points']} FP32 points lost: below the threshold "
        f"{s['below_threshold'] / total:.0%}, suppressed by NMS {s['suppressed_by_nms'] / total:.0%}, "
        f"cut by top-k or border {s['cut_by_top_k_or_border'] / total:.0%}"
    )
    lines.append(
        "lost by FP32 score: "
        + ", ".join(
            f"[{b['low']:g}, {b['high']:g}{']' if b['high'] >= 1.0 else ')'} {b['lost']}/{b['points']}"
            for b in report.by_score
        )
    )
    if report.constants_moved:
        lines.append(constants_note(report.constants_moved))
    if report.per_tensor:
        lines.append("tensors that lose the most keypoints alone:")
        lines += [
            f"  {r['tensor'][:44]:<44} {r['kind']:<10} fp {r['fix_point']:>3} kept {r['keypoints_kept']:.3f}"
            for r in report.per_tensor[:limit]
        ]
    return "\n".join(lines)
