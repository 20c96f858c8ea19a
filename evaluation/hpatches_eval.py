"""`superpoint-dpu eval hpatches`: detector and matching metrics over HPatches-layout pairs.

Runs one pipeline (any backend) over every pair, one backend run per image for all the softmax
placements asked for (``SuperPoint.detect_placements``), scores each placement with
``detector_metrics.pair_metrics`` and reports per-pair rows, the means per configuration (and per
HPatches subset, i_ illumination / v_ viewpoint, when the sequences are named that way), as JSON
and as a table next to the paper's Table I.

Resize modes (EVALUATION.md): ``fit`` to HxW (aspect ratio kept, centre crop, H adapted; the
default, 480x640 or the size of a fixed-size model) or ``native`` (as stored; the pipeline crops
to multiples of 8 and keeps the offset, so H is unchanged).
"""

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

from tqdm import tqdm

from ..core.contract import PLACEMENT_ALIASES, PLACEMENTS, placement_name
from ..core.errors import ConfigError
from ..core.io import write_json_atomic
from .detector_metrics import CORRECTNESS_THRESHOLDS, aggregate, pair_metrics
from .hpatches import input_grid_pair, list_pairs, load_pair, noisy_pair

DEFAULT_SIZE = (480, 640)
SUBSETS = {"i_": "illumination", "v_": "viewpoint"}
# The paper's Table I (HPatches, 640x480, MagicLeap weights): repeatability, localisation error, H@3px.
PAPER_TABLE_I = {"FP32": (0.574, 1.17, 0.82), "INT8": (0.565, 1.18, 0.81)}

Size = Union[None, str, Tuple[int, int]]


@dataclass
class HpatchesReport:
    """Per-pair rows ({"pair", "size1", "size2", configuration: metrics}) and means per configuration."""

    root: str
    backend: str
    model: Optional[str]
    mode: str
    size: Optional[List[int]]
    top_k: int
    epsilon: float
    configurations: List[str]
    grey_noise: Optional[int] = None  # the seed of noisy_pair's -1/0/+1 grey levels, None: the images as they are
    weights: Optional[str] = None  # the SHA-256 of the float weights the backend ran; None: a model file or an anchor
    detection: Optional[Dict[str, float]] = None  # the pipeline's threshold, nms_radius and border; None: an anchor
    rows: List[Dict] = field(default_factory=list)
    means: Dict[str, Dict[str, float]] = field(default_factory=dict)
    subsets: Dict[str, Dict[str, Dict[str, float]]] = field(default_factory=dict)
    input_grid: Optional[int] = None  # the fix point of input_grid_pair's int8 input grid, None: the images as they are

    def to_dict(self) -> Dict:
        """Plain JSON: non-finite numbers (no correct detection, no homography) become null."""
        return _finite(asdict(self))


def _finite(value):
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def resolve_size(requested: Size, fixed: Optional[Tuple[int, int]]) -> Optional[Tuple[int, int]]:
    """The fit size (H, W), or None for native. ``requested``: None (the model's size, else 480x640),
    "native", or (H, W); a fixed-size model takes only its own size."""
    if requested is None:
        return tuple(fixed) if fixed is not None else DEFAULT_SIZE
    if requested == "native":
        if fixed is not None:
            raise ConfigError(
                f"this model is fixed at {fixed[0]}x{fixed[1]} (HxW) and cannot run the images at "
                f"their native size; drop --size native (the pairs are then fitted to the model)"
            )
        return None
    height, width = requested
    if height <= 0 or width <= 0 or height % 8 or width % 8:
        raise ConfigError(f"the evaluation size must be positive multiples of 8 (HxW), got {height}x{width}")
    if fixed is not None and (height, width) != tuple(fixed):
        raise ConfigError(
            f"this model is fixed at {fixed[0]}x{fixed[1]} (HxW) but --size {height}x{width} was "
            f"asked for; use --size {fixed[0]}x{fixed[1]} or a model of that size"
        )
    return height, width


def _unfinite(value):
    """The inverse of _finite for a cached row: null back to NaN (no correct detection, no homography)."""
    if isinstance(value, dict):
        return {k: _unfinite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_unfinite(v) for v in value]
    return float("nan") if value is None else value


def _stem(pair: str) -> str:
    """The sequence of a pair without an HPatches kind prefix: i_X and v_X share their reference image."""
    sequence = pair.rsplit("/", 1)[0]
    return sequence[2:] if sequence[:2] in SUBSETS else sequence


def _image_key(image) -> str:
    import hashlib

    return hashlib.sha1(image.tobytes() + str(image.shape).encode()).hexdigest()


