"""``superpoint-dpu pairs make``: homography pairs from single photographs, in the HPatches layout.

Each photograph becomes one sequence per kind: ``v_<name>/`` (viewpoint) or ``i_<name>/`` (illumination), with
``1.png`` the reference view and ``2.png ... (K+1).png`` with ``H_1_k`` (x_k ~ H_1_k x_1, pixel centres at
integers, as HPatches). ``eval hpatches`` and ``fidelity --pairs`` read the folder unchanged.

Viewpoint pairs are sampled like SuperPoint's homographic adaptation: every view, the reference too, is a
quadrilateral patch of the photograph warped onto the full HxW frame, so no view has an empty border. The
reference is the centred, axis-aligned patch of side REFERENCE_PATCH (of the largest HxW-shaped window of the
photograph), so the other views can zoom out from it as well as in. Another view's patch is that window scaled
by s (a log-uniform SCALE), rotated in plane by up to ROTATION_DEG, its four corners moved by up to PERSPECTIVE
of the window's size (which tilts it out of plane), and moved anywhere it stays inside the photograph; a patch that
leaves the photograph, is not convex, or leaves less than MIN_OVERLAP of the reference visible, is drawn again.
The ranges are chosen to span HPatches' ``v_`` sequences: from a mild change of viewpoint to zoom between 0.8x
(out) and 1.6x (in) against the reference, in-plane rotation up to 20 degrees and strong perspective. The
hardest HPatches pairs go beyond that; there every detector fails, which tells the models apart no better.

Illumination pairs keep H = identity and change the photometry as HPatches' ``i_`` sequences do (lighting and
exposure) plus what a camera adds: contrast (gain), brightness (offset), gamma, Gaussian blur, sensor noise and
JPEG compression, each drawn from the ranges below.

Everything is drawn from ``numpy.random.default_rng([seed, index of the photograph in name order, k])``, so the
same inputs and seed give the same bytes, and adding a photograph changes no other sequence. ``pairs.json``
records the inputs, the ranges and every drawn value.
"""

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import cv2
import numpy as np
from tqdm import tqdm

from ..core.errors import ConfigError, ImageError
from ..core.io import PathLike, read_image, write_image_atomic, write_json_atomic, write_text_atomic

KINDS = ("viewpoint", "illumination")
REFERENCE_PATCH = 0.8  # side of the reference view's patch, relative to the largest HxW window of the photograph
SCALE = (0.5, 1.0)  # side of another view's patch relative to that window: zoom 0.8x (out) to 1.6x (in) vs 1
ROTATION_DEG = 20.0  # in-plane rotation, uniform in [-ROTATION_DEG, ROTATION_DEG]
PERSPECTIVE = 0.12  # each corner moves by up to this fraction of the window's side, per axis
MIN_OVERLAP = 0.5  # of the reference view's area that must be visible in the other view
MAX_TRIES = 200
CONTRAST = (0.6, 1.5)
BRIGHTNESS = (-40.0, 40.0)  # grey levels
GAMMA = (0.5, 2.0)  # log-uniform
BLUR_SIGMA = (0.0, 1.5)  # pixels; applied with probability 1/2
NOISE_SIGMA = (0.0, 6.0)  # grey levels
JPEG_QUALITY = (20, 90)  # applied with probability 1/2
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")


@dataclass
class PairSet:
    """What ``make_pairs`` wrote: the folder, the sequences and, per sequence, what was drawn for each view."""

    out: str
    size: List[int]
    kinds: List[str]
    per_image: int
    seed: int
    ranges: Dict[str, object]
    sources: List[str]
    sequences: Dict[str, List[dict]] = field(default_factory=dict)

    @property
    def pairs(self) -> int:
        return sum(len(views) for views in self.sequences.values())


def ranges() -> Dict[str, object]:
    """The sampling ranges, as pairs.json records them."""
    return {
        "reference_patch": REFERENCE_PATCH,
        "scale": SCALE,
        "rotation_deg": ROTATION_DEG,
        "perspective": PERSPECTIVE,
        "min_overlap": MIN_OVERLAP,
        "contrast": CONTRAST,
        "brightness": BRIGHTNESS,
        "gamma": GAMMA,
        "blur_sigma": BLUR_SIGMA,
        "noise_sigma": NOISE_SIGMA,
        "jpeg_quality": JPEG_QUALITY,
    }


