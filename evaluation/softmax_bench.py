"""The softmax-placement benchmark (the paper's Tables II and III), serial and streaming.

For each input size and each placement (``ps``, ``ps-sparse``, ``ps-int8``) it measures, on real
consecutive frames: backend inference time, softmax time, the rest of the post-processing, the
end-to-end latency, and throughput run serially (``detect`` frame after frame) and streamed
(``SuperPoint.stream``: the backend of frame n+1 overlaps the post-processing of frame n), plus
the average number of mutual-nearest-neighbour matches between consecutive frames and of those
that a RANSAC fundamental matrix verifies. The same code runs on the emulation backend on a PC and
on the DPU backend on the board; only the backend factory differs.

Serial and streamed passes alternate within each round, placement after placement (serial first
in even rounds, streamed first in odd ones, so that a drift of the machine's load favours neither),
so that the stage times that bound the streaming throughput, 1 / max(t_stage1, t_stage2), are
measured in the same run as the throughput itself. A round's throughput is 1 / the median per-frame
interval (serial: the time of one ``detect``; streamed: the time between consecutive results, the
first one, which also fills the pipeline, left out); throughputs, bounds and their ratios are
medians over the rounds of the per-round values, robust to the spikes of a shared machine. Each
round takes the next window of frames, so that the matches cover more consecutive pairs.
The stage times are also taken inside the streamed passes, so that the overlap's own efficiency,
stream_fps * max(in-stream stage times), is reported apart from the load's drift.

Streaming can gain at most t_post / (t_stage1 + t_post) over serial. On the emulation backend that is
0.2-6 % (the emulation is 100-1000x slower than the DPU), less than the pass-to-pass timing noise of a
shared machine, so the report gives, next to each stream / serial ratio, its range over the rounds,
that ceiling, and the serial passes' own spread. ``pace`` (``--pace paper`` or milliseconds) replaces
the backend's time by a fixed stage time (``runtime/paced.py``: the emulation's outputs
replayed, the call held as a DPU job holds it), which restores the board's ratio of stage times
while the pipeline, the post-processing and the streaming stay the real ones.
"""

import math
import os
import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
from tqdm import tqdm

from ..core.contract import PLACEMENT_ALIASES, PLACEMENTS, placement_name
from ..core.errors import ConfigError, ImageError
from ..core.io import PathLike, read_image
from ..runtime.matching import match_descriptors
from ..runtime.paced import PacedBackend, paced_stage_s
from ..runtime.pipeline import Features, SuperPoint
from ..runtime.preprocess import crop_window, fit_to_size

# The paper's sizes as (height, width), with the dataset they come from.
PAPER_SIZES: Tuple[Tuple[int, int, str], ...] = (
    (60, 80, "TUM"),
    (120, 160, "TUM"),
    (240, 320, "TUM"),
    (480, 640, "TUM"),
    (128, 416, "KITTI"),
    (376, 1241, "KITTI"),
)
# The paper's Table II on the KV260, INT8, SuperGlue matches: (height, width) -> (PS softmax FPS, matches,
# "DPU softmax" FPS, matches); and Table III at 416x128 in ms (docs: shared EVALUATION.md).
PAPER_TABLE_II: Dict[Tuple[int, int], Tuple[float, float, float, float]] = {
    (60, 80): (353.4, 13.25, 353.4, 8.17),
    (120, 160): (119.2, 64.44, 148.8, 28.89),
    (240, 320): (33.8, 221.27, 41.0, 88.41),
    (480, 640): (8.7, 551.30, 10.6, 194.55),
    (128, 416): (48.4, 123.41, 58.6, 82.37),
    (376, 1241): (5.7, 460.61, 7.0, 199.00),
}
PAPER_TABLE_III = {
    "ps_inference_ms": 16.86,
    "ps_softmax_ms": 3.80,
    "ps_end_to_end_ms": 20.66,
    "dpu_end_to_end_ms": 17.07,
}
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")
FUNDAMENTAL_RANSAC_PX = 1.0  # epipolar distance of an inlier, pixels
MIN_VERIFY_MATCHES = 8  # the eight-point minimum of findFundamentalMat