def _open_cache(cache, settings: Dict) -> Optional[Path]:
    """The per-pair cache folder for these settings; ConfigError when it holds another run's rows."""
    if cache is None:
        return None
    cache = Path(cache)
    meta = cache / "settings.json"
    if meta.is_file():
        saved = json.loads(meta.read_text())
        if saved != settings:
            changed = sorted(k for k in set(saved) | set(settings) if saved.get(k) != settings.get(k))
            raise ConfigError(
                f"the cache {cache} holds rows of another run (different {', '.join(changed)}); "
                "remove it, or give another --cache"
            )
    else:
        write_json_atomic(meta, settings)
    return cache


def evaluate_hpatches(
    sp,
    root,
    placements: Sequence[str] = ("ps",),
    size: Size = None,
    top_k: int = 1000,
    epsilon: float = 3.0,
    progress: bool = True,
    model: Optional[str] = None,
    cache=None,
    grey_noise: Optional[int] = None,
    weights: Optional[str] = None,
    input_grid: Optional[int] = None,
) -> HpatchesReport:
    """Score ``sp`` (a SuperPoint pipeline; set max_keypoints=None so that the top-k comes after the
    shared-points filter) on every pair under ``root`` for each placement.

    One backend run per image serves every placement, and a sequence's reference image is run once (its
    features are reused for every pair of the sequence, and for any other sequence with the same image).
    With ``cache`` (a folder) every pair's row is written there atomically as it is done, and a run that was
    interrupted takes up where it stopped. With ``grey_noise`` (a seed) every image is moved by -1, 0 or +1 grey
    level first (``noisy_pair``): the same model on such a run against a clean one is the metrics' noise floor.
    With ``input_grid`` (a fix point) every image is put on the DPU's int8 input grid first (``input_grid_pair``,
    after any noise): a float model on such a run against a clean one is what the INT8 input quantisation costs.
    ``weights`` (the SHA-256 of the float weights a torch or onnx backend runs, where no ``model`` names what ran)
    goes into the report and the cache settings, so that a cache never serves rows of other weights; so do the
    pipeline's detection threshold, NMS radius and border."""
    bad = [p for p in placements if PLACEMENT_ALIASES.get(p, p) not in PLACEMENTS]
    placements = list(dict.fromkeys(placement_name(p) for p in placements if p not in bad))
    if not placements or bad:
        raise ConfigError(f"softmax placements must be among {PLACEMENTS}, got {list(placements)}")
    if top_k <= 0:
        raise ConfigError(f"--top-k must be positive, got {top_k}")
    if not epsilon > 0:
        raise ConfigError(f"the correctness distance epsilon must be positive, got {epsilon}")
    fit = resolve_size(size, getattr(sp.backend, "fixed_size", None))
    backend = getattr(sp.backend, "name", type(sp.backend).__name__)
    if getattr(sp, "has_placements", True):
        configs = [f"{backend} {p}" for p in placements]
    else:  # an anchor detector (evaluation/anchors.py): one configuration, named after it
        placements, configs = placements[:1], [backend]
    config = getattr(sp, "config", None)
    detection = None if config is None else {k: getattr(config, k) for k in ("threshold", "nms_radius", "border")}
    entries = list_pairs(root)
    report = HpatchesReport(
        str(root),
        backend,
        model,
        "native" if fit is None else "fit",
        None if fit is None else list(fit),
        top_k,
        float(epsilon),
        configs,
        grey_noise,
        weights,
        detection,
        input_grid=input_grid,
    )
    cache = _open_cache(
        cache,
        {
            "root": str(Path(root).resolve()),
            "configurations": configs,
            "model": model,
            "size": None if fit is None else list(fit),
            "top_k": top_k,
            "epsilon": epsilon,
            **({} if grey_noise is None else {"grey_noise": grey_noise}),
            **({} if input_grid is None else {"input_grid": input_grid}),
            **({} if weights is None else {"weights": weights}),
            **({} if detection is None else {"detection": detection}),
        },
    )
    references: Dict[str, dict] = {}
    # Run the sequences that share a reference image (i_X and v_X of pairs make) one after the other.
    order = sorted(range(len(entries)), key=lambda i: (_stem(entries[i][0]), i))
    rows: Dict[int, dict] = {}
    for index in tqdm(order, desc="hpatches", unit="pair", disable=not progress):
        entry = entries[index]
        cached = None if cache is None else cache / (entry[0].replace("/", "__") + ".json")
        if cached is not None and cached.is_file():
            rows[index] = _unfinite(json.loads(cached.read_text()))
            continue
        pair = load_pair(entry, fit)
        key = _image_key(pair.image1)
        if grey_noise is not None:
            pair = noisy_pair(pair, grey_noise)
        if input_grid is not None:
            pair = input_grid_pair(pair, input_grid)
        size1, size2 = pair.image1.shape[:2], pair.image2.shape[:2]
        if key not in references:
            references = {key: sp.detect_placements(pair.image1, placements)}  # pairs come sequence by sequence
        feats1 = references[key]
        feats2 = sp.detect_placements(pair.image2, placements)
        row = {"pair": pair.name, "size1": list(size1), "size2": list(size2)}
        for config, p in zip(configs, placements):
            row[config] = pair_metrics(feats1[p], feats2[p], pair.h, size1, size2, top_k, epsilon)
        if cached is not None:
            write_json_atomic(cached, _finite(row))
        rows[index] = row
    report.rows = [rows[i] for i in range(len(entries))]
    report.means = {c: aggregate([r[c] for r in report.rows], epsilon) for c in configs}
    for prefix, subset in SUBSETS.items():
        rows = [r for r in report.rows if r["pair"].startswith(prefix)]
        if rows and len(rows) < len(report.rows):
            report.subsets[subset] = {c: aggregate([r[c] for r in rows], epsilon) for c in configs}
    return report