def list_images(inputs: Sequence[PathLike]) -> List[Path]:
    """The photographs: files as given, folders searched recursively, in name order; ConfigError if none."""
    paths: List[Path] = []
    for item in map(Path, inputs):
        if item.is_dir():
            paths += sorted(p for p in item.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        elif item.is_file():
            paths.append(item)
        else:
            raise ConfigError(f"{item} is neither an image file nor a folder")
    if not paths:
        raise ConfigError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {', '.join(map(str, inputs))}")
    return paths


def _window(height: int, width: int, size: Tuple[int, int]) -> Tuple[float, float, float, float]:
    """(x0, y0, w, h) of the largest centred window of the photograph with the frame's aspect ratio."""
    fh, fw = size
    scale = min(width / fw, height / fh)
    w, h = fw * scale, fh * scale
    return (width - w) / 2.0, (height - h) / 2.0, w, h


def _frame_corners(size: Tuple[int, int]) -> np.ndarray:
    h, w = size
    return np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]], np.float64)


def _to_frame(quad: np.ndarray, size: Tuple[int, int]) -> np.ndarray:
    """The homography mapping the patch ``quad`` (photograph pixels, corners TL TR BR BL) onto the frame."""
    return cv2.getPerspectiveTransform(quad.astype(np.float32), _frame_corners(size).astype(np.float32)).astype(
        np.float64
    )


def _reference_quad(window) -> np.ndarray:
    x0, y0, w, h = window
    cx, cy = x0 + w / 2.0, y0 + h / 2.0
    hw, hh = REFERENCE_PATCH * w / 2.0, REFERENCE_PATCH * h / 2.0
    return np.array(
        [
            [cx - hw - 0.5, cy - hh - 0.5],
            [cx + hw - 0.5, cy - hh - 0.5],
            [cx + hw - 0.5, cy + hh - 0.5],
            [cx - hw - 0.5, cy + hh - 0.5],
        ],
        np.float64,
    )


def _convex(quad: np.ndarray) -> bool:
    edges = np.roll(quad, -1, axis=0) - quad
    cross = edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]
    return bool(np.all(cross > 0) or np.all(cross < 0))


def overlap(h_1k: np.ndarray, size: Tuple[int, int], step: int = 8) -> float:
    """The fraction of view 1 (a grid of points) that H_1_k maps inside view k."""
    height, width = size
    ys, xs = np.mgrid[step / 2 : height : step, step / 2 : width : step]
    pts = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], axis=0)
    warped = h_1k @ pts
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = warped[0] / warped[2], warped[1] / warped[2]
        inside = (warped[2] > 0) & (x >= -0.5) & (x < width - 0.5) & (y >= -0.5) & (y < height - 0.5)
    return float(inside.mean())


def sample_view(
    rng: np.random.Generator, photo_size: Tuple[int, int], size: Tuple[int, int], reference: np.ndarray
) -> Tuple[np.ndarray, Dict[str, float]]:
    """(the patch quad in photograph pixels, what was drawn) for one viewpoint view; see the module docstring."""
    height, width = photo_size
    window = _window(height, width, size)
    x0, y0, w, h = window
    to_ref = _to_frame(reference, size)
    for attempt in range(1, MAX_TRIES + 1):
        scale = float(math.exp(rng.uniform(math.log(SCALE[0]), math.log(SCALE[1]))))
        angle = float(rng.uniform(-ROTATION_DEG, ROTATION_DEG))
        corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64) * [scale * w / 2.0, scale * h / 2.0]
        corners = corners + rng.uniform(-PERSPECTIVE, PERSPECTIVE, size=(4, 2)) * [w, h]
        theta = math.radians(angle)
        rotation = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
        corners = corners @ rotation.T
        lo = np.array([-0.5, -0.5]) - corners.min(axis=0)
        hi = np.array([width - 0.5, height - 0.5]) - corners.max(axis=0)
        if np.any(lo > hi):
            continue
        centre = rng.uniform(lo, hi)
        quad = corners + centre
        if not _convex(quad):
            continue
        h_1k = _to_frame(quad, size) @ np.linalg.inv(to_ref)
        seen = overlap(h_1k, size)
        if seen < MIN_OVERLAP:
            continue
        return quad, {
            "scale": scale,
            "rotation_deg": angle,
            "overlap": seen,
            "attempts": attempt,
            "centre_x": float(centre[0] - x0 - w / 2.0),
            "centre_y": float(centre[1] - y0 - h / 2.0),
        }
    raise ImageError(
        f"no viewpoint view of a {width}x{height} photograph met the constraints in {MAX_TRIES} "
        f"draws; it is too small or narrow for {size[1]}x{size[0]} views"
    )