@dataclass
class PlacementResult:
    """Medians in milliseconds (stage times from the serial passes) and throughputs in frames/s.

    ``softmax_ms`` is the softmax on the PS for every placement (for ``ps-int8`` the model's own int8 recipe, which
    the KV260's DPU cannot run either). ``bound_fps`` is
    1 / max(preprocess + backend, post-processing); ``stream_ratio`` = stream_fps / bound_fps and
    ``stream_speedup`` = stream_fps / serial_fps are medians of the per-round ratios listed in
    ``*_rounds``; ``stream_efficiency`` is the same ratio against the stage times measured inside
    the streamed passes. Stage times and ``end_to_end_ms`` are medians over all timed frames.
    """

    placement: str
    preprocess_ms: float
    backend_ms: float
    softmax_ms: float
    rest_ms: float
    post_ms: float
    end_to_end_ms: float
    serial_fps: float
    stream_fps: float
    bound_fps: float
    stream_ratio: float
    stream_speedup: float
    stream_efficiency: float
    stream_ratio_rounds: List[float]
    stream_speedup_rounds: List[float]
    serial_fps_rounds: List[float]
    serial_pass_fps: float
    stream_pass_fps: float
    keypoints: float
    matches: float
    verified_matches: float
    cells_evaluated: float
    stream_identical: bool
    frames_timed: int
    paced_late: int

    @property
    def stream_gain_ceiling(self) -> float:
        """The most streaming can gain over serial at these stage times: t_post / (t_stage1 + t_post)."""
        stage1 = self.preprocess_ms + self.backend_ms
        return self.post_ms / (stage1 + self.post_ms) if stage1 + self.post_ms > 0 else 0.0

    @property
    def serial_spread(self) -> float:
        """The serial throughput's relative spread over the rounds, (max - min) / median: the timing noise."""
        rounds = self.serial_fps_rounds
        return (max(rounds) - min(rounds)) / statistics.median(rounds) if len(rounds) > 1 else 0.0


@dataclass
class SizeResult:
    """One input size: as asked (``height``, ``width``) and as run after the crop to multiples of 8."""

    height: int
    width: int
    run_height: int
    run_width: int
    dataset: str
    frames: str
    num_frames: int
    frames_per_pass: int
    placements: Dict[str, PlacementResult] = field(default_factory=dict)
    paced_ms: Optional[float] = None


@dataclass
class SoftmaxBench:
    backend: str
    model: str
    threads: Optional[int]
    rounds: int
    warmup: int
    cpu_count: int
    sizes: List[SizeResult]
    pace: str = ""

    def to_dict(self) -> Dict:
        return asdict(self)


def bench_threads() -> int:
    """Intra-op threads for the backend: all cores but one, which the post-processing thread needs
    while streaming (at least one)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores - 1)


def list_frames(folder: PathLike) -> List[Path]:
    """The image files under ``folder`` (recursive), sorted by path: TUM and KITTI names sort in time."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ImageError(
            f"frame folder {folder} does not exist or is not a folder; pass a folder of "
            f"consecutive frames (TUM rgb/, KITTI image_0/)"
        )
    frames = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if len(frames) < 2:
        raise ImageError(
            f"{folder} holds {len(frames)} image(s); the benchmark matches consecutive frames and needs at least 2"
        )
    return frames


def pick_folder(folders: Sequence[Path], height: int, width: int) -> Path:
    """The frame folder whose images' aspect ratio is closest to W/H (TUM 4:3 vs KITTI 3.3:1)."""

    def mismatch(folder: Path) -> float:
        h, w = read_image(list_frames(folder)[0]).shape[:2]
        return abs(math.log((w / h) / (width / height)))

    return min(folders, key=mismatch)


def load_frames(folder: Path, height: int, width: int, max_frames: Optional[int]) -> List[np.ndarray]:
    """Frames of ``folder`` fitted to HxW (aspect kept, centre crop), as the pipeline will get them."""
    paths = list_frames(folder)[:max_frames]
    return [fit_to_size(read_image(p), height, width)[0] for p in paths]