def _mean_line(label: str, m: Dict[str, float]) -> str:
    hom = " ".join(f"{m[f'homography@{e:g}px']:>6.3f}" for e in CORRECTNESS_THRESHOLDS)
    return (
        f"{label:<18} {m['pairs']:>5} {m['keypoints']:>7.1f} {m['repeatability']:>6.3f} "
        f"{m['localisation_error']:>6.3f} {hom} {m['matching_precision']:>11.3f} {m['matches']:>7.1f} "
        f"{m['MMA@1px']:>6.3f} {m['MMA@3px']:>6.3f}"
    )


def format_report(report: HpatchesReport, per_pair: bool = True) -> str:
    """The per-pair table (optional), the means per configuration and subset, and the paper's anchors."""
    where = (
        "native size (crop to multiples of 8)"
        if report.size is None
        else f"fitted to {report.size[0]}x{report.size[1]} (aspect kept, centre crop)"
    )
    lines = [
        f"HPatches metrics on {report.root}: {len(report.rows)} pairs, {where}, top-{report.top_k} shared "
        f"points, eps {report.epsilon:g} px, backend {report.backend}"
        + (f" ({report.model})" if report.model else "")
        + ("" if report.grey_noise is None else f", every pixel moved by -1/0/+1 grey level (seed {report.grey_noise})")
        + ("" if report.input_grid is None else f", images on the int8 input grid at fix point {report.input_grid}")
    ]
    if per_pair:
        lines.append(
            f"{'pair':<28} {'configuration':<18} {'kp1':>5} {'kp2':>5} {'rep':>6} {'loc':>6} "
            f"{'H@3':>4} {'matches':>7} {'prec@' + format(report.epsilon, 'g'):>7}"
        )
        eps_key = f"precision@{report.epsilon:g}px"
        for row in report.rows:
            for config in report.configurations:
                r = row[config]
                lines.append(
                    f"{row['pair']:<28} {config:<18} {r['keypoints1']:>5} {r['keypoints2']:>5} "
                    f"{r['repeatability']:>6.3f} {r['localisation_error']:>6.3f} "
                    f"{r['homography@3px']:>4.0f} {r['matches']:>7} {r[eps_key]:>7.3f}"
                )
    head = (
        f"{'mean':<18} {'pairs':>5} {'kp':>7} {'rep':>6} {'loc':>6} "
        + " ".join(f"{'H@' + format(e, 'g'):>6}" for e in CORRECTNESS_THRESHOLDS)
        + f" {'shared-prec':>11} {'matches':>7} {'MMA@1':>6} {'MMA@3':>6}"
    )
    lines.append(head)
    lines.extend(_mean_line(c, m) for c, m in report.means.items())
    for subset, means in report.subsets.items():
        lines.extend(_mean_line(f"{c} ({subset[0]})", m) for c, m in means.items())
    lines.append(
        "rep: repeatability; loc: localisation error [px]; H@e: homography correctness; shared-prec: pooled "
        "matching precision at eps of the matches between the shared points (the top-k seen in both images; "
        "not fidelity's all-prec over every point); MMA@t: mean over pairs of the fraction of matches within t px"
    )
    lines.append(
        "paper Table I (HPatches, 640x480, MagicLeap weights; other weights and pairs than here): "
        + "; ".join(f"{k} rep {v[0]:.3f}, loc {v[1]:.2f} px, H@3 {v[2]:.2f}" for k, v in PAPER_TABLE_I.items())
    )
    return "\n".join(lines)
