"""The post-processing of MagicLeap's ``demo_superpoint.py`` (``SuperPointFrontend.run`` after the network), with
the original's implementation choices, as the honest baseline of ``bench postprocess``.

Written here from reading the original (github:magicleap/SuperPointPretrainedNetwork, whose licence is
non-commercial: nothing of it is copied or shipped). Its choices: a dense float32 numpy softmax over the 65
channels with 1e-5 added to the denominator; the heatmap built by reshape/transpose; ``np.where`` for the
threshold; its grid NMS (points sorted by confidence, a Python loop over them that zeroes a (2r+1)² window of an
integer grid); a sort by confidence; border removal; descriptors by ``torch.nn.functional.grid_sample`` with its
default arguments on the coarse map, then L2 normalisation; no top-k. Without torch the descriptors are the same
bilinear sample in numpy (``grid_sample``'s default ``align_corners=False`` mapping, zeros outside the map).

``load_original(path)`` loads a user's own copy of the real file at run time, for the bench's ``--original``.
"""

import importlib.util
from pathlib import Path
from typing import Callable, Tuple

import numpy as np

from ..core.contract import CELL, DEFAULT_BORDER, DEFAULT_NMS_RADIUS, DEFAULT_THRESHOLD
from ..core.errors import ConfigError


def _grid_nms(points: np.ndarray, height: int, width: int, radius: int) -> np.ndarray:
    """Columns of ``points`` (3xN: x, y, confidence) kept by the original's grid NMS, by confidence."""
    order = np.argsort(-points[2])
    ordered = points[:, order]
    xy = ordered[:2].round().astype(int)
    if xy.shape[1] < 2:
        return ordered
    grid = np.zeros((height, width), int)
    index = np.zeros((height, width), int)
    for i in range(xy.shape[1]):  # the original fills the grid point by point too
        grid[xy[1, i], xy[0, i]] = 1
        index[xy[1, i], xy[0, i]] = i
    grid = np.pad(grid, ((radius, radius), (radius, radius)), mode="constant")
    for x, y in xy.T:
        if grid[y + radius, x + radius] == 1:
            grid[y : y + 2 * radius + 1, x : x + 2 * radius + 1] = 0
            grid[y + radius, x + radius] = -1
    keep_y, keep_x = np.where(grid == -1)
    kept = ordered[:, index[keep_y - radius, keep_x - radius]]
    return kept[:, np.argsort(-kept[2])]


def _bilinear(desc: np.ndarray, xy: np.ndarray, height: int, width: int) -> np.ndarray:
    """[D, N] samples of desc [D, Hc, Wc] at pixels xy [2, N], as grid_sample(align_corners=False) with zeros."""
    d, hc, wc = desc.shape
    gx = xy[0] / (width / 2.0) - 1.0
    gy = xy[1] / (height / 2.0) - 1.0
    fx, fy = ((gx + 1) * wc - 1) / 2, ((gy + 1) * hc - 1) / 2
    x0, y0 = np.floor(fx).astype(int), np.floor(fy).astype(int)
    out = np.zeros((d, xy.shape[1]), np.float32)
    for dx in (0, 1):
        for dy in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            w = (1 - np.abs(fx - xi)) * (1 - np.abs(fy - yi))
            inside = (xi >= 0) & (xi < wc) & (yi >= 0) & (yi < hc)
            out[:, inside] += desc[:, yi[inside], xi[inside]] * w[inside].astype(np.float32)
    return out