def verified_matches(kp1: np.ndarray, kp2: np.ndarray, pairs: np.ndarray) -> int:
    """How many matches a RANSAC fundamental matrix keeps (0 below the eight-point minimum)."""
    if len(pairs) < MIN_VERIFY_MATCHES:
        return 0
    p1 = np.ascontiguousarray(kp1[pairs[:, 0]], np.float64)
    p2 = np.ascontiguousarray(kp2[pairs[:, 1]], np.float64)
    _, mask = cv2.findFundamentalMat(p1, p2, cv2.FM_RANSAC, FUNDAMENTAL_RANSAC_PX, 0.999)
    return 0 if mask is None else int(mask.sum())


def match_statistics(features: Dict[int, Features]) -> Tuple[float, float]:
    """(mean MNN matches, mean verified matches) over consecutive frame indices both present."""
    counts, verified = [], []
    for k in sorted(features):
        if k + 1 in features:
            a, b = features[k], features[k + 1]
            m = match_descriptors(a.descriptors, b.descriptors)
            counts.append(len(m))
            verified.append(verified_matches(a.keypoints, b.keypoints, m.pairs))
    if not counts:
        return 0.0, 0.0
    return float(np.mean(counts)), float(np.mean(verified))


@dataclass
class _Samples:
    """Raw timings of one placement, accumulated over rounds."""

    stage: Dict[str, List[float]] = field(default_factory=dict)
    serial: List[float] = field(default_factory=list)
    stream: List[float] = field(default_factory=list)
    rounds: List[Dict[str, float]] = field(default_factory=list)
    serial_passes: List[float] = field(default_factory=list)
    stream_passes: List[float] = field(default_factory=list)
    features: Dict[int, Features] = field(default_factory=dict)
    identical: bool = True
    paced_late: int = 0


def _stage_times(feats: Features) -> Dict[str, float]:
    t = feats.timings
    post = t["total"] - t["preprocess"] - t["backend"]
    return {
        "preprocess": t["preprocess"],
        "backend": t["backend"],
        "softmax": t["softmax"],
        "rest": t["nms"] + t["descriptors"],
        "post": post,
        "stage1": t["preprocess"] + t["backend"],
    }


def _serial_pass(sp: SuperPoint, frames: List[np.ndarray], order: List[int], samples: _Samples) -> Dict[str, float]:
    walls, stages = [], []
    t_pass = time.perf_counter()
    for k in order:
        t0 = time.perf_counter()
        feats = sp.detect(frames[k])
        walls.append(time.perf_counter() - t0)
        stages.append(_stage_times(feats))
        samples.features.setdefault(k, feats)
    samples.serial_passes.append(len(order) / (time.perf_counter() - t_pass))
    samples.serial.extend(walls)
    for s in stages:
        for key, value in s.items():
            samples.stage.setdefault(key, []).append(value)
    return {
        "serial": statistics.median(walls),
        "stage1": statistics.median(s["stage1"] for s in stages),
        "post": statistics.median(s["post"] for s in stages),
    }


def _stream_pass(sp: SuperPoint, frames: List[np.ndarray], order: List[int], samples: _Samples) -> Dict[str, float]:
    stamps, stages = [], []
    t_pass = time.perf_counter()
    for k, feats in zip(order, sp.stream(frames[k] for k in order)):
        stamps.append(time.perf_counter())
        stages.append(_stage_times(feats))
        reference = samples.features.get(k)
        if reference is not None and not (
            np.array_equal(reference.keypoints, feats.keypoints)
            and np.array_equal(reference.descriptors, feats.descriptors)
        ):
            samples.identical = False
    samples.stream_passes.append(len(order) / (stamps[-1] - t_pass))
    intervals = np.diff(stamps).tolist() if len(stamps) > 1 else [stamps[0] - t_pass]
    samples.stream.extend(intervals)
    return {
        "stream": statistics.median(intervals),
        "stage1": statistics.median(s["stage1"] for s in stages),
        "post": statistics.median(s["post"] for s in stages),
    }


