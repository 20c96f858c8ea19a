"""Pseudo ground truth by Homographic Adaptation (DeTone et al., 2018) with the float model.

For each image: draw random homographies, warp the image, run the float network, map each
detection heatmap back into the image, average over the warps that see each pixel, then
threshold and NMS (the runtime's) give the label points. A point the network finds only
from one viewpoint is averaged away; a repeatable one survives. Labels are cached in a
folder (one .npz per image plus labels.json with the settings), written atomically, and
reused when the settings, size, weights and image file are the same.
"""

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
from tqdm import tqdm

from ..core.artifacts import sha256_of
from ..core.contract import CELL, DEFAULT_BORDER, DEFAULT_NMS_RADIUS, DEFAULT_THRESHOLD
from ..core.errors import ConfigError
from ..core.io import write_bytes_atomic, write_json_atomic
from ..runtime.nms import nms


@dataclass(frozen=True)
class AdaptationConfig:
    """How many homographies and how strong; what counts as a label point."""

    num_homographies: int = 25  # the identity is always one of them
    scale: float = 0.2  # scaling about the centre in [1 - scale, 1 + scale]
    rotation_deg: float = 20.0  # rotation about the centre in [-r, r]
    perspective: float = 0.1  # each corner moved by up to this fraction of the image size
    translation: float = 0.1  # shift by up to this fraction of the image size
    threshold: float = DEFAULT_THRESHOLD
    nms_radius: int = DEFAULT_NMS_RADIUS
    border: int = DEFAULT_BORDER
    valid_margin: int = 3  # pixels of each warp's border whose detections are not counted
    batch: int = 8
    seed: int = 0

    def __post_init__(self):
        if self.num_homographies < 1:
            raise ConfigError(f"num_homographies must be >= 1 (the identity), got {self.num_homographies}")
        for name in ("scale", "perspective", "translation"):
            if not 0.0 <= getattr(self, name) < 0.5:
                raise ConfigError(f"{name} must lie in [0, 0.5), got {getattr(self, name)}")
        if not 0.0 < self.threshold < 1.0:
            raise ConfigError(f"the label threshold must lie in (0, 1), got {self.threshold}")


@dataclass
class Label:
    """Label points (x, y) in pixels of the image, their aggregated scores, and the dense map."""

    keypoints: np.ndarray
    scores: np.ndarray
    heatmap: np.ndarray


def random_homography(rng: np.random.Generator, height: int, width: int, config: AdaptationConfig) -> np.ndarray:
    """A random 3x3 H (x_warped ~ H x) built from moved image corners: perspective, scale, rotation, shift."""
    corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], np.float64)
    size = np.array([width, height], np.float64)
    moved = corners + rng.uniform(-config.perspective, config.perspective, (4, 2)) * size
    centre = (size - 1) / 2
    s = rng.uniform(1 - config.scale, 1 + config.scale)
    a = np.deg2rad(rng.uniform(-config.rotation_deg, config.rotation_deg))
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    moved = (moved - centre) @ (s * rot).T + centre
    moved += rng.uniform(-config.translation, config.translation, 2) * size
    return cv2.getPerspectiveTransform(corners.astype(np.float32), moved.astype(np.float32)).astype(np.float64)


def dense_heatmap(network, images: np.ndarray, device: str = "cpu") -> np.ndarray:
    """Per-pixel point probability [N, H, W] of the float network on images [N, H, W] in [0, 1]."""
    import torch
    import torch.nn.functional as F

    with torch.no_grad():
        x = torch.from_numpy(np.ascontiguousarray(images, np.float32))[:, None].to(device)
        semi = network(x)[0].double()
        prob = torch.softmax(semi, dim=1)[:, :-1]
        return F.pixel_shuffle(prob, CELL)[:, 0].float().cpu().numpy()


def detect_points(heatmap: np.ndarray, config: AdaptationConfig):
    """(keypoints [N, 2] (x, y), scores) of a heatmap: threshold, the runtime's NMS, border removal."""
    height, width = heatmap.shape
    ys, xs = np.nonzero(heatmap >= config.threshold)
    scores = heatmap[ys, xs].astype(np.float32)
    keep = nms(ys, xs, scores, (height, width), config.nms_radius)
    b = config.border
    keep = keep[(xs[keep] >= b) & (xs[keep] < width - b) & (ys[keep] >= b) & (ys[keep] < height - b)]
    return np.stack([xs[keep], ys[keep]], axis=1).astype(np.float32).reshape(-1, 2), scores[keep]


def adapt(network, image: np.ndarray, config: AdaptationConfig, rng: np.random.Generator, device: str = "cpu") -> Label:
    """Homographic Adaptation of one preprocessed image [H, W] in [0, 1]."""
    height, width = image.shape
    hs = [np.eye(3)] + [random_homography(rng, height, width, config) for _ in range(config.num_homographies - 1)]
    total = np.zeros((height, width), np.float64)
    count = np.zeros((height, width), np.float64)
    ones = np.ones((height, width), np.float32)
    kernel = np.ones((2 * config.valid_margin + 1,) * 2, np.uint8)
    for start in range(0, len(hs), config.batch):
        chunk = hs[start : start + config.batch]
        warped = np.stack([cv2.warpPerspective(image, h, (width, height), flags=cv2.INTER_LINEAR) for h in chunk])
        heat = dense_heatmap(network, warped, device)
        for h, hm in zip(chunk, heat):
            valid = cv2.warpPerspective(ones, h, (width, height), flags=cv2.INTER_NEAREST)
            if config.valid_margin and not np.array_equal(h, np.eye(3)):
                valid = cv2.erode(valid, kernel)
            inv = np.linalg.inv(h)
            total += cv2.warpPerspective(hm * valid, inv, (width, height), flags=cv2.INTER_LINEAR)
            count += cv2.warpPerspective(valid, inv, (width, height), flags=cv2.INTER_NEAREST)
    heatmap = (total / np.maximum(count, 1.0)).astype(np.float32)
    keypoints, scores = detect_points(heatmap, config)
    return Label(keypoints, scores, heatmap)