def photometric(rng: np.random.Generator, image: np.ndarray) -> Tuple[np.ndarray, Dict[str, float]]:
    """An illumination view of the grey uint8 ``image``, and what was drawn; see the module docstring."""
    contrast = float(rng.uniform(*CONTRAST))
    brightness = float(rng.uniform(*BRIGHTNESS))
    gamma = float(math.exp(rng.uniform(math.log(GAMMA[0]), math.log(GAMMA[1]))))
    blur = float(rng.uniform(*BLUR_SIGMA)) if rng.uniform() < 0.5 else 0.0
    noise = float(rng.uniform(*NOISE_SIGMA))
    quality = int(rng.integers(JPEG_QUALITY[0], JPEG_QUALITY[1] + 1)) if rng.uniform() < 0.5 else 0
    x = 255.0 * (image.astype(np.float64) / 255.0) ** gamma
    x = np.clip(contrast * (x - 128.0) + 128.0 + brightness, 0, 255)
    if blur > 0:
        x = cv2.GaussianBlur(x, (0, 0), blur)
    x = x + rng.normal(0.0, noise, size=x.shape) if noise > 0 else x
    out = np.clip(np.floor(x + 0.5), 0, 255).astype(np.uint8)
    if quality:
        ok, data = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, quality])
        out = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
    return out, {
        "contrast": contrast,
        "brightness": brightness,
        "gamma": gamma,
        "blur_sigma": blur,
        "noise_sigma": noise,
        "jpeg_quality": quality,
    }


def _grey(path: Path) -> np.ndarray:
    image = read_image(path)
    if image.ndim == 3:
        image = cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return image


def _warp(photo: np.ndarray, quad: np.ndarray, size: Tuple[int, int]) -> np.ndarray:
    return cv2.warpPerspective(
        photo, _to_frame(quad, size), (size[1], size[0]), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )


def _write_h(path: Path, h: np.ndarray) -> None:
    write_text_atomic(path, "\n".join(" ".join(f"{v:.10g}" for v in row) for row in h / h[2, 2]) + "\n")


def _sequence_name(kind: str, path: Path, taken: set) -> str:
    base = f"{kind[0]}_{''.join(c if c.isalnum() or c in '-_' else '_' for c in path.stem)}"
    name, n = base, 2
    while name in taken:
        name, n = f"{base}_{n}", n + 1
    taken.add(name)
    return name


def make_pairs(
    inputs: Sequence[PathLike],
    out: PathLike,
    per_image: int = 5,
    seed: int = 0,
    size: Tuple[int, int] = (480, 640),
    kinds: Sequence[str] = ("viewpoint",),
    progress: bool = True,
) -> PairSet:
    """Write the pair set (see the module docstring) into ``out``; returns what was written."""
    if per_image < 1:
        raise ConfigError(f"--per-image must be at least 1, got {per_image}")
    height, width = size
    if height <= 0 or width <= 0 or height % 8 or width % 8:
        raise ConfigError(f"--size must be positive multiples of 8 (HxW), got {height}x{width}")
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise ConfigError(f"--kind must be among {', '.join(KINDS)} or both, got {', '.join(kinds) or 'nothing'}")
    photos = list_images(inputs)
    out = Path(out)
    result = PairSet(str(out), [height, width], list(kinds), per_image, seed, ranges(), [str(p) for p in photos])
    taken: set = set()
    for index, path in enumerate(tqdm(photos, desc="pairs make", unit="image", disable=not progress)):
        photo = _grey(path)
        reference = _reference_quad(_window(*photo.shape[:2], size))
        view1 = _warp(photo, reference, size)
        for kind in kinds:
            folder = out / _sequence_name(kind, path, taken)
            write_image_atomic(folder / "1.png", view1)
            views = []
            for k in range(2, per_image + 2):
                rng = np.random.default_rng([seed, index, k, KINDS.index(kind)])
                if kind == "viewpoint":
                    quad, drawn = sample_view(rng, photo.shape[:2], size, reference)
                    image = _warp(photo, quad, size)
                    h = _to_frame(quad, size) @ np.linalg.inv(_to_frame(reference, size))
                else:
                    image, drawn = photometric(rng, view1)
                    h = np.eye(3)
                write_image_atomic(folder / f"{k}.png", image)
                _write_h(folder / f"H_1_{k}", h)
                views.append(dict(drawn, view=k))
            result.sequences[folder.name] = views
    write_json_atomic(out / "pairs.json", asdict(result))
    return result


def format_pair_set(result: PairSet) -> str:
    lines = [
        f"wrote {result.pairs} pairs in {len(result.sequences)} sequences to {result.out} "
        f"({result.size[0]}x{result.size[1]}, {' and '.join(result.kinds)}, seed {result.seed}, "
        f"{len(result.sources)} photographs)"
    ]
    view = [v for name, views in result.sequences.items() if name.startswith("v_") for v in views]
    if view:
        lines.append(
            f"viewpoint: scale {min(v['scale'] for v in view):.2f}-{max(v['scale'] for v in view):.2f}, "
            f"rotation {min(v['rotation_deg'] for v in view):+.1f} to "
            f"{max(v['rotation_deg'] for v in view):+.1f} deg, overlap "
            f"{min(v['overlap'] for v in view):.2f}-{max(v['overlap'] for v in view):.2f}"
        )
    lines.append(f"evaluate with: superpoint-dpu eval hpatches {result.out}")
    return "\n".join(lines)
