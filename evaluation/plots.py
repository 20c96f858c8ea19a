"""Matplotlib figures of the evaluations (Agg backend, PNG written atomically); one function per figure.

matplotlib (extra ``eval``) is imported inside the functions.
"""

import io
from pathlib import Path
from typing import Optional

import numpy as np

from ..core.errors import require
from ..core.io import PathLike, write_bytes_atomic
from .sequences import Trajectory


def pyplot():
    """matplotlib.pyplot on the Agg backend (files only; works without a display, on the board too)."""
    matplotlib = require("matplotlib", "eval")
    matplotlib.use("Agg")
    return require("matplotlib.pyplot", "eval")


def save_figure(figure, path: PathLike) -> Path:
    """Write ``figure`` as a PNG atomically, close it, and return the path."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=120)
    figure.clf()
    pyplot().close(figure)
    return write_bytes_atomic(path, buffer.getvalue())


def roll_pitch_yaw(poses: np.ndarray) -> np.ndarray:
    """[N, 3] roll, pitch, yaw in degrees (R = Rz(yaw) Ry(pitch) Rx(roll)), unwrapped over time."""
    r = np.asarray(poses)[:, :3, :3]
    roll = np.arctan2(r[:, 2, 1], r[:, 2, 2])
    pitch = np.arcsin(np.clip(-r[:, 2, 0], -1.0, 1.0))
    yaw = np.arctan2(r[:, 1, 0], r[:, 0, 0])
    return np.degrees(np.unwrap(np.stack([roll, pitch, yaw], axis=1), axis=0))


def _time(trajectory: Trajectory, origin: float) -> np.ndarray:
    """Seconds since the first estimated frame."""
    return trajectory.timestamps - origin


def plot_trajectory(estimate: Trajectory, reference: Optional[Trajectory], path: PathLike, title: str = "") -> Path:
    """Camera path seen from above (the two axes along which the ground truth moves most) and x, y, z over time."""
    plt = pyplot()
    figure, (ax_path, ax_xyz) = plt.subplots(1, 2, figsize=(11, 4.5))
    base = reference if reference is not None and len(reference) else estimate
    extent = np.ptp(base.positions, axis=0)
    a, b = sorted(np.argsort(extent)[-2:])
    names = "xyz"
    origin = estimate.timestamps[0]
    if reference is not None:
        ax_path.plot(reference.positions[:, a], reference.positions[:, b], "k-", label="ground truth")
    ax_path.plot(estimate.positions[:, a], estimate.positions[:, b], "o-", color="tab:red", ms=3, label="estimate")
    ax_path.plot(*estimate.positions[0, [a, b]], "s", color="tab:green", label="start")
    ax_path.set_xlabel(f"{names[a]} [m]")
    ax_path.set_ylabel(f"{names[b]} [m]")
    ax_path.set_aspect("equal", adjustable="datalim")
    ax_path.legend(loc="best", fontsize=8)
    for k, colour in enumerate(("tab:blue", "tab:orange", "tab:purple")):
        if reference is not None:
            ax_xyz.plot(_time(reference, origin), reference.positions[:, k], "-", color=colour, alpha=0.6)
        ax_xyz.plot(_time(estimate, origin), estimate.positions[:, k], "o--", color=colour, ms=3, label=names[k])
    ax_xyz.set_xlabel("time [s]")
    ax_xyz.set_ylabel("position [m] (solid: ground truth, dashed: estimate)")
    ax_xyz.legend(loc="best", fontsize=8)
    figure.suptitle(title)
    figure.tight_layout()
    return save_figure(figure, path)


def plot_rpy(estimate: Trajectory, reference: Optional[Trajectory], path: PathLike, title: str = "") -> Path:
    """Roll, pitch and yaw over time, estimate against ground truth (as the paper's figures)."""
    plt = pyplot()
    figure, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    origin = estimate.timestamps[0]
    est = roll_pitch_yaw(estimate.poses)
    ref = roll_pitch_yaw(reference.poses) if reference is not None else None
    for k, (ax, name) in enumerate(zip(axes, ("roll", "pitch", "yaw"))):
        if ref is not None:
            ax.plot(_time(reference, origin), ref[:, k], "k-", label="ground truth")
        ax.plot(_time(estimate, origin), est[:, k], "o-", color="tab:red", ms=3, label="estimate")
        ax.set_ylabel(f"{name} [deg]")
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    figure.suptitle(title)
    figure.tight_layout()
    return save_figure(figure, path)
