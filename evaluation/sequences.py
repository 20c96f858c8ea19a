"""Image sequences for visual odometry: TUM RGB-D, ICL-NUIM and KITTI layouts, their cameras, and
TUM trajectory files.

Every loader returns a ``Sequence``: frames (image, optional depth, timestamp), a ``Camera`` (pinhole
intrinsics, OpenCV distortion k1 k2 p1 p2 k3, depth scale) and, where published, the ground truth as a
``Trajectory`` of camera-to-world poses. Numpy and OpenCV only (this runs on the board too).
"""

import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Dict, List, Optional, Tuple
from typing import Sequence as SequenceType

import numpy as np

from ..core.errors import ConfigError, SuperPointDpuError
from ..core.io import PathLike, write_text_atomic

TUM_DEPTH_SCALE = 5000.0
ASSOCIATION_MAX_DIFF = 0.02  # seconds, as TUM's associate.py


class SequenceError(SuperPointDpuError, ValueError):
    """A sequence folder is missing files or holds malformed lists, poses or calibration."""


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels, distortion (OpenCV order k1 k2 p1 p2 k3) and depth units per metre."""

    name: str
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: Tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    depth_scale: float = TUM_DEPTH_SCALE

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        return np.asarray(self.distortion, np.float64)

    @property
    def distorted(self) -> bool:
        return any(d != 0.0 for d in self.distortion)


# The published calibrations: TUM RGB-D "file formats / intrinsic camera calibration" page (colour
# camera, fr3 images are already undistorted); ICL-NUIM (its y axis points up, hence fy < 0); KITTI
# odometry sequences 00-02 (left grey camera P0).
CAMERAS: Dict[str, Camera] = {
    "tum-fr1": Camera("tum-fr1", 517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "tum-fr2": Camera("tum-fr2", 520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "tum-fr3": Camera("tum-fr3", 535.4, 539.2, 320.1, 247.6),
    "tum-ros-default": Camera("tum-ros-default", 525.0, 525.0, 319.5, 239.5),
    "icl-nuim": Camera("icl-nuim", 481.2, -480.0, 319.5, 239.5),
    "kitti-00-02": Camera("kitti-00-02", 718.856, 718.856, 607.1928, 185.2157, depth_scale=0.0),
}


def camera_by_name(name: str) -> Camera:
    if name not in CAMERAS:
        raise ConfigError(f"unknown camera {name!r}; choose one of {sorted(CAMERAS)}")
    return CAMERAS[name]


@dataclass
class Trajectory:
    """Timestamps [N] (seconds) and camera-to-world poses [N, 4, 4]."""

    timestamps: np.ndarray
    poses: np.ndarray

    def __post_init__(self):
        self.timestamps = np.asarray(self.timestamps, np.float64).reshape(-1)
        self.poses = np.asarray(self.poses, np.float64).reshape(-1, 4, 4)
        if len(self.timestamps) != len(self.poses):
            raise SequenceError(
                f"a trajectory needs one timestamp per pose, got {len(self.timestamps)} "
                f"timestamps and {len(self.poses)} poses"
            )

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    def pose_at(self, timestamp: float, max_diff: float) -> Optional[np.ndarray]:
        """The pose whose timestamp is nearest to ``timestamp`` if within ``max_diff`` s, else None."""
        if not len(self):
            return None
        k = int(np.argmin(np.abs(self.timestamps - timestamp)))
        return self.poses[k] if abs(self.timestamps[k] - timestamp) <= max_diff else None


@dataclass(frozen=True)
class Frame:
    """One frame: an id (file stem or TUM timestamp text), its time, the image and optional depth image."""

    id: str
    timestamp: float
    image: Path
    depth: Optional[Path] = None


@dataclass
class Sequence:
    """Frames in time order, their camera and the ground truth (None where not published).

    ``timed`` is False where the layout has no real timestamps (frame numbers stand in for them)."""

    name: str
    root: Path
    layout: str
    camera: Camera
    frames: List[Frame]
    groundtruth: Optional[Trajectory] = None
    notes: List[str] = field(default_factory=list)
    timed: bool = True

    @property
    def has_depth(self) -> bool:
        return bool(self.frames) and all(f.depth is not None for f in self.frames)

    def select(self, ids: SequenceType[str]) -> "Sequence":
        """The sequence restricted to the frames with these ids, in the order given."""
        by_id = {f.id: f for f in self.frames}
        missing = [i for i in ids if i not in by_id]
        if missing:
            raise ConfigError(
                f"frames {missing} are not in {self.root}; its frame ids are "
                f"{[f.id for f in self.frames][:10]}{' ...' if len(self.frames) > 10 else ''}"
            )
        return replace(self, frames=[by_id[i] for i in ids])


def quaternion_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """[N, 3, 3] rotations from [N, 4] unit quaternions (x, y, z, w), normalised first."""
    q = np.asarray(q_xyzw, np.float64).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    if np.any(norm < 1e-9):
        raise SequenceError("a quaternion of zero length cannot be a rotation")
    x, y, z, w = (q / norm).T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1),
        ],
        axis=1,
    )


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """[N, 4] quaternions (x, y, z, w), w >= 0, from [N, 3, 3] rotations (largest-component method)."""
    r = np.asarray(r, np.float64).reshape(-1, 3, 3)
    out = np.empty((len(r), 4))
    for k, m in enumerate(r):
        trace = m[0, 0] + m[1, 1] + m[2, 2]
        diag = (trace, m[0, 0], m[1, 1], m[2, 2])
        i = int(np.argmax(diag))
        if i == 0:
            s = 2.0 * np.sqrt(1.0 + trace)
            q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4)
        elif i == 1:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            q = (s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
        elif i == 2:
            s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            q = ((m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
        else:
            s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s)
        q = np.asarray(q)
        out[k] = q if q[3] >= 0 else -q
    return out


def poses_from_tum_rows(values: np.ndarray) -> np.ndarray:
    """[N, 4, 4] from rows tx ty tz qx qy qz qw; SequenceError for a quaternion that is not a rotation."""
    norms = np.linalg.norm(values[:, 3:7], axis=1)
    if not (np.isfinite(values).all() and (norms > 1e-6).all()):
        raise SequenceError(
            "a pose holds a quaternion of length 0 or a non-finite value; qx qy qz qw must be a rotation"
        )
    poses = np.tile(np.eye(4), (len(values), 1, 1))
    poses[:, :3, :3] = quaternion_to_matrix(values[:, 3:7])
    poses[:, :3, 3] = values[:, :3]
    return poses


def _data_lines(path: Path) -> List[Tuple[int, List[str]]]:
    if not path.is_file():
        raise SequenceError(f"{path} does not exist")
    rows = []
    try:
        text = path.read_text()
    except UnicodeDecodeError as exc:
        raise SequenceError(
            f"{path} is not a text file (byte {exc.start} is not UTF-8); a TUM list holds lines of numbers and "
            "file names"
        ) from None
    for number, line in enumerate(text.splitlines(), 1):
        line = line.replace(",", " ").strip()
        if line and not line.startswith("#"):
            rows.append((number, line.split()))
    return rows


def _floats(path: Path, columns: int) -> np.ndarray:
    rows = _data_lines(path)
    try:
        values = np.array([[float(v) for v in parts[:columns]] for _, parts in rows if len(parts) >= columns])
    except ValueError as exc:
        raise SequenceError(f"{path} holds a non-numeric value ({exc}); expected {columns} numbers a line") from exc
    bad = [n for n, parts in rows if len(parts) < columns]
    if bad or not len(values):
        raise SequenceError(
            f"{path} must hold {columns} numbers a line; line(s) {bad[:5] or 'none'} do not ({len(values)} good lines)"
        )
    lines = [n for n, parts in rows if len(parts) >= columns]
    infinite = [lines[k] for k in np.flatnonzero(~np.isfinite(values).all(axis=1))]
    if infinite:
        raise SequenceError(f"{path} holds an infinite or NaN value on line(s) {infinite[:5]}")
    return values


def read_tum_trajectory(path: PathLike) -> Trajectory:
    """A TUM trajectory file: ``timestamp tx ty tz qx qy qz qw`` per line, '#' comments."""
    values = _floats(Path(path), 8)
    order = np.argsort(values[:, 0], kind="stable")
    values = values[order]
    return Trajectory(values[:, 0], poses_from_tum_rows(values[:, 1:]))


def format_tum_trajectory(trajectory: Trajectory) -> str:
    quats = matrix_to_quaternion(trajectory.poses[:, :3, :3])
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for stamp, t, q in zip(trajectory.timestamps, trajectory.positions, quats):
        lines.append(f"{stamp:.6f} " + " ".join(f"{v:.9f}" for v in (*t, *q)))
    return "\n".join(lines) + "\n"


def write_tum_trajectory(path: PathLike, trajectory: Trajectory) -> Path:
    return write_text_atomic(path, format_tum_trajectory(trajectory))


def read_tum_list(path: Path) -> List[Tuple[float, str, str]]:
    """(timestamp, its text, relative file) from a TUM ``rgb.txt`` / ``depth.txt``."""
    out = []
    for number, parts in _data_lines(path):
        try:
            stamp = float(parts[0])
        except ValueError:
            stamp = None
        if stamp is None or len(parts) < 2:
            raise SequenceError(f"{path} line {number}: expected 'timestamp filename', got {' '.join(parts)!r}")
        out.append((stamp, parts[0], parts[1]))
    return sorted(out)


def associate(
    stamps_a: np.ndarray, stamps_b: np.ndarray, max_diff: float = ASSOCIATION_MAX_DIFF
) -> List[Tuple[int, int]]:
    """Index pairs (i, j) matching times a[i] and b[j]: closest pairs first, each index used once,
    |a[i] - b[j]| <= max_diff (the rule of TUM's associate.py); sorted by i."""
    a = np.asarray(stamps_a, np.float64)
    b = np.asarray(stamps_b, np.float64)
    if not len(a) or not len(b):
        return []
    diff = np.abs(a[:, None] - b[None, :])
    ii, jj = np.nonzero(diff <= max_diff)
    order = np.lexsort((jj, ii, diff[ii, jj]))
    used_a, used_b, pairs = set(), set(), []
    for k in order:
        i, j = int(ii[k]), int(jj[k])
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def detect_tum_camera(root: Path) -> Optional[Camera]:
    """The camera of a TUM-format folder from its name or ground-truth header (freiburg1/2/3, fr1/2/3, icl)."""
    texts = [root.name.lower()]
    gt = root / "groundtruth.txt"
    if gt.is_file():
        with gt.open(errors="replace") as handle:  # only the header is read here; _data_lines checks the file
            texts += [line.lower() for _, line in zip(range(5), handle) if line.startswith("#")]
    for text in texts:
        match = re.search(r"(?:freiburg|fr)([123])(?![0-9])", text)
        if match:
            return CAMERAS[f"tum-fr{match.group(1)}"]
        if "icl" in text:
            return CAMERAS["icl-nuim"]
    return None


def load_tum(root: PathLike, camera: Optional[Camera] = None, max_diff: float = ASSOCIATION_MAX_DIFF) -> Sequence:
    """A TUM RGB-D folder: ``rgb.txt``, optional ``depth.txt`` (associated by timestamp) and
    ``groundtruth.txt``. Frames without a depth match within ``max_diff`` keep depth None."""
    root = Path(root)
    camera = camera or detect_tum_camera(root)
    if camera is None:
        raise SequenceError(
            f"cannot tell the camera of {root} (no freiburg1/2/3 in its name or ground truth); "
            f"pass --camera with one of {sorted(CAMERAS)}"
        )
    rgb = read_tum_list(root / "rgb.txt")
    depth = read_tum_list(root / "depth.txt") if (root / "depth.txt").is_file() else []
    pairs = dict(associate([r[0] for r in rgb], [d[0] for d in depth], max_diff))
    frames = []
    for i, (stamp, text, name) in enumerate(rgb):
        depth_path = root / depth[pairs[i]][2] if i in pairs else None
        frames.append(Frame(text, stamp, root / name, depth_path))
    missing = [str(p) for f in frames for p in (f.image, f.depth) if p is not None and not p.is_file()]
    if missing:
        raise SequenceError(f"{len(missing)} file(s) listed in {root} do not exist, e.g. {missing[0]}")
    notes = []
    if depth and len(pairs) < len(rgb):
        notes.append(f"{len(rgb) - len(pairs)} of {len(rgb)} colour frames have no depth within {max_diff} s")
    gt = read_tum_trajectory(root / "groundtruth.txt") if (root / "groundtruth.txt").is_file() else None
    return Sequence(root.name, root, "tum", camera, frames, gt, notes)


def _numbered_images(folder: Path) -> List[Path]:
    files = [p for p in folder.glob("*.png") if p.stem.isdigit()]
    return sorted(files, key=lambda p: int(p.stem))


def load_numbered_rgbd(root: PathLike, camera: Optional[Camera] = None) -> Sequence:
    """The ICL-NUIM snippet layout: ``rgb/k.png``, ``depth/k.png`` and optionally ``pose.txt`` (line k:
    tx ty tz qx qy qz qw, camera-to-world of frame k). No timestamps are published: frame k gets
    time k s. The camera is given, or told by the folder's or its parent's name (fr1/2/3, icl)."""
    root = Path(root)
    images = _numbered_images(root / "rgb")
    if not images:
        raise SequenceError(f"{root / 'rgb'} holds no numbered .png frames (1.png, 2.png, ...)")
    camera = camera or detect_tum_camera(root) or detect_tum_camera(root.parent)
    if camera is None:
        raise SequenceError(
            f"cannot tell the camera of {root} from its name; pass --camera with one of {sorted(CAMERAS)}"
        )
    numbers = [int(p.stem) for p in images]
    frames = [
        Frame(p.stem, float(n), p, root / "depth" / p.name if (root / "depth" / p.name).is_file() else None)
        for p, n in zip(images, numbers)
    ]
    notes = ["no timestamps in this layout: frame k has time k s (RPE per second is meaningless)"]
    gt = None
    if (root / "pose.txt").is_file():
        values = _floats(root / "pose.txt", 7)
        if max(numbers) > len(values) or min(numbers) < 1:
            raise SequenceError(
                f"{root / 'pose.txt'} has {len(values)} poses but the frames are numbered "
                f"{min(numbers)}..{max(numbers)} (line k is the pose of frame k)"
            )
        gt = Trajectory(np.array(numbers, np.float64), poses_from_tum_rows(values[np.array(numbers) - 1]))
    else:
        notes.append("no pose.txt: no ground truth")
    return Sequence(root.name, root, "rgbd-folder", camera, frames, gt, notes, timed=False)


def read_kitti_camera(calib: Path) -> Camera:
    """The left grey camera (P0) of a KITTI ``calib.txt``."""
    for _, parts in _data_lines(calib):
        if parts[0].rstrip(":") == "P0" and len(parts) == 13:
            p = np.array(parts[1:], np.float64).reshape(3, 4)
            return Camera(f"kitti:{calib}", p[0, 0], p[1, 1], p[0, 2], p[1, 2], depth_scale=0.0)
    raise SequenceError(f"{calib} has no 'P0:' line with 12 numbers")


def load_kitti(root: PathLike, camera: Optional[Camera] = None, frame_rate: float = 10.0) -> Sequence:
    """KITTI odometry layout: ``image_0/NNNNNN.png``, ``poses.txt`` (3x4 row-major camera-to-world per
    frame, the rows of the frames present) and optionally ``calib.txt`` and ``times.txt``."""
    root = Path(root)
    images = _numbered_images(root / "image_0")
    if not images:
        raise SequenceError(f"{root / 'image_0'} holds no numbered .png frames")
    if camera is None:
        if (root / "calib.txt").is_file():
            camera = read_kitti_camera(root / "calib.txt")
        elif re.match(r"0[0-2](?![0-9])", root.name):
            camera = CAMERAS["kitti-00-02"]
        else:
            raise SequenceError(
                f"{root} has no calib.txt and its name does not say sequence 00-02; pass --camera or add calib.txt"
            )
    times = (
        _floats(root / "times.txt", 1)[:, 0]
        if (root / "times.txt").is_file()
        else np.array([int(p.stem) / frame_rate for p in images])
    )
    if len(times) != len(images):
        raise SequenceError(f"{root / 'times.txt'} has {len(times)} lines for {len(images)} frames")
    frames = [Frame(p.stem, float(t), p) for p, t in zip(images, times)]
    gt = None
    if (root / "poses.txt").is_file():
        rows = _floats(root / "poses.txt", 12)
        if len(rows) != len(images):
            raise SequenceError(f"{root / 'poses.txt'} has {len(rows)} poses for {len(images)} frames")
        poses = np.tile(np.eye(4), (len(rows), 1, 1))
        poses[:, :3, :] = rows.reshape(-1, 3, 4)
        gt = Trajectory(times, poses)
    notes = [] if (root / "times.txt").is_file() else [f"no times.txt: frame n has time n / {frame_rate} s"]
    return Sequence(root.name, root, "kitti", camera, frames, gt, notes)


def load_sequence(root: PathLike, camera: Optional[str] = None) -> Sequence:
    """Load a TUM (rgb.txt), numbered RGB-D (rgb/, depth/, pose.txt: the ICL-NUIM snippet) or KITTI
    (image_0/) folder."""
    root = Path(root)
    cam = camera_by_name(camera) if camera else None
    if not root.is_dir():
        raise SequenceError(f"sequence folder {root} does not exist")
    if (root / "rgb.txt").is_file():
        return load_tum(root, cam)
    if (root / "rgb").is_dir():
        return load_numbered_rgbd(root, cam)
    if (root / "image_0").is_dir():
        return load_kitti(root, cam)
    raise SequenceError(
        f"{root} is not a sequence folder: expected rgb.txt (TUM RGB-D), rgb/ with depth/ and "
        f"pose.txt (ICL-NUIM snippet) or image_0/ (KITTI odometry)"
    )