def _summarise(placement: str, samples: _Samples) -> PlacementResult:
    med = {k: statistics.median(v) for k, v in samples.stage.items()}
    per_round = {k: statistics.median(r[k] for r in samples.rounds) for k in samples.rounds[0]}
    matches, verified = match_statistics(samples.features)
    feats = list(samples.features.values())
    return PlacementResult(
        placement=placement,
        preprocess_ms=1e3 * med["preprocess"],
        backend_ms=1e3 * med["backend"],
        softmax_ms=1e3 * med["softmax"],
        rest_ms=1e3 * med["rest"],
        post_ms=1e3 * med["post"],
        end_to_end_ms=1e3 * statistics.median(samples.serial),
        serial_fps=per_round["serial_fps"],
        stream_fps=per_round["stream_fps"],
        bound_fps=per_round["bound_fps"],
        stream_ratio=per_round["stream_ratio"],
        stream_speedup=per_round["stream_speedup"],
        stream_efficiency=per_round["stream_efficiency"],
        stream_ratio_rounds=[r["stream_ratio"] for r in samples.rounds],
        stream_speedup_rounds=[r["stream_speedup"] for r in samples.rounds],
        serial_fps_rounds=[r["serial_fps"] for r in samples.rounds],
        serial_pass_fps=statistics.median(samples.serial_passes),
        stream_pass_fps=statistics.median(samples.stream_passes),
        keypoints=float(np.mean([len(f) for f in feats])),
        matches=matches,
        verified_matches=verified,
        cells_evaluated=float(np.mean([f.cells_evaluated for f in feats])),
        stream_identical=samples.identical,
        frames_timed=len(samples.serial),
        paced_late=samples.paced_late,
    )


def bench_size(
    make_pipeline: Callable[[str], SuperPoint],
    frames: List[np.ndarray],
    placements: Sequence[str],
    rounds: int = 5,
    warmup: int = 1,
    min_pass_s: float = 2.0,
    min_frames: int = 3,
    progress: Optional[tqdm] = None,
) -> Tuple[int, Dict[str, PlacementResult]]:
    """(frames per pass, {placement: result}) for frames already fitted to one size.

    ``make_pipeline(placement)`` gives the SuperPoint to time. A pass covers the frames in order
    (cycling if a pass is longer), at least ``min_frames`` of them and at least ``min_pass_s``
    seconds judged from the warm-up; every round runs a serial and a streamed pass per placement
    on the next window of frames. A paced backend (``runtime/paced.py``) first runs every
    frame once, so that the timed passes only replay.
    """
    pipelines = {p: make_pipeline(p) for p in placements}
    per_frame = 0.0
    filled = set()  # a paced backend shared by the placements is filled with every frame's outputs once
    for sp in pipelines.values():
        if isinstance(sp.backend, PacedBackend) and id(sp.backend) not in filled:
            filled.add(id(sp.backend))
            for frame in frames:
                sp.detect(frame)
            sp.backend.reset_counters()
        for k in range(max(1, warmup)):
            t0 = time.perf_counter()
            sp.detect(frames[k % len(frames)])
            per_frame = max(per_frame, time.perf_counter() - t0)
        for _ in sp.stream(frames[:2]):
            pass
    length = max(min_frames, math.ceil(min_pass_s / max(per_frame, 1e-6)))
    samples = {p: _Samples() for p in placements}
    for round_index in range(rounds):
        order = [(round_index * length + k) % len(frames) for k in range(length)]
        for placement, sp in pipelines.items():
            s = samples[placement]
            missed = _paced_misses(sp)
            if round_index % 2:
                stream = _stream_pass(sp, frames, order, s)
                serial = _serial_pass(sp, frames, order, s)
            else:
                serial = _serial_pass(sp, frames, order, s)
                stream = _stream_pass(sp, frames, order, s)
            s.paced_late += _paced_misses(sp) - missed
            bound = 1.0 / max(serial["stage1"], serial["post"])
            s.rounds.append(
                {
                    "serial_fps": 1.0 / serial["serial"],
                    "stream_fps": 1.0 / stream["stream"],
                    "bound_fps": bound,
                    "stream_ratio": 1.0 / (stream["stream"] * bound),
                    "stream_speedup": serial["serial"] / stream["stream"],
                    "stream_efficiency": max(stream["stage1"], stream["post"]) / stream["stream"],
                }
            )
            if progress is not None:
                progress.update(1)
    return length, {p: _summarise(p, samples[p]) for p in placements}


