"""The demo: default weights, the bundled boat pair with its ground truth, detection, matching,
a printed table and a picture of the matches; FP32 (torch, onnx) and INT8 (DPU emulation, with
the softmax on the PS and "on the DPU") side by side.

The INT8 model is the default one (quantize/default_model.py): for the default weights the shipped QAT model,
re-targeted to the pair's size; for other weights PTQ's default recipe, quantised once on the bundled TUM frames
(never on the evaluated pair). Both are cached."""

from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
from tqdm import tqdm

from ..core.artifacts import sample_path
from ..core.io import read_image, write_image_atomic, write_json_atomic
from ..quantize.default_model import default_int8_model
from ..runtime.matching import match_descriptors
from ..runtime.pipeline import SuperPoint
from .drawing import draw_matches
from .homography import match_errors, read_homography
from .hpatches import list_pairs

RUNS = (
    ("torch", "ps"),
    ("onnx", "ps"),
    ("onnx", "ps-sparse"),
    ("int8", "ps"),
    ("int8", "ps-sparse"),
    ("int8", "ps-int8"),
)


def match_pair(sp: SuperPoint, image1, image2, h: Optional[np.ndarray]) -> Dict:
    """Detect in both images, MNN-match, and score against the homography when given."""
    f1, f2 = sp.detect(image1), sp.detect(image2)
    matches = match_descriptors(f1.descriptors, f2.descriptors)
    row = {
        "keypoints": [len(f1), len(f2)],
        "matches": len(matches),
        "features": (f1, f2),
        "pairs": matches.pairs,
        "timings_ms": {k: 1e3 * (f1.timings[k] + f2.timings[k]) / 2 for k in f1.timings},
        "cells_evaluated": (f1.cells_evaluated + f2.cells_evaluated) / 2,
    }
    if h is not None:
        errors = match_errors(f1.keypoints, f2.keypoints, matches.pairs, h)
        row["errors"] = errors
        for t in (1, 3):
            row[f"precision@{t}px"] = float(np.mean(errors <= t)) if len(errors) else 0.0
    return row


def run_demo(pair_dir=None, out_dir="out/demo", weights=None, progress: bool = True) -> Dict:
    """Run every backend/placement of RUNS on the pair; write demo.json and matches.png to out_dir."""
    folder = Path(pair_dir) if pair_dir else sample_path("boat_gf")
    _, path1, path2, h_path = list_pairs(folder)[0]
    image1, image2, h = read_image(path1), read_image(path2), read_homography(h_path)
    rows: List[Dict] = []
    backends = {}
    size = (image1.shape[0] - image1.shape[0] % 8, image1.shape[1] - image1.shape[1] % 8)
    for backend, softmax in tqdm(RUNS, desc="demo", unit="run", disable=not progress):
        if backend == "int8" and backend not in backends:
            from ..runtime.emulation import EmulationBackend

            backends[backend] = EmulationBackend(default_int8_model(weights, *size))
        elif backend not in backends:
            backends[backend] = SuperPoint(backend, weights=weights).backend
        sp = SuperPoint(backends[backend], softmax=softmax)
        sp.detect(image1)  # warm-up: first-call costs (ONNX export, allocations) are not the steady state
        row = match_pair(sp, image1, image2, h)
        row.update(backend=backend, softmax=softmax)
        rows.append(row)
    out = Path(out_dir)
    first = rows[0]
    f1, f2 = first["features"]
    correct = first["errors"] <= 3.0
    title = (
        f"{first['backend']} backend, softmax {first['softmax']}: {len(first['pairs'])} mutual-nearest-neighbour "
        f"matches of {folder.name}"
    )
    picture = write_image_atomic(
        out / "matches.png",
        draw_matches(image1, image2, f1.keypoints, f2.keypoints, first["pairs"], correct, title),
    )
    weights_info = getattr(backends["torch"], "weights", None)
    summary = {
        "pair": str(folder),
        "weights": None
        if weights_info is None
        else {"path": weights_info.path, "sha256": weights_info.sha256, "layout": weights_info.layout},
        "runs": [{k: v for k, v in r.items() if k not in ("features", "pairs", "errors")} for r in rows],
        "picture": str(picture),
    }
    write_json_atomic(out / "demo.json", summary)
    return summary


def format_demo(summary: Dict) -> str:
    stages = ("preprocess", "backend", "softmax", "nms", "descriptors", "total")
    head = (
        f"{'backend':<7} {'softmax':<10} {'keypoints':>11} {'matches':>7} {'prec@1px':>8} {'prec@3px':>8}  "
        + " ".join(f"{s:>11}" for s in stages)
        + "   (ms per image)"
    )
    lines = [f"pair: {summary['pair']}", head]
    for r in summary["runs"]:
        kp = f"{r['keypoints'][0]}/{r['keypoints'][1]}"
        p1, p3 = r.get("precision@1px", float("nan")), r.get("precision@3px", float("nan"))
        lines.append(
            f"{r['backend']:<7} {r['softmax']:<10} {kp:>11} {r['matches']:>7} {p1:>8.3f} {p3:>8.3f}  "
            + " ".join(f"{r['timings_ms'][s]:>11.2f}" for s in stages)
        )
    lines.append(f"matches drawn in {summary['picture']} (green: within 3 px of the ground truth, red: not)")
    return "\n".join(lines)