def _file_key(path: str) -> str:
    return sha256_of(path)[:16]


def label_file(folder: Path, index: int, path: str) -> Path:
    return Path(folder) / f"{index:05d}_{Path(path).stem}.npz"


def _settings(config: AdaptationConfig, height: int, width: int, weights_sha256: str) -> Dict:
    return {"config": asdict(config), "size": [height, width], "weights_sha256": weights_sha256}


def make_labels(
    images: np.ndarray,
    paths: Sequence[str],
    out_dir,
    config: AdaptationConfig = AdaptationConfig(),
    weights=None,
    device: str = "cpu",
    progress: bool = True,
    part: Tuple[int, int] = (0, 1),
) -> Path:
    """Labels of preprocessed ``images`` [N, H, W] (files ``paths``) into ``out_dir``; returns labels.json.

    Cached: an image whose .npz exists for the same settings and file hash is not recomputed. ``part`` (rank,
    world): make only the images k with k % world == rank and write their index as labels.part<rank>.json, for
    ``merge_label_parts`` to join once every rank is done (each image's homographies are seeded by its index, so
    the labels are the same on any number of ranks).
    """
    from ..models.weights import load_superpoint

    out_dir = Path(out_dir)
    network, info = load_superpoint(weights)
    network = network.to(device).eval()
    height, width = images.shape[1:]
    settings = _settings(config, height, width, info.sha256)
    index_path = out_dir / "labels.json"
    old = json.loads(index_path.read_text()) if index_path.is_file() else {}
    same = {k: old.get(k) for k in settings} == settings
    old_files = {e["file"]: e for e in old.get("labels", [])} if same else {}
    entries: List[Dict] = []
    rank, world = part
    mine = [(k, image, path) for k, (image, path) in enumerate(zip(images, paths)) if k % world == rank]
    for k, image, path in tqdm(mine, desc="homographic adaptation", unit="img", disable=not progress):
        target = label_file(out_dir, k, path)
        key = _file_key(path)
        cached = old_files.get(target.name)
        if cached is None or cached.get("image_sha256") != key or not target.is_file():
            rng = np.random.default_rng([config.seed, k])
            label = adapt(network, image, config, rng, device)
            write_bytes_atomic(target, _npz_bytes(label))
            cached = {"file": target.name, "image": str(path), "image_sha256": key, "points": int(len(label.keypoints))}
        entries.append({**cached, "image": str(path)})  # same file and content, maybe another folder now
    if world > 1:
        return write_json_atomic(out_dir / f"labels.part{rank}.json", {**settings, "labels": entries})
    write_json_atomic(index_path, {**settings, "labels": entries})
    return index_path


def merge_label_parts(out_dir, world: int) -> Path:
    """Join the ``world`` part indices ``make_labels(part=...)`` wrote into labels.json, in image order."""
    out_dir = Path(out_dir)
    parts = [json.loads((out_dir / f"labels.part{r}.json").read_text()) for r in range(world)]
    settings = {k: v for k, v in parts[0].items() if k != "labels"}
    if any({k: v for k, v in p.items() if k != "labels"} != settings for p in parts):
        raise ConfigError(f"the label parts in {out_dir} were made with different settings; make them again")
    entries = [None] * sum(len(p["labels"]) for p in parts)
    for r, p in enumerate(parts):
        entries[r::world] = p["labels"]
    index = write_json_atomic(out_dir / "labels.json", {**settings, "labels": entries})
    for r in range(world):
        (out_dir / f"labels.part{r}.json").unlink()
    return index


def _npz_bytes(label: Label) -> bytes:
    import io

    buffer = io.BytesIO()
    np.savez_compressed(
        buffer, keypoints=label.keypoints, scores=label.scores, heatmap=label.heatmap.astype(np.float16)
    )
    return buffer.getvalue()


def load_label(path) -> Label:
    with np.load(str(path)) as data:
        return Label(data["keypoints"], data["scores"], data["heatmap"].astype(np.float32))


def load_labels(out_dir, paths: Optional[Sequence[str]] = None, size=None) -> List[Label]:
    """Labels of a folder written by ``make_labels``, checked against the images and size expected."""
    out_dir = Path(out_dir)
    index_path = out_dir / "labels.json"
    if not index_path.is_file():
        raise ConfigError(f"{out_dir} holds no labels.json; create the labels with `superpoint-dpu labels`")
    index = json.loads(index_path.read_text())
    if size is not None and list(size) != index["size"]:
        raise ConfigError(
            f"the labels in {out_dir} are {index['size'][0]}x{index['size'][1]}, training is "
            f"{size[0]}x{size[1]}; make labels at the training size"
        )
    entries = index["labels"]
    if paths is not None and [e["image"] for e in entries] != [str(p) for p in paths]:
        raise ConfigError(
            f"the labels in {out_dir} were made for other images; rerun `superpoint-dpu labels` with the same --images"
        )
    return [load_label(out_dir / e["file"]) for e in entries]