def _paced_misses(sp: SuperPoint) -> int:
    """Calls of a paced backend so far that missed its replay or its pace (0 for a backend that is not paced);
    a backend shared by the placements counts for all of them, so each pass takes the difference."""
    return sp.backend.misses + sp.backend.late if isinstance(sp.backend, PacedBackend) else 0


def bench_backend(
    name: str,
    model: Optional[PathLike],
    size: Tuple[int, int],
    threads: Optional[int],
    weights: Optional[PathLike] = None,
    pace_s: Optional[float] = None,
):
    """``_bench_backend``, wrapped in a PacedBackend holding each call ``pace_s`` seconds if given."""
    backend = _bench_backend(name, model, size, threads, weights)
    return backend if pace_s is None else PacedBackend(backend, pace_s)


def _bench_backend(
    name: str,
    model: Optional[PathLike],
    size: Tuple[int, int],
    threads: Optional[int],
    weights: Optional[PathLike] = None,
):
    """The backend for one size, shared by every placement: the INT8 emulation of ``model`` re-targeted to the size,
    an FP32 ONNX model, or any backend ``make_backend`` knows (the DPU on the board), where a model
    path may hold ``{height}`` and ``{width}`` to name one model per size."""
    if name == "int8":
        from ..quantize.resize import resize_model
        from ..runtime.emulation import EmulationBackend

        return EmulationBackend(resize_model(model, *size), threads=threads)
    path = str(model).format(height=size[0], width=size[1]) if model is not None else None
    if name == "onnx":
        from ..runtime.backends import OnnxBackend

        return OnnxBackend(model=path, weights=weights, threads=threads)
    from ..runtime.backends import make_backend

    return make_backend(name, weights=weights, model=path)


def run_softmax_bench(
    frame_folders: Sequence[PathLike],
    backend: str = "int8",
    model: Optional[PathLike] = None,
    sizes: Sequence[Tuple[int, int]] = tuple((h, w) for h, w, _ in PAPER_SIZES),
    placements: Sequence[str] = PLACEMENTS,
    rounds: int = 5,
    warmup: int = 1,
    threads: Optional[int] = None,
    max_frames: Optional[int] = 20,
    min_pass_s: float = 2.0,
    min_frames: int = 3,
    weights: Optional[PathLike] = None,
    progress: bool = True,
    pace: Optional[str] = None,
) -> SoftmaxBench:
    """The whole benchmark: every size on the frame folder that fits it, every placement; with ``pace``
    ("paper" or milliseconds) the backend's outputs are replayed at that stage time (see the module
    docstring)."""
    unknown = [p for p in placements if PLACEMENT_ALIASES.get(p, p) not in PLACEMENTS]
    placements = [placement_name(p) for p in placements if p not in unknown]
    if unknown or not placements:
        raise ConfigError(f"placements must be among {PLACEMENTS}, got {list(placements)}")
    if rounds < 1 or warmup < 0:
        raise ConfigError(f"rounds must be >= 1 and warmup >= 0, got {rounds} and {warmup}")
    if backend == "int8" and model is None:
        raise ConfigError(
            "the int8 backend needs the INT8 QDQ model to re-target (--model MODEL_int8.onnx, "
            "made by `superpoint-dpu quantize`)"
        )
    folders = [Path(f) for f in frame_folders]
    if not folders:
        raise ConfigError("give at least one folder of consecutive frames (--frames DIR)")
    threads = bench_threads() if threads is None else threads
    paces = {(h, w): None if pace is None else paced_stage_s(pace, h, w, PAPER_TABLE_II) for h, w in sizes}
    datasets = {(h, w): d for h, w, d in PAPER_SIZES}
    results = []
    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # the post-processing gets one core; the backend the others
    bar = tqdm(total=len(sizes) * rounds * len(placements), desc="bench softmax", unit="pass", disable=not progress)
    try:
        for height, width in sizes:
            _, _, run_h, run_w = crop_window(height, width)
            folder = pick_folder(folders, height, width)
            frames = load_frames(folder, height, width, max_frames)
            bar.set_postfix_str(f"{width}x{height}")

            shared = bench_backend(backend, model, (run_h, run_w), threads, weights, paces[height, width])

            def make(placement: str) -> SuperPoint:
                return SuperPoint(shared, softmax=placement)

            length, by_placement = bench_size(make, frames, placements, rounds, warmup, min_pass_s, min_frames, bar)
            pace_ms = None if paces[height, width] is None else 1e3 * paces[height, width]
            results.append(
                SizeResult(
                    height,
                    width,
                    run_h,
                    run_w,
                    datasets.get((height, width), folder.name),
                    str(folder),
                    len(frames),
                    length,
                    by_placement,
                    pace_ms,
                )
            )
    finally:
        cv2.setNumThreads(cv_threads)
        bar.close()
    return SoftmaxBench(
        backend,
        "" if model is None else str(model),
        threads,
        rounds,
        warmup,
        os.cpu_count() or 1,
        results,
        "" if pace is None else str(pace),
    )


