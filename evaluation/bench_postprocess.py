"""Benchmark of the post-processing against the original demo's, in the same run.

Real network outputs (default weights, a real image) are post-processed over and over by the original demo's
implementation choices (evaluation/original_like.py: the baseline the speed-ups are against), by the real
``SuperPointFrontend`` of a user's own ``demo_superpoint.py`` when given (``original``), by the clarity reference
of the tests (runtime/reference.py, float64 with a Python loop per point), and by ``ps`` and ``ps-sparse``, in
alternating rounds so that machine noise hits all alike; medians after warm-up, single-threaded OpenCV and torch.
Where numba is installed, ``ps`` and ``ps-sparse`` run the compiled kernels, and the numpy path of each is timed
beside them ("ps (numpy)", "ps-sparse (numpy)").
"""

import statistics
import time
from dataclasses import asdict, dataclass
from typing import Dict, List

import cv2
import numpy as np
from tqdm import tqdm

from ..core.contract import PostprocessConfig
from ..core.tensors import dequantize
from ..runtime.compiled import kernels
from ..runtime.postprocess import postprocess
from ..runtime.reference import reference_postprocess
from .original_like import chw, load_original, original_like


@dataclass
class BenchResult:
    image: str
    tensors: str
    height: int
    width: int
    repeats: int
    keypoints: int
    cells_evaluated: float
    median_ms: Dict[str, float]
    stage_ms: Dict[str, Dict[str, float]]
    speedup: Dict[str, float]
    identical: Dict[str, bool]
    speedup_vs_original: Dict[str, float]
    same_keypoints_as_original: Dict[str, str]
    path: str

    def to_dict(self):
        return asdict(self)


def network_outputs(image_path, height: int, width: int, weights=None, int8_model=None):
    """(NHWC raw heads, fix points) on ``image_path`` fitted to HxW: torch FP32, or with
    ``int8_model`` the int8 tensors of the DPU emulation (at that model's size)."""
    from ..core.io import read_image
    from ..runtime.preprocess import fit_to_size, float_input, preprocess, quantize_input

    if int8_model is not None:
        from ..runtime.emulation import EmulationBackend

        backend = EmulationBackend(int8_model)
        image, _ = fit_to_size(read_image(image_path), *backend.fixed_size)
        outputs = backend.run(quantize_input(preprocess(image).image, backend.input.fix_point))
        return outputs, {role: info.fix_point for role, info in backend.outputs.items()}
    from ..runtime.backends import TorchBackend

    image, _ = fit_to_size(read_image(image_path), height, width)
    return TorchBackend(weights).run(float_input(preprocess(image).image)), {}


def run_bench(
    outputs,
    image_name: str,
    repeats: int = 10,
    rounds: int = 5,
    warmup: int = 2,
    max_keypoints: int = 1000,
    fix_points=None,
    original=None,
) -> BenchResult:
    """Time reference, ps and ps-sparse on the same outputs; check that they agree.

    Each round runs every implementation ``warmup + repeats`` times in a row (the first
    ``warmup`` untimed); rounds alternate so that slow drifts of the machine hit all alike.
    """
    fix_points = fix_points or {}
    # The reference works on float logits: int8 tensors are dequantised for it (outside the timing).
    semi, desc = (dequantize(outputs[r], fix_points.get(r)) for r in ("semi", "desc"))
    semi_chw, desc_chw = chw(semi[0]), chw(desc[0], normalise=True)  # the original network's output, untimed
    configs = {m: PostprocessConfig(softmax=m, max_keypoints=max_keypoints) for m in ("ps", "ps-sparse")}
    jit = kernels()
    variants = {m: (m, None) for m in configs}
    if jit is not None:
        variants.update({f"{m} (numpy)": (m, False) for m in configs})
    runs = {
        "original's choices": lambda: original_like(semi_chw, desc_chw),
        "reference": lambda: reference_postprocess(semi[0], desc[0], max_keypoints=max_keypoints),
    }
    for name, (mode, compiled) in variants.items():
        runs[name] = lambda mode=mode, compiled=compiled: postprocess(
            outputs, fix_points, configs[mode], compiled=compiled
        )
    if original is not None:
        runs["original"] = load_original(original, semi[0], desc[0])
    times: Dict[str, List[float]] = {k: [] for k in runs}
    stages: Dict[str, Dict[str, List[float]]] = {name: {} for name in variants}
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    torch_threads = _torch_threads(1)
    try:
        for _ in tqdm(range(rounds), desc="bench postprocess", unit="round"):
            for name, fn in runs.items():
                for i in range(warmup + repeats):
                    t0 = time.perf_counter()
                    result = fn()
                    elapsed = time.perf_counter() - t0
                    if i < warmup:
                        continue
                    times[name].append(elapsed)
                    for stage, value in result.timings.items() if name in stages else ():
                        stages[name].setdefault(stage, []).append(value)
    finally:
        cv2.setNumThreads(threads)
        _torch_threads(torch_threads)
    ref = runs["reference"]()
    dets = {name: runs[name]() for name in variants}
    identical = {
        name: bool(
            np.array_equal(d.keypoints, ref[0])
            and np.allclose(d.scores, ref[1], rtol=1e-5, atol=1e-7)
            and np.allclose(d.descriptors, ref[2], atol=1e-5)
        )
        for name, d in dets.items()
    }
    pairs = [("ps-sparse", "ps")] + [(f"{m} (numpy)", m) for m in configs if jit is not None]
    for a, b in pairs:
        identical[f"{a} == {b}"] = bool(
            np.array_equal(dets[a].keypoints, dets[b].keypoints) and np.array_equal(dets[a].scores, dets[b].scores)
        )
    median = {k: 1e3 * statistics.median(v) for k, v in times.items()}
    baselines = {"original's choices": runs["original's choices"]()[0]}
    if original is not None:
        baselines["original"] = runs["original"]()[0][:2].T.astype(np.float32)
    same = {f"{m} vs {b}": _same_points(dets[m].keypoints, kp) for m in variants for b, kp in baselines.items()}
    return BenchResult(
        image=image_name,
        tensors=str(outputs["semi"].dtype),
        height=int(semi.shape[1] * 8),
        width=int(semi.shape[2] * 8),
        repeats=repeats * rounds,
        keypoints=len(ref[0]),
        cells_evaluated=dets["ps-sparse"].cells_evaluated,
        median_ms=median,
        stage_ms={m: {s: 1e3 * statistics.median(v) for s, v in st.items()} for m, st in stages.items()},
        speedup={m: median["original's choices"] / median[m] for m in variants},
        identical=identical,
        speedup_vs_original={m: median["original"] / median[m] for m in variants} if original is not None else {},
        same_keypoints_as_original=same,
        path=_path(jit),
    )


