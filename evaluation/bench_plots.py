"""Figures of the benchmarks (Agg backend, PNG written atomically); matplotlib is imported inside."""

from pathlib import Path

import numpy as np

from ..core.pathlike import PathLike
from .plots import pyplot, save_figure
from .softmax_bench import SoftmaxBench


def plot_softmax_bench(bench: SoftmaxBench, path: PathLike) -> Path:
    """Two panels over the input sizes: throughput per placement against the pixel count (serial
    dashed, streamed solid, the 1 / max(stage) bound dotted; log-log) and the average matches between
    consecutive frames (all and RANSAC-verified)."""
    plt = pyplot()
    sizes = sorted(bench.sizes, key=lambda s: s.run_width * s.run_height)
    labels = [f"{s.run_width}×{s.run_height}" for s in sizes]
    placements = list(sizes[0].placements) if sizes else []
    x = np.arange(len(sizes))
    pixels = [s.run_width * s.run_height for s in sizes]
    figure, (fps_ax, match_ax) = plt.subplots(1, 2, figsize=(12, 4.5))
    for i, p in enumerate(placements):
        colour = f"C{i}"
        rows = [s.placements[p] for s in sizes]
        fps_ax.plot(pixels, [r.stream_fps for r in rows], "o-", color=colour, label=f"{p} stream")
        fps_ax.plot(pixels, [r.serial_fps for r in rows], "s--", color=colour, label=f"{p} serial")
        fps_ax.plot(pixels, [r.bound_fps for r in rows], ":", color=colour, label=f"{p} 1/max(stage)")
        width = 0.8 / max(1, len(placements))
        offset = (i - (len(placements) - 1) / 2) * width
        match_ax.bar(x + offset, [r.matches for r in rows], width, color=colour, alpha=0.35, label=f"{p} matches")
        match_ax.bar(x + offset, [r.verified_matches for r in rows], width, color=colour, label=f"{p} verified")
    fps_ax.set_xscale("log")
    fps_ax.set_yscale("log")
    fps_ax.set_ylabel("frames per second")
    paced = f", replayed at pace {bench.pace}" if bench.pace else ""
    fps_ax.set_title(f"throughput, backend {bench.backend} ({bench.threads} thread(s)){paced}")
    fps_ax.set_xticks(pixels)
    fps_ax.set_xticklabels(labels, rotation=30)
    fps_ax.minorticks_off()
    match_ax.set_ylabel("matches between consecutive frames")
    match_ax.set_title("mutual nearest neighbours / fundamental-matrix inliers")
    match_ax.set_xticks(x)
    match_ax.set_xticklabels(labels, rotation=30)
    for ax in (fps_ax, match_ax):
        ax.set_xlabel("input size as run (W×H)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    figure.tight_layout()
    return save_figure(figure, path)