def _fps(value: float) -> str:
    return f"{value:.3g}" if value < 100 else f"{value:.0f}"


def _size_label(s: SizeResult) -> str:
    label = f"{s.width}×{s.height}"
    return (
        label if (s.run_height, s.run_width) == (s.height, s.width) else f"{label} (run {s.run_width}×{s.run_height})"
    )


def format_tables(bench: SoftmaxBench) -> str:
    """Markdown: the paper's Table II (FPS and matches per placement) and Table III (stage times)."""
    placements = list(bench.sizes[0].placements) if bench.sizes else []
    head = (
        "| size (W×H) | dataset | "
        + " | ".join(f"{p} FPS serial | {p} FPS stream | {p} matches | {p} verified" for p in placements)
        + " |"
    )
    paced = (
        f", outputs replayed at a paced stage time ({'the paper' if bench.pace == 'paper' else bench.pace + ' ms'})"
        if bench.pace
        else ""
    )
    lines = [
        f"Softmax placement, backend {bench.backend} ({bench.threads} intra-op thread(s), "
        f"{bench.cpu_count} CPUs){paced}, median of {bench.rounds} rounds after warm-up",
        "",
        head,
        "|" + "---|" * (2 + 4 * len(placements)),
    ]
    for s in bench.sizes:
        cells = []
        for p in placements:
            r = s.placements[p]
            cells += [_fps(r.serial_fps), _fps(r.stream_fps), f"{r.matches:.1f}", f"{r.verified_matches:.1f}"]
        lines.append(f"| {_size_label(s)} | {s.dataset} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "| size (W×H) | placement | inference ms | softmax ms | rest ms | end-to-end ms | serial FPS | "
        "stream FPS | bound FPS | stream / bound | stream / serial (rounds) | gain ceiling | serial spread | "
        "overlap efficiency | cells evaluated |",
        "|" + "---|" * 15,
    ]
    for s in bench.sizes:
        for p in placements:
            r = s.placements[p]
            where = ""
            if s.paced_ms is not None:
                where += f", paced {s.paced_ms:.2f} ms" + (f", {r.paced_late} late" if r.paced_late else "")
            rounds = r.stream_speedup_rounds
            lines.append(
                f"| {_size_label(s)} | {p}{where} | {r.preprocess_ms + r.backend_ms:.2f} | "
                f"{r.softmax_ms:.2f} | {r.rest_ms:.2f} | {r.end_to_end_ms:.2f} | {_fps(r.serial_fps)} | "
                f"{_fps(r.stream_fps)} | {_fps(r.bound_fps)} | {r.stream_ratio:.3f} | {r.stream_speedup:.3f} "
                f"({min(rounds):.3f}–{max(rounds):.3f}) | {100 * r.stream_gain_ceiling:.1f} % | "
                f"{100 * r.serial_spread:.1f} % | {r.stream_efficiency:.3f} | {100 * r.cells_evaluated:.1f} % |"
            )
    lines += [
        "",
        "inference = preprocessing + backend; "
        "bound = 1 / max(inference, post-processing), stage times of the serial passes; overlap "
        "efficiency: the same against the stage times inside the streamed passes; matches: mutual "
        "nearest neighbours between consecutive frames; verified: RANSAC fundamental-matrix inliers "
        f"({FUNDAMENTAL_RANSAC_PX:g} px); stream / serial: median of the rounds (their range); gain "
        "ceiling: the most streaming can gain over serial, post / (inference + post); serial spread: "
        "(max - min) / median of the serial rounds, the timing noise between passes.",
        "",
        format_stream_summary(bench),
    ]
    return "\n".join(lines)


