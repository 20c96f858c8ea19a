"""Frame-to-frame visual odometry as in the paper: SuperPoint features -> mutual-nearest-neighbour
matches -> the matched points of frame i back-projected with its depth -> ``cv2.solvePnPRansac``
(EPnP) with frame j's points, refined on the inliers (``solvePnPRefineLM``) -> chained poses.
Without depth (monocular): essential matrix and ``recoverPose``; the first step has unit length and
later steps get their length relative to it from the points they share with the previous step
(triangulated distances); the global scale stays unknown, so compare with Sim(3) alignment. No
bundle adjustment, so the numbers show the effect of the features alone.

All geometry runs in normalised camera coordinates (points undistorted with the sequence's
calibration), so distortion and ICL-NUIM's negative fy need no special case. A step that cannot
be estimated (too few matches, too few points with depth, RANSAC failure) keeps the last motion
and is reported as failed, never silently replaced by the identity.
"""

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import cv2
import numpy as np

from ..core.errors import ConfigError, ImageError
from ..core.io import read_image, write_json_atomic
from ..runtime.matching import match_descriptors
from ..runtime.preprocess import fit_to_size
from .plots import plot_rpy, plot_trajectory
from .sequences import Camera, Sequence, Trajectory, write_tum_trajectory
from .trajectory_metrics import TrajectoryMetricsError, aligned_estimate, evaluate_trajectory, frame_rate_of

MODES = ("auto", "rgbd", "mono")
GROUNDTRUTH_MAX_DIFF = 0.02  # seconds: the start pose is the ground truth nearest to the first frame
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass(frozen=True)
class OdometryConfig:
    """RANSAC settings (threshold in pixels of the source image) and the minimum support of a step."""

    mode: str = "auto"
    reprojection_px: float = 2.0
    iterations: int = 1000
    confidence: float = 0.999
    min_points: int = 8
    min_inliers: int = 10

    def __post_init__(self):
        if self.mode not in MODES:
            raise ConfigError(f"odometry mode must be one of {MODES}, got {self.mode!r}")
        if self.reprojection_px <= 0 or self.iterations < 1 or not 0 < self.confidence < 1:
            raise ConfigError(
                f"RANSAC needs reprojection_px > 0, iterations >= 1 and 0 < confidence < 1, got "
                f"{self.reprojection_px}, {self.iterations}, {self.confidence}"
            )
        if self.min_points < 6 or self.min_inliers < 6:
            raise ConfigError(
                f"min_points and min_inliers must be at least 6 (EPnP and the essential matrix "
                f"need that many), got {self.min_points} and {self.min_inliers}"
            )


@dataclass
class Step:
    """One frame pair (previous -> frame): support, outcome, and the motion used (T_frame_previous)."""

    previous: str
    frame: str
    keypoints: int
    matches: int
    points: int
    inliers: int
    ok: bool
    reason: str = ""
    fallback: str = ""
    motion: List[List[float]] = field(default_factory=list)
    scale: str = ""


@dataclass
class OdometryResult:
    """The estimated trajectory (camera-to-world), one Step per frame pair, and how it was started."""

    trajectory: Trajectory
    steps: List[Step]
    mode: str
    start: str

    @property
    def failures(self) -> List[Step]:
        return [s for s in self.steps if not s.ok]

    def summary(self) -> Dict:
        return {
            "mode": self.mode,
            "start": self.start,
            "frames": len(self.trajectory),
            "failed_steps": len(self.failures),
            "steps": [asdict(s) for s in self.steps],
        }


class StepFailure(Exception):
    """A frame pair whose motion cannot be estimated (the reason is the message); handled by the caller."""


def detect_in_source(sp, image: np.ndarray, size: Optional[Tuple[int, int]]):
    """Features with keypoints in the source image's pixels.

    With ``size`` (a fixed-size model, e.g. the INT8 one) the image is brought to it by the one
    preprocessing, ``fit_to_size``, and the keypoints are mapped back by the inverse of its transform:
    equivalent to using the intrinsics T·K at the network size, while depth lookup and undistortion stay
    at the source resolution. Without ``size`` the pipeline's centred crop applies (keypoints already in
    source pixels)."""
    if size is None:
        return sp.detect(image)
    fitted, transform = fit_to_size(image, *size)
    features = sp.detect(fitted)
    homog = np.column_stack([features.keypoints.astype(np.float64), np.ones(len(features))])
    keypoints = (homog @ np.linalg.inv(transform).T)[:, :2].astype(np.float32)
    return replace(features, keypoints=keypoints, image_size=image.shape[:2])


