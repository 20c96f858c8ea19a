"""Trajectory errors through evo (optional extra ``eval``): APE and RPE, translation and rotation, RMSE,
without alignment (as the paper reports), with SE(3) and with Sim(3) alignment (monocular).

Trajectories are associated by timestamp (``sync.associate_trajectories``, max 0.01 s). RPE is given
per frame pair (delta 1 frame) and, where the frames have real timestamps, per second (delta = the
frame rate in frames, so the units are m/s and deg/s as in the TUM benchmark).
"""

from dataclasses import asdict, dataclass
from typing import Dict, Optional, Tuple
from typing import Sequence as SequenceType

import numpy as np

from ..core.errors import ConfigError, SuperPointDpuError, require
from .sequences import Trajectory

ALIGNMENTS = ("none", "se3", "sim3")
ASSOCIATION_MAX_DIFF = 0.01


class TrajectoryMetricsError(SuperPointDpuError, ValueError):
    """The trajectories cannot be compared (no common timestamps, too few poses)."""


@dataclass
class TrajectoryErrors:
    """RMSE of APE and RPE (metres, degrees) after one alignment; ``scale`` is the Sim(3) scale (1 otherwise)."""

    alignment: str
    poses: int
    scale: float
    ape_translation_m: float
    ape_rotation_deg: float
    rpe_translation_m: Optional[float]
    rpe_rotation_deg: Optional[float]
    rpe_pairs: int
    rpe_per_second_delta_frames: Optional[int] = None
    rpe_translation_m_per_s: Optional[float] = None
    rpe_rotation_deg_per_s: Optional[float] = None

    def to_dict(self) -> Dict:
        return asdict(self)


def to_evo(trajectory: Trajectory, name: str = ""):
    """An ``evo.core.trajectory.PoseTrajectory3D`` of a Trajectory."""
    evo_trajectory = require("evo.core.trajectory", "eval")
    return evo_trajectory.PoseTrajectory3D(
        timestamps=trajectory.timestamps.copy(), poses_se3=[p.copy() for p in trajectory.poses], name=name
    )


def from_evo(trajectory) -> Trajectory:
    return Trajectory(np.asarray(trajectory.timestamps), np.stack(trajectory.poses_se3))


def associated(reference: Trajectory, estimate: Trajectory, max_diff: float = ASSOCIATION_MAX_DIFF):
    """(reference, estimate) as evo trajectories with one pose each at matching timestamps."""
    sync = require("evo.core.sync", "eval")
    evo = require("evo", "eval")
    try:
        return sync.associate_trajectories(
            to_evo(reference, "reference"), to_evo(estimate, "estimate"), max_diff=max_diff
        )
    except evo.EvoException as exc:
        raise TrajectoryMetricsError(
            f"cannot associate the estimate ({len(estimate)} poses) with the ground truth within {max_diff} s: {exc}"
        ) from exc


def align(reference, estimate, alignment: str) -> float:
    """Align the evo estimate to the reference in place ('none', 'se3', 'sim3'); returns the scale."""
    if alignment not in ALIGNMENTS:
        raise ConfigError(f"alignment must be one of {ALIGNMENTS}, got {alignment!r}")
    if alignment == "none":
        return 1.0
    needed = 3
    if estimate.num_poses < needed:
        raise TrajectoryMetricsError(
            f"{alignment} alignment needs at least {needed} poses (Umeyama on positions), got {estimate.num_poses}"
        )
    evo = require("evo", "eval")
    try:
        _, _, scale = estimate.align(reference, correct_scale=alignment == "sim3")
    except evo.EvoException as exc:
        raise TrajectoryMetricsError(f"{alignment} alignment failed: {exc}") from exc
    return float(scale)


def aligned_estimate(reference: Trajectory, estimate: Trajectory, alignment: str) -> Tuple[Trajectory, Trajectory]:
    """(reference, estimate) at their common timestamps, the estimate aligned as asked."""
    ref, est = associated(reference, estimate)
    align(ref, est, alignment)
    return from_evo(ref), from_evo(est)


def _rmse(metric_class, data, relation, **kwargs) -> Tuple[float, int]:
    metrics = require("evo.core.metrics", "eval")
    metric = metric_class(relation, **kwargs)
    metric.process_data(data)
    return float(metric.get_statistic(metrics.StatisticsType.rmse)), len(metric.error)


def trajectory_errors(
    reference: Trajectory, estimate: Trajectory, alignment: str = "none", frame_rate: Optional[float] = None
) -> TrajectoryErrors:
    """APE/RPE RMSE of ``estimate`` against ``reference`` after ``alignment``.

    ``frame_rate`` (frames per second of the estimate) adds RPE per second when the estimate spans
    more than one second."""
    metrics = require("evo.core.metrics", "eval")
    ref, est = associated(reference, estimate)
    scale = align(ref, est, alignment)
    data = (ref, est)
    relation = metrics.PoseRelation
    ape_t, _ = _rmse(metrics.APE, data, relation.translation_part)
    ape_r, _ = _rmse(metrics.APE, data, relation.rotation_angle_deg)
    rpe_t = rpe_r = None
    pairs = 0
    if est.num_poses >= 2:
        rpe_t, pairs = _rmse(metrics.RPE, data, relation.translation_part, delta=1, delta_unit=metrics.Unit.frames)
        rpe_r, _ = _rmse(metrics.RPE, data, relation.rotation_angle_deg, delta=1, delta_unit=metrics.Unit.frames)
    errors = TrajectoryErrors(alignment, est.num_poses, scale, ape_t, ape_r, rpe_t, rpe_r, pairs)
    delta = int(round(frame_rate)) if frame_rate else 0
    if 1 <= delta < est.num_poses:
        kwargs = {"delta": delta, "delta_unit": metrics.Unit.frames}
        errors.rpe_per_second_delta_frames = delta
        errors.rpe_translation_m_per_s = _rmse(metrics.RPE, data, relation.translation_part, **kwargs)[0]
        errors.rpe_rotation_deg_per_s = _rmse(metrics.RPE, data, relation.rotation_angle_deg, **kwargs)[0]
    return errors


def frame_rate_of(trajectory: Trajectory) -> Optional[float]:
    """Frames per second from the median time step; None for fewer than two poses."""
    if len(trajectory) < 2:
        return None
    step = float(np.median(np.diff(trajectory.timestamps)))
    return 1.0 / step if step > 0 else None


def evaluate_trajectory(
    reference: Trajectory,
    estimate: Trajectory,
    alignments: SequenceType[str] = ALIGNMENTS,
    frame_rate: Optional[float] = None,
) -> Dict[str, Dict]:
    """{alignment: TrajectoryErrors as a dict, or {"skipped": reason}} for each alignment."""
    out = {}
    for alignment in alignments:
        try:
            out[alignment] = trajectory_errors(reference, estimate, alignment, frame_rate).to_dict()
        except TrajectoryMetricsError as exc:
            out[alignment] = {"skipped": str(exc)}
    return out