def original_like(
    semi: np.ndarray,
    desc: np.ndarray,
    threshold: float = DEFAULT_THRESHOLD,
    radius: int = DEFAULT_NMS_RADIUS,
    border: int = DEFAULT_BORDER,
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(keypoints [N, 2] (x, y), scores [N], descriptors [N, 256]) from float heads in the network's own layout,
    CHW [65/256, Hc, Wc], the descriptors L2-normalised per cell, as the original's network hands them over
    (``chw`` makes them from our NHWC raw heads, outside any timing)."""
    hc, wc = semi.shape[1:]
    height, width = hc * CELL, wc * CELL
    dense = np.exp(semi)
    dense = dense / (np.sum(dense, axis=0) + 0.00001)
    heatmap = dense[:-1].transpose(1, 2, 0).reshape(hc, wc, CELL, CELL).transpose(0, 2, 1, 3)
    heatmap = heatmap.reshape(height, width)
    ys, xs = np.where(heatmap >= threshold)
    if len(xs) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, desc.shape[-1]), np.float32)
    points = np.stack([xs, ys, heatmap[ys, xs]]).astype(np.float64)
    points = _grid_nms(points, height, width, radius)
    outside = (
        (points[0] < border) | (points[0] >= width - border) | (points[1] < border) | (points[1] >= height - border)
    )
    points = points[:, ~outside]
    coarse = desc
    try:
        import torch
    except ImportError:
        sampled = _bilinear(coarse, points[:2], height, width)
    else:
        grid = torch.from_numpy(points[:2].copy())
        grid[0] = grid[0] / (float(width) / 2.0) - 1.0
        grid[1] = grid[1] / (float(height) / 2.0) - 1.0
        grid = grid.transpose(0, 1).contiguous().view(1, 1, -1, 2).float()
        with torch.no_grad():
            sampled = (
                torch.nn.functional.grid_sample(torch.from_numpy(coarse)[None], grid, align_corners=False)
                .numpy()
                .reshape(coarse.shape[0], -1)
            )
    sampled = sampled / np.linalg.norm(sampled, axis=0)[None]
    return points[:2].T.astype(np.float32), points[2].astype(np.float32), sampled.T.astype(np.float32)


def chw(heads: np.ndarray, normalise: bool = False) -> np.ndarray:
    """NHWC [Hc, Wc, C] -> contiguous float32 CHW [C, Hc, Wc], the layout the original's network gives; with
    ``normalise`` each cell's vector L2-normalised, as the original network's descriptor head ends."""
    out = np.ascontiguousarray(np.transpose(heads, (2, 0, 1)), np.float32)
    if normalise:
        out /= np.linalg.norm(out, axis=0, keepdims=True)
    return out


def load_original(path, semi: np.ndarray, desc: np.ndarray) -> Callable[[], Tuple[np.ndarray, np.ndarray]]:
    """A function running the real ``SuperPointFrontend.run`` of the user's ``demo_superpoint.py`` on these NHWC
    float heads (its network replaced by one that returns them): () -> (pts 3xN, desc 256xN)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(
            f"--original {path} does not exist; give the demo_superpoint.py of a checkout of "
            "github:magicleap/SuperPointPretrainedNetwork"
        )
    import torch

    spec = importlib.util.spec_from_file_location("_magicleap_demo_superpoint", str(path))
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
        frontend_class = module.SuperPointFrontend
    except Exception as exc:
        raise ConfigError(f"--original {path} is not MagicLeap's demo_superpoint.py ({type(exc).__name__}: {exc})")
    heads = (
        torch.from_numpy(np.ascontiguousarray(np.transpose(semi, (2, 0, 1))))[None],
        torch.from_numpy(np.ascontiguousarray(np.transpose(desc, (2, 0, 1))))[None],
    )

    class Heads:
        def forward(self, _):
            return heads

    frontend = frontend_class.__new__(frontend_class)  # its __init__ loads weights; the heads are given instead
    frontend.name, frontend.cuda, frontend.net = "SuperPoint", False, Heads()
    frontend.nms_dist, frontend.conf_thresh, frontend.nn_thresh = DEFAULT_NMS_RADIUS, DEFAULT_THRESHOLD, 0.7
    frontend.cell, frontend.border_remove = CELL, DEFAULT_BORDER
    image = np.zeros((semi.shape[0] * CELL, semi.shape[1] * CELL), np.float32)

    def run():
        pts, described, _ = frontend.run(image)
        return pts, described

    return run