def normalised(points: np.ndarray, camera: Camera) -> np.ndarray:
    """[N, 2] normalised camera coordinates (undistorted) of pixel points [N, 2]."""
    if not len(points):
        return np.zeros((0, 2))
    pts = np.asarray(points, np.float64).reshape(-1, 1, 2)
    if not camera.distorted:
        return cv2.undistortPoints(pts, camera.matrix, None).reshape(-1, 2)
    # Iterated to convergence: OpenCV's default 5 iterations leave ~1e-5 errors under fr1/fr2 distortion.
    # OpenCV 4 (the board) names this undistortPointsIter; OpenCV 5 folds it into undistortPoints.
    if hasattr(cv2, "undistortPointsIter"):
        out = cv2.undistortPointsIter(pts, camera.matrix, camera.dist_coeffs, None, None, UNDISTORT_CRITERIA)
    else:
        out = cv2.undistortPoints(pts, camera.matrix, camera.dist_coeffs, criteria=UNDISTORT_CRITERIA)
    return out.reshape(-1, 2)


def depth_at(depth: np.ndarray, points: np.ndarray, scale: float) -> np.ndarray:
    """Depth in metres at the nearest pixel of each point [N, 2]; NaN where 0 (no data) or outside."""
    z = np.full(len(points), np.nan)
    if not len(points):
        return z
    cols = np.rint(points[:, 0]).astype(np.int64)
    rows = np.rint(points[:, 1]).astype(np.int64)
    inside = (cols >= 0) & (rows >= 0) & (cols < depth.shape[1]) & (rows < depth.shape[0])
    raw = depth[rows[inside], cols[inside]].astype(np.float64)
    z[inside] = np.where(raw > 0, raw / scale, np.nan)
    return z


def backproject(points: np.ndarray, z: np.ndarray, camera: Camera) -> np.ndarray:
    """[N, 3] camera-frame points X = z · (x_n, y_n, 1) of pixel points [N, 2] with depths z [N] (metres)."""
    n = normalised(points, camera)
    return np.column_stack([n * np.asarray(z, np.float64)[:, None], z])


def _threshold(camera: Camera, reprojection_px: float) -> float:
    """A pixel threshold in normalised coordinates."""
    return reprojection_px / (0.5 * (abs(camera.fx) + abs(camera.fy)))


def _rigid(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    motion = np.eye(4)
    motion[:3, :3] = rotation
    motion[:3, 3] = np.asarray(translation, np.float64).reshape(3)
    return motion


def pnp_motion(
    points3d: np.ndarray, normalised2d: np.ndarray, camera: Camera, config: OdometryConfig
) -> Tuple[np.ndarray, int]:
    """(T_j_i, inliers): the motion taking frame i's 3-D points [N, 3] to frame j, from their normalised
    positions in frame j [N, 2]. EPnP in RANSAC, then Levenberg-Marquardt on the inliers."""
    if len(points3d) < config.min_points:
        raise StepFailure(f"{len(points3d)} matched points with depth, need {config.min_points}")
    obj = np.ascontiguousarray(points3d, np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(normalised2d, np.float64).reshape(-1, 1, 2)
    eye = np.eye(3)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        obj,
        img,
        eye,
        None,
        iterationsCount=config.iterations,
        reprojectionError=_threshold(camera, config.reprojection_px),
        confidence=config.confidence,
        flags=cv2.SOLVEPNP_EPNP,
    )
    count = 0 if inliers is None else len(inliers)
    if not ok or count < config.min_inliers:
        raise StepFailure(f"PnP RANSAC found {count} inliers among {len(points3d)} points, need {config.min_inliers}")
    idx = inliers.reshape(-1)
    rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], eye, None, rvec, tvec)
    return _rigid(cv2.Rodrigues(rvec)[0], tvec), count


def essential_motion(
    normalised_i: np.ndarray, normalised_j: np.ndarray, camera: Camera, config: OdometryConfig
) -> Tuple[np.ndarray, int, np.ndarray]:
    """(T_j_i with a unit translation, inlier count, inlier mask [N]) from normalised matches [N, 2]."""
    if len(normalised_i) < config.min_points:
        raise StepFailure(f"{len(normalised_i)} matches, need {config.min_points}")
    p1 = np.ascontiguousarray(normalised_i, np.float64)
    p2 = np.ascontiguousarray(normalised_j, np.float64)
    essential, mask = cv2.findEssentialMat(
        p1,
        p2,
        focal=1.0,
        pp=(0.0, 0.0),
        method=cv2.RANSAC,
        prob=config.confidence,
        threshold=_threshold(camera, config.reprojection_px),
        maxIters=config.iterations,
    )
    if essential is None or essential.shape != (3, 3):
        raise StepFailure(f"no unique essential matrix from {len(p1)} matches")
    count, rotation, translation, mask = cv2.recoverPose(essential, p1, p2, focal=1.0, pp=(0.0, 0.0), mask=mask)
    if count < config.min_inliers:
        raise StepFailure(
            f"{count} matches pass the essential-matrix check in front of both cameras, need {config.min_inliers}"
        )
    return _rigid(rotation, translation), int(count), mask.reshape(-1) > 0