def format_stream_summary(bench: SoftmaxBench) -> str:
    """One paragraph: streaming against the bound and against serial over all cells, and whether the
    cells where streaming measured below serial lie within the timing noise."""
    rows = [r for s in bench.sizes for r in s.placements.values()]
    if not rows:
        return ""
    ratios = [r.stream_ratio for r in rows]
    speedups = [x for r in rows for x in r.stream_speedup_rounds]
    below = [r for r in rows if r.stream_speedup < 1.0]
    beyond_noise = [r for r in below if 1.0 - r.stream_speedup > r.serial_spread]
    text = (
        f"Streaming over {len(rows)} cells: stream / bound {min(ratios):.3f}–{max(ratios):.3f}; stream / "
        f"serial median {statistics.median(r.stream_speedup for r in rows):.3f}, {len(rows) - len(below)} of "
        f"{len(rows)} cells at or above 1, {sum(x >= 1.0 for x in speedups)} of {len(speedups)} rounds; gain "
        f"ceiling {100 * min(r.stream_gain_ceiling for r in rows):.1f}–"
        f"{100 * max(r.stream_gain_ceiling for r in rows):.1f} %, serial spread "
        f"{100 * min(r.serial_spread for r in rows):.1f}–{100 * max(r.serial_spread for r in rows):.1f} %."
    )
    if below:
        text += (
            f" Of the {len(below)} cells below 1, {len(beyond_noise)} fall short by more than their serial "
            f"spread"
            + (
                ": " + ", ".join(f"{r.placement} {r.stream_speedup:.3f}" for r in beyond_noise)
                if beyond_noise
                else "; the others are within the timing noise"
            )
            + "."
        )
    return text


def format_paper_comparison(bench: SoftmaxBench) -> str:
    """Markdown: the paper's KV260 FPS and matches per size next to this run's, and what streaming makes of the
    paper's own stage times (Table III: the PS softmax hidden behind the DPU)."""
    lines = [
        "| size (W×H) | paper PS FPS | paper DPU-softmax FPS | paper matches PS / DPU | ours ps serial / stream "
        "FPS | ours matches ps / ps-int8 |",
        "|---|---|---|---|---|---|",
    ]
    for s in bench.sizes:
        paper = PAPER_TABLE_II.get((s.height, s.width))
        ps, dpu = s.placements.get("ps"), s.placements.get("ps-int8")
        ours = f"{_fps(ps.serial_fps)} / {_fps(ps.stream_fps)}" if ps else "-"
        matches = f"{ps.matches:.1f} / {dpu.matches:.1f}" if ps and dpu else "-"
        if paper:
            lines.append(
                f"| {_size_label(s)} | {paper[0]:g} | {paper[2]:g} | {paper[1]:g} / {paper[3]:g} | {ours} | {matches} |"
            )
        else:
            lines.append(f"| {_size_label(s)} | - | - | - | {ours} | {matches} |")
    t = PAPER_TABLE_III
    serial = 1e3 / t["ps_end_to_end_ms"]
    streamed = 1e3 / max(t["ps_inference_ms"], t["ps_softmax_ms"])
    lines += [
        "",
        f"Paper, 416×128 (Table III): PS softmax serial {t['ps_inference_ms']} + {t['ps_softmax_ms']} ms = "
        f"{serial:.1f} FPS; streamed, the bound is 1 / max({t['ps_inference_ms']}, {t['ps_softmax_ms']}) ms "
        f"= {streamed:.1f} FPS, against {1e3 / t['dpu_end_to_end_ms']:.1f} FPS for the DPU softmax: "
        "PS-softmax accuracy at DPU-softmax speed. The paper's matches come from SuperGlue and MagicLeap "
        "weights, ours from mutual nearest neighbours and the default weights.",
    ]
    return "\n".join(lines)