def _path(jit) -> str:
    """Which post-processing ``ps`` and ``ps-sparse`` ran."""
    if jit is None:
        return "numpy and OpenCV (numba not installed, or SUPERPOINT_DPU_JIT=0)"
    import numba

    return f"compiled kernels (numba {numba.__version__}); the numpy path beside them as '(numpy)'"


def _torch_threads(count):
    """Set torch's intra-op threads (the original's grid_sample); the previous count, or None without torch."""
    try:
        import torch
    except ImportError:
        return None
    previous = torch.get_num_threads()
    if count is not None:
        torch.set_num_threads(count)
    return previous


def _same_points(ours: np.ndarray, theirs: np.ndarray) -> str:
    """ "identical" when both hold the same (x, y) set, else how many of each are not in the other."""
    a = {tuple(p) for p in np.round(ours).astype(int).tolist()}
    b = {tuple(p) for p in np.round(theirs).astype(int).tolist()}
    return "identical" if a == b else f"{len(a - b)} of ours / {len(b - a)} of theirs differ ({len(a)} / {len(b)})"


def format_table(result: BenchResult) -> str:
    base = result.median_ms["original's choices"]
    lines = [
        f"post-processing of {result.tensors} heads at {result.height}x{result.width}, {result.keypoints} keypoints, "
        f"median of {result.repeats} runs ({result.image}); speed-up against the original demo's choices",
        f"ps and ps-sparse: {result.path}",
        f"{'implementation':<20} {'median ms':>10} {'speed-up':>9}  softmax / nms / descriptors ms",
    ]
    for name in ("original", "original's choices", "reference"):
        if name in result.median_ms:
            lines.append(f"{name:<20} {result.median_ms[name]:>10.2f} {base / result.median_ms[name]:>8.1f}x")
    for m in result.stage_ms:
        st = result.stage_ms[m]
        versus = f"; {result.speedup_vs_original[m]:.1f}x the real original" if m in result.speedup_vs_original else ""
        lines.append(
            f"{m:<20} {result.median_ms[m]:>10.2f} {result.speedup[m]:>8.1f}x  "
            f"{st['softmax']:.2f} / {st['nms']:.2f} / {st['descriptors']:.2f}{versus}"
        )
    lines.append(
        f"softmax stage: ps-sparse {result.stage_ms['ps']['softmax'] / result.stage_ms['ps-sparse']['softmax']:.2f}x "
        f"faster than ps"
    )
    lines.append(
        f"ps-sparse evaluated {100 * result.cells_evaluated:.1f} % of the cells; identical results: "
        + ", ".join(f"{k}: {'yes' if v else 'NO'}" for k, v in result.identical.items())
    )
    lines.append(
        "keypoints against the original: "
        + ", ".join(f"{k}: {v}" for k, v in result.same_keypoints_as_original.items())
    )
    return "\n".join(lines)