def triangulated_distances(
    normalised_i: np.ndarray, normalised_j: np.ndarray, motion: np.ndarray
) -> Tuple[np.ndarray, np.ndarray]:
    """Distances [N] of the triangulated matches from camera i and from camera j (units of the motion's
    translation); NaN where a point is not in front of both cameras."""
    if not len(normalised_i):
        return np.zeros(0), np.zeros(0)
    proj_i = np.hstack([np.eye(3), np.zeros((3, 1))])
    homog = cv2.triangulatePoints(
        proj_i, motion[:3], np.ascontiguousarray(normalised_i.T), np.ascontiguousarray(normalised_j.T)
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        x_i = homog[:3] / homog[3]
    x_j = motion[:3, :3] @ x_i + motion[:3, 3:]
    valid = np.isfinite(x_i).all(axis=0) & (x_i[2] > 0) & (x_j[2] > 0)
    d_i = np.where(valid, np.linalg.norm(x_i, axis=0), np.nan)
    d_j = np.where(valid, np.linalg.norm(x_j, axis=0), np.nan)
    return d_i, d_j


@dataclass
class MonoScale:
    """Relative scale of monocular steps: the distances of frame j's points triangulated by the step
    into j, scaled to the first step's unit, are compared with those the next step triangulates from j.
    Scale = median ratio over the shared points; with too few shared points the last scale is kept."""

    scale: float = 1.0
    distances: Dict[int, float] = field(default_factory=dict)
    min_shared: int = 8

    def step(self, index_i: np.ndarray, index_j: np.ndarray, d_i: np.ndarray, d_j: np.ndarray) -> Tuple[float, str]:
        """The scale of this step (keypoint indices into frames i and j, unit-baseline distances), and why."""
        shared = [(self.distances[a], b) for a, b in zip(index_i.tolist(), d_i) if a in self.distances and b > 0]
        if len(shared) >= self.min_shared:
            ratios = np.array([a / b for a, b in shared])
            self.scale, why = float(np.median(ratios)), f"from {len(shared)} shared points"
        elif not self.distances and self.scale == 1.0:
            why = "first step: the unit of length"
        else:
            why = f"last scale kept ({len(shared)} shared points, need {self.min_shared})"
        self.distances = {b: self.scale * d for b, d in zip(index_j.tolist(), d_j) if d > 0}
        return self.scale, why

    def reset(self) -> None:
        """After a failed step the next one shares no triangulated points with the last success."""
        self.distances = {}


def _load_depth(frame) -> np.ndarray:
    depth = read_image(frame.depth)
    if depth.ndim != 2 or depth.dtype != np.uint16:
        raise ImageError(
            f"depth image {frame.depth} must be one-channel 16-bit (TUM format: 5000 = 1 m), got "
            f"{depth.dtype} of shape {depth.shape}"
        )
    return depth


def resolve_mode(sequence: Sequence, mode: str) -> str:
    """'rgbd' or 'mono' for ``mode`` ('auto': rgbd when every frame has depth and the camera a depth scale)."""
    can_rgbd = sequence.has_depth and sequence.camera.depth_scale > 0
    if mode == "auto":
        return "rgbd" if can_rgbd else "mono"
    if mode == "rgbd" and not can_rgbd:
        missing = sum(f.depth is None for f in sequence.frames)
        raise ConfigError(
            f"RGB-D odometry needs depth for every frame; {missing} of {len(sequence.frames)} "
            f"frames of {sequence.root} have none; use --mode mono"
        )
    return mode


def start_pose(sequence: Sequence) -> Tuple[np.ndarray, str]:
    """The ground-truth pose of the first frame (so that unaligned errors mean something), else identity."""
    gt = sequence.groundtruth
    pose = None if gt is None else gt.pose_at(sequence.frames[0].timestamp, GROUNDTRUTH_MAX_DIFF)
    if pose is None:
        return np.eye(4), "identity (no ground truth at the first frame)"
    return pose.copy(), "ground truth of the first frame"


def run_odometry(
    sequence: Sequence,
    sp,
    config: OdometryConfig = OdometryConfig(),
    size: Optional[Tuple[int, int]] = None,
    progress: bool = True,
) -> OdometryResult:
    """Frame-to-frame odometry over ``sequence`` with the SuperPoint pipeline ``sp``.

    ``size`` brings every frame to a fixed network input size (see ``detect_in_source``)."""
    from tqdm import tqdm

    if len(sequence.frames) < 2:
        raise ConfigError(f"odometry needs at least two frames, {sequence.root} gives {len(sequence.frames)}")
    mode = resolve_mode(sequence, config.mode)
    camera = sequence.camera
    pose, start = start_pose(sequence)
    poses, steps = [pose], []
    last_motion: Optional[np.ndarray] = None
    mono_scale = MonoScale()
    previous = None
    for frame in tqdm(sequence.frames, desc=f"VO {sequence.name}", unit="frame", disable=not progress):
        features = detect_in_source(sp, read_image(frame.image), size)
        depth = _load_depth(frame) if mode == "rgbd" else None
        current = (frame, features, depth)
        if previous is not None:
            step, motion = _step(previous, current, camera, mode, config, last_motion, mono_scale)
            if step.ok:
                last_motion = motion
            else:
                mono_scale.reset()
            pose = pose @ np.linalg.inv(motion)
            poses.append(pose)
            steps.append(step)
        previous = current
    trajectory = Trajectory([f.timestamp for f in sequence.frames], np.stack(poses))
    return OdometryResult(trajectory, steps, mode, start)


def _step(
    previous,
    current,
    camera: Camera,
    mode: str,
    config: OdometryConfig,
    last_motion: Optional[np.ndarray],
    mono_scale: MonoScale,
) -> Tuple[Step, np.ndarray]:
    """Estimate T_j_i for one pair; on failure report it and fall back to the last motion."""
    frame_i, feat_i, depth_i = previous
    frame_j, feat_j, _ = current
    matches = match_descriptors(feat_i.descriptors, feat_j.descriptors)
    pts_i = feat_i.keypoints[matches.pairs[:, 0]].astype(np.float64)
    pts_j = feat_j.keypoints[matches.pairs[:, 1]].astype(np.float64)
    points, inliers, scale_note = len(matches), 0, ""
    try:
        if mode == "rgbd":
            z = depth_at(depth_i, pts_i, camera.depth_scale)
            valid = np.isfinite(z)
            points = int(valid.sum())
            motion, inliers = pnp_motion(
                backproject(pts_i[valid], z[valid], camera), normalised(pts_j[valid], camera), camera, config
            )
        else:
            n_i, n_j = normalised(pts_i, camera), normalised(pts_j, camera)
            motion, inliers, mask = essential_motion(n_i, n_j, camera, config)
            d_i, d_j = triangulated_distances(n_i[mask], n_j[mask], motion)
            scale, why = mono_scale.step(matches.pairs[mask, 0], matches.pairs[mask, 1], d_i, d_j)
            motion[:3, 3] *= scale
            scale_note = f"scale {scale:.4g} ({why})"
        ok, reason, fallback = True, "", ""
    except (StepFailure, cv2.error) as exc:  # cv2.error: a degenerate geometry (e.g. a frame listed twice)
        ok, reason = (
            False,
            str(exc)
            if isinstance(exc, StepFailure)
            else "OpenCV could not estimate the motion: " + (str(exc).strip().splitlines()[-1][:160]),
        )
        if last_motion is not None:
            motion, fallback = last_motion, "last motion"
        else:
            motion, fallback = np.eye(4), "identity (no motion estimated yet)"
    step = Step(
        frame_i.id,
        frame_j.id,
        len(feat_j),
        len(matches),
        points,
        inliers,
        ok,
        reason,
        fallback,
        motion.tolist(),
        scale_note,
    )
    return step, motion


def _groundtruth_span(groundtruth: Trajectory, estimate: Trajectory, margin: float = 0.05) -> Trajectory:
    """The ground truth over the estimate's time span (for plots)."""
    keep = (groundtruth.timestamps >= estimate.timestamps[0] - margin) & (
        groundtruth.timestamps <= estimate.timestamps[-1] + margin
    )
    return Trajectory(groundtruth.timestamps[keep], groundtruth.poses[keep])


def evaluate_odometry(
    sequence: Sequence,
    sp,
    out_dir,
    config: OdometryConfig = OdometryConfig(),
    size: Optional[Tuple[int, int]] = None,
    progress: bool = True,
    label: str = "",
) -> Dict:
    """Run the odometry and write ``trajectory.txt`` (TUM format), ``metrics.json`` and, with ground truth,
    ``trajectory.png`` and ``rpy.png`` to ``out_dir``; returns the metrics dict.

    The metrics are APE/RPE without alignment (the paper's numbers; the chain starts at the ground-truth
    pose), with SE(3) and with Sim(3) alignment; ``primary`` names the one to read (Sim(3) for monocular)."""
    out = Path(out_dir)
    result = run_odometry(sequence, sp, config, size, progress)
    files = {"trajectory": str(write_tum_trajectory(out / "trajectory.txt", result.trajectory))}
    report = {
        "sequence": str(sequence.root),
        "layout": sequence.layout,
        "camera": sequence.camera.name,
        "label": label,
        "backend": getattr(sp.backend, "name", type(sp.backend).__name__),
        "softmax": sp.config.softmax,
        "network_size": list(size) if size else "native (cropped to x8)",
        "frame_ids": [f.id for f in sequence.frames],
        "notes": list(sequence.notes),
        **result.summary(),
    }
    report["primary"] = "sim3" if result.mode == "mono" else "none"
    if result.mode == "mono":
        report["notes"].append(
            "monocular: translations are up to scale, read APE/RPE translation after sim3; "
            "orientation errors are best read without alignment (the chain starts at the "
            "ground truth), since the aligning rotation comes from positions alone and is "
            "ill-conditioned on a short, nearly straight path"
        )
    if sequence.groundtruth is not None:
        rate = frame_rate_of(result.trajectory) if sequence.timed else None
        report["metrics"] = evaluate_trajectory(sequence.groundtruth, result.trajectory, frame_rate=rate)
        reference = _groundtruth_span(sequence.groundtruth, result.trajectory)
        shown = report["primary"] if "skipped" not in report["metrics"][report["primary"]] else "none"
        try:
            _, positioned = aligned_estimate(sequence.groundtruth, result.trajectory, shown)
            _, oriented = aligned_estimate(sequence.groundtruth, result.trajectory, "none")
        except TrajectoryMetricsError as exc:
            report["notes"].append(f"no plots: {exc}")
        else:
            name = f"{sequence.name} {label}".strip()
            files["trajectory_plot"] = str(
                plot_trajectory(
                    positioned, reference, out / "trajectory.png", f"{name} ({result.mode}, alignment {shown})"
                )
            )
            files["rpy_plot"] = str(
                plot_rpy(oriented, reference, out / "rpy.png", f"{name} ({result.mode}, no alignment)")
            )
    else:
        report["metrics"] = None
        report["notes"].append("no ground truth: trajectory only, no metrics and no plots")
    report["files"] = files
    files["metrics"] = str(out / "metrics.json")
    write_json_atomic(out / "metrics.json", report)
    return report


def format_report(report: Dict) -> str:
    """A short human-readable table of an ``evaluate_odometry`` report."""
    lines = [
        f"{report['sequence']} ({report['layout']}, camera {report['camera']}, {report['mode']}, "
        f"{report['backend']} softmax {report['softmax']}): {report['frames']} frames, "
        f"{report['failed_steps']} failed step(s) of {len(report['steps'])}"
    ]
    for step in report["steps"]:
        if not step["ok"]:
            lines.append(
                f"  step {step['previous']} -> {step['frame']} failed: {step['reason']}; used {step['fallback']}"
            )
    metrics = report.get("metrics")
    if metrics:
        lines.append(
            f"{'alignment':<10} {'APE t [m]':>10} {'APE R [deg]':>11} {'RPE t [m]':>10} {'RPE R [deg]':>11} "
            f"{'RPE t [m/s]':>11} {'RPE R [deg/s]':>13}  (RMSE; RPE per frame pair and per second)"
        )
        for name, m in metrics.items():
            if "skipped" in m:
                lines.append(f"{name:<10} skipped: {m['skipped']}")
                continue
            cells = [
                m["ape_translation_m"],
                m["ape_rotation_deg"],
                m["rpe_translation_m"],
                m["rpe_rotation_deg"],
                m["rpe_translation_m_per_s"],
                m["rpe_rotation_deg_per_s"],
            ]
            text = ["-" if v is None else f"{v:.4f}" for v in cells]
            mark = "  <- primary" if name == report["primary"] else ""
            lines.append(
                f"{name:<10} {text[0]:>10} {text[1]:>11} {text[2]:>10} {text[3]:>11} {text[4]:>11} {text[5]:>13}{mark}"
            )
    for note in report["notes"]:
        lines.append(f"note: {note}")
    lines.append("wrote " + ", ".join(report["files"].values()))
    return "\n".join(lines)
