"""Visual odometry: sequence loaders, association, back-projection and PnP on a synthetic scene, the
failure path, evo trajectory metrics with known answers, plots, and `eval vo` end to end."""

import json
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from conftest import requires

from superpoint_dpu.core.errors import ConfigError
from superpoint_dpu.evaluation import odometry as vo
from superpoint_dpu.evaluation.sequences import (
    CAMERAS,
    Camera,
    Frame,
    Sequence,
    SequenceError,
    Trajectory,
    associate,
    load_sequence,
    matrix_to_quaternion,
    quaternion_to_matrix,
    read_tum_trajectory,
    write_tum_trajectory,
)
from superpoint_dpu.runtime.pipeline import Features

DATA = Path(__file__).parent.parent / "data"  # the sample data, shipped in the package
ICL_TUM = DATA / "icl_nuim_tum"
FR2 = DATA / "tum_fr2_desk"


def rotation(axis, degrees: float) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis, np.float64) / np.linalg.norm(axis) * np.radians(degrees))[0]


def rigid(r: np.ndarray, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, t
    return m


def angle_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


# ---------------------------------------------------------------- loaders


def test_tum_loader_associates_depth_and_reads_groundtruth():
    seq = load_sequence(ICL_TUM)
    assert (seq.layout, seq.camera.name, seq.has_depth) == ("tum", "icl-nuim", True)
    assert [f.id for f in seq.frames] == ["1.000000", "3.000000"]
    assert [f.depth.name for f in seq.frames] == ["1.010000.png", "3.010000.png"]
    assert len(seq.groundtruth) == 2
    np.testing.assert_allclose(seq.groundtruth.positions[1], [0.310932, -0.432757, -1.48048])
    r = seq.groundtruth.poses[1, :3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)


def test_tum_loader_monocular_fr2_camera_and_groundtruth_at_frames():
    seq = load_sequence(FR2)
    assert seq.camera is CAMERAS["tum-fr2"] and seq.camera.distorted
    assert len(seq.frames) == 4 and not seq.has_depth
    for frame in seq.frames:
        assert seq.groundtruth.pose_at(frame.timestamp, 0.01) is not None
    assert vo.resolve_mode(seq, "auto") == "mono"
    with pytest.raises(ConfigError, match="--mode mono"):
        vo.resolve_mode(seq, "rgbd")


def test_associate_closest_first_each_once_within_max_diff():
    rgb = [1.00, 1.10, 1.20, 2.00]
    depth = [1.005, 1.09, 1.104, 1.35]
    # 1.10 is 0.004 from 1.104 and 0.01 from 1.09: it takes 1.104; 1.20 and 2.00 have nothing within 0.02.
    assert associate(rgb, depth, 0.02) == [(0, 0), (1, 2)]
    # Within 0.2 s: (1, 2) 0.004, (0, 0) 0.005, then 1.20 takes 1.09 (0.11) before 1.35 (0.15).
    assert associate(rgb, depth, 0.2) == [(0, 0), (1, 2), (2, 1)]
    assert associate([], depth) == []


def test_associate_greedy_rule_exactly():
    # 1.0-1.015 (0.015) and 1.02-1.015 (0.005): the closer pair wins, 1.0 then takes 0.99 (0.01).
    assert associate([1.0, 1.02], [0.99, 1.015], 0.02) == [(0, 0), (1, 1)]
    assert associate([1.0, 1.02], [1.015], 0.02) == [(1, 0)]


def test_tum_trajectory_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    poses = np.stack([rigid(rotation(rng.normal(size=3), rng.uniform(0, 179)), rng.normal(size=3)) for _ in range(6)])
    poses[2, :3, :3] = rotation([0, 1, 0], 180.0)  # w = 0
    traj = Trajectory(np.arange(6) * 0.1 + 1e9, poses)
    back = read_tum_trajectory(write_tum_trajectory(tmp_path / "t.txt", traj))
    np.testing.assert_allclose(back.timestamps, traj.timestamps, atol=1e-6)
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-8)


def test_quaternion_conversion_matches_rodrigues():
    for axis, deg in (([1, 0, 0], 90), ([0, 0, 1], 180), ([1, 2, 3], 37), ([0, 1, 0], 0)):
        r = rotation(axis, deg)
        q = matrix_to_quaternion(r[None])[0]
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(quaternion_to_matrix(q[None])[0], r, atol=1e-12)
    np.testing.assert_allclose(
        quaternion_to_matrix(np.array([[0, 0, np.sin(0.25), np.cos(0.25)]]))[0],
        rotation([0, 0, 1], np.degrees(0.5)),
        atol=1e-12,
    )


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_numbered_rgbd_and_kitti_layouts(tmp_path):
    icl = tmp_path / "icl_snippet"
    for k, name in ((1, "1.000000"), (3, "3.000000")):
        for kind in ("rgb", "depth"):
            (icl / kind).mkdir(parents=True, exist_ok=True)
            (icl / kind / f"{k}.png").symlink_to(next((ICL_TUM / kind).glob(f"{k}.0*.png")))
    lines = (ICL_TUM / "groundtruth.txt").read_text().splitlines()[2:]
    rows = [line.split()[1:] for line in lines]
    _write(icl / "pose.txt", "\n".join([" ".join(rows[0]), "0 0 0 0 0 0 1", " ".join(rows[1])]) + "\n")
    seq = load_sequence(icl)
    assert (seq.layout, seq.camera.name, seq.timed) == ("rgbd-folder", "icl-nuim", False)
    assert [f.id for f in seq.frames] == ["1", "3"] and seq.has_depth
    np.testing.assert_allclose(seq.groundtruth.positions[1], [0.310932, -0.432757, -1.48048])
    assert [f.id for f in seq.select(["3"]).frames] == ["3"]
    with pytest.raises(ConfigError, match="not in"):
        seq.select(["2"])
    _write(icl / "pose.txt", " ".join(rows[0]) + "\n")
    with pytest.raises(SequenceError, match="line k is the pose of frame k"):
        load_sequence(icl)

    kitti = tmp_path / "05"
    (kitti / "image_0").mkdir(parents=True)
    for n in (7, 8):
        cv2.imwrite(str(kitti / "image_0" / f"{n:06d}.png"), np.zeros((32, 32), np.uint8))
    with pytest.raises(SequenceError, match="calib.txt"):
        load_sequence(kitti)
    _write(kitti / "calib.txt", "P0: 700 0 600 0 0 701 180 0 0 0 1 0\n")
    _write(kitti / "poses.txt", "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 0.8\n")
    seq = load_sequence(kitti)
    assert (seq.camera.fx, seq.camera.fy, seq.camera.cx, seq.camera.cy) == (700, 701, 600, 180)
    np.testing.assert_allclose(seq.groundtruth.positions[1], [0, 0, 0.8])
    np.testing.assert_allclose(seq.groundtruth.timestamps, [0.7, 0.8])


def test_loader_errors_name_the_problem(tmp_path):
    with pytest.raises(SequenceError, match="not a sequence folder"):
        load_sequence(tmp_path)
    _write(tmp_path / "seq" / "rgb.txt", "1.0 rgb/a.png\n")
    with pytest.raises(SequenceError, match="--camera"):
        load_sequence(tmp_path / "seq")
    with pytest.raises(SequenceError, match="do not exist"):
        load_sequence(tmp_path / "seq", camera="tum-fr1")
    with pytest.raises(ConfigError, match="unknown camera"):
        load_sequence(tmp_path / "seq", camera="fr9")
    _write(tmp_path / "bad" / "rgb.txt", "one rgb/a.png\n")
    with pytest.raises(SequenceError, match="line 1"):
        load_sequence(tmp_path / "bad", camera="tum-fr1")


# ---------------------------------------------------------------- geometry on a synthetic scene


def synthetic_scene(camera: Camera, motion: np.ndarray, n: int = 200, seed: int = 0):
    """Points seen by both cameras: (pixels in i, depths in i, pixels in j) with j = motion · i."""
    rng = np.random.default_rng(seed)
    points = np.column_stack([rng.uniform(-1.2, 1.2, n), rng.uniform(-0.9, 0.9, n), rng.uniform(2.0, 5.0, n)])
    k, dist = camera.matrix, camera.dist_coeffs
    px_i = cv2.projectPoints(points, np.zeros(3), np.zeros(3), k, dist)[0].reshape(-1, 2)
    rvec = cv2.Rodrigues(motion[:3, :3])[0]
    px_j = cv2.projectPoints(points, rvec, motion[:3, 3], k, dist)[0].reshape(-1, 2)
    return points, px_i, px_j


MOTION = rigid(rotation([0.2, 1.0, 0.1], 8.0), [0.12, -0.03, 0.05])


@pytest.mark.parametrize("camera", [CAMERAS["tum-fr2"], CAMERAS["icl-nuim"], CAMERAS["tum-fr3"]], ids=lambda c: c.name)
def test_backprojection_and_pnp_recover_a_known_motion(camera):
    points, px_i, px_j = synthetic_scene(camera, MOTION)
    np.testing.assert_allclose(vo.backproject(px_i, points[:, 2], camera), points, atol=1e-6)
    px_j[:30] += np.random.default_rng(1).uniform(20, 60, (30, 2))  # 15 % gross outliers
    motion, inliers = vo.pnp_motion(points, vo.normalised(px_j, camera), camera, vo.OdometryConfig())
    assert inliers >= 165
    np.testing.assert_allclose(motion, MOTION, atol=1e-6)


def test_essential_matrix_recovers_rotation_and_direction():
    camera = CAMERAS["tum-fr2"]
    _, px_i, px_j = synthetic_scene(camera, MOTION)
    motion, inliers, mask = vo.essential_motion(
        vo.normalised(px_i, camera), vo.normalised(px_j, camera), camera, vo.OdometryConfig()
    )
    assert inliers >= 190 and mask.sum() == inliers
    assert angle_deg(motion[:3, :3].T @ MOTION[:3, :3]) < 1e-3
    direction = MOTION[:3, 3] / np.linalg.norm(MOTION[:3, 3])
    np.testing.assert_allclose(motion[:3, 3], direction, atol=1e-4)


def test_triangulated_distances_are_true_distances_over_the_baseline():
    camera = CAMERAS["tum-fr2"]
    points, px_i, px_j = synthetic_scene(camera, MOTION)
    d_i, d_j = vo.triangulated_distances(vo.normalised(px_i, camera), vo.normalised(px_j, camera), MOTION)
    np.testing.assert_allclose(d_i, np.linalg.norm(points, axis=1), rtol=1e-6)
    moved = points @ MOTION[:3, :3].T + MOTION[:3, 3]
    np.testing.assert_allclose(d_j, np.linalg.norm(moved, axis=1), rtol=1e-6)


def test_depth_lookup_drops_missing_and_outside():
    depth = np.full((10, 20), 5000, np.uint16)
    depth[2, 3] = 0
    z = vo.depth_at(depth, np.array([[3.2, 1.8], [5.0, 5.0], [-1.0, 0.0], [19.4, 9.4], [20.0, 5.0]]), 5000.0)
    assert np.isnan(z[0]) and z[1] == 1.0 and np.isnan(z[2]) and z[3] == 1.0 and np.isnan(z[4])


def test_config_rejects_bad_values():
    with pytest.raises(ConfigError, match="mode"):
        vo.OdometryConfig(mode="stereo")
    with pytest.raises(ConfigError, match="at least 6"):
        vo.OdometryConfig(min_inliers=3)


# ---------------------------------------------------------------- odometry loop with a fake detector


class FakeSuperPoint:
    """Returns prepared Features per frame; the frame index is the grey value of the image."""

    def __init__(self, features):
        self.features = features
        self.backend = SimpleNamespace(name="fake")
        self.config = SimpleNamespace(softmax="ps")

    def detect(self, image):
        f = self.features[int(image[0, 0])]
        return Features(f.keypoints.copy(), f.scores, f.descriptors, image.shape[:2])


def synthetic_sequence(tmp_path, motions, points_in_frame=None, zero_depth=()):
    """Frames whose features are a synthetic scene seen from poses chained by ``motions`` (T_j_i).

    Every frame carries depth (integer keypoints of the frame, so the depth lookup is exact)."""
    camera = CAMERAS["tum-fr3"]
    rng = np.random.default_rng(3)
    n = 120
    world = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.0, 1.0, n), rng.uniform(2.5, 4.5, n)])
    descriptors = rng.normal(size=(n, 256)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    poses = [np.eye(4)]
    for m in motions:
        poses.append(poses[-1] @ np.linalg.inv(m))
    frames, features = [], []
    for k, pose in enumerate(poses):
        cam = (np.linalg.inv(pose) @ np.column_stack([world, np.ones(n)]).T).T[:, :3]
        px = cam[:, :2] / cam[:, 2:] * [camera.fx, camera.fy] + [camera.cx, camera.cy]
        keep = np.arange(n) if points_in_frame is None or k not in points_in_frame else np.arange(points_in_frame[k])
        features.append(
            SimpleNamespace(
                keypoints=px[keep].astype(np.float32),
                scores=np.ones(len(keep), np.float32),
                descriptors=descriptors[keep],
            )
        )
        depth = np.zeros((480, 640), np.uint16)
        if k not in zero_depth:
            # Each point's true depth at its nearest pixel, where depth_at looks; only the 0.2 mm step of the
            # 16-bit depth remains.
            cols, rows = np.rint(px[:, 0]).astype(int), np.rint(px[:, 1]).astype(int)
            ok = (cols >= 0) & (rows >= 0) & (cols < 640) & (rows < 480)
            depth[rows[ok], cols[ok]] = np.rint(cam[ok, 2] * 5000).astype(np.uint16)
        image_path, depth_path = tmp_path / f"rgb{k}.png", tmp_path / f"depth{k}.png"
        cv2.imwrite(str(image_path), np.full((480, 640), k, np.uint8))
        cv2.imwrite(str(depth_path), depth)
        frames.append(Frame(str(k), 10.0 + 0.1 * k, image_path, depth_path))
    gt = Trajectory([f.timestamp for f in frames], np.stack(poses))
    return Sequence("synthetic", tmp_path, "tum", camera, frames, gt), FakeSuperPoint(features)


@requires("evo")
def test_odometry_chain_recovers_poses_and_evaluate_writes_everything(tmp_path):
    motions = [rigid(rotation([0, 1, 0], 3.0), [0.05, 0.0, -0.04])] * 3
    seq, sp = synthetic_sequence(tmp_path, motions)
    report = vo.evaluate_odometry(seq, sp, tmp_path / "out", progress=False)
    assert report["failed_steps"] == 0 and report["mode"] == "rgbd" and report["primary"] == "none"
    est = read_tum_trajectory(tmp_path / "out" / "trajectory.txt")
    np.testing.assert_allclose(est.positions, seq.groundtruth.positions, atol=2e-3)
    none = report["metrics"]["none"]
    assert none["ape_translation_m"] < 2e-3 and none["rpe_rotation_deg"] < 0.05 and none["rpe_pairs"] == 3
    assert none["rpe_per_second_delta_frames"] is None  # the four frames span 0.3 s
    assert report["metrics"]["sim3"]["scale"] == pytest.approx(1.0, abs=1e-2)
    on_disk = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert on_disk["metrics"]["none"]["ape_translation_m"] == none["ape_translation_m"]
    for name in ("trajectory.png", "rpy.png"):
        image = cv2.imread(str(tmp_path / "out" / name))
        assert image is not None and image.shape[0] > 300
    assert "failed step" in vo.format_report(report)


def test_pnp_failure_keeps_the_last_motion_and_reports_it(tmp_path):
    good = rigid(rotation([0, 1, 0], 3.0), [0.05, 0.0, -0.04])
    seq, sp = synthetic_sequence(tmp_path, [good, good], points_in_frame={2: 5})
    result = vo.run_odometry(seq, sp, progress=False)
    first, second = result.steps
    assert first.ok and not second.ok
    assert "need 8" in second.reason and second.fallback == "last motion"
    np.testing.assert_allclose(np.array(second.motion), np.array(first.motion))
    expected = result.trajectory.poses[1] @ np.linalg.inv(np.array(first.motion))
    np.testing.assert_allclose(result.trajectory.poses[2], expected)
    assert not np.allclose(result.trajectory.poses[2], result.trajectory.poses[1])
    assert len(result.failures) == 1


def test_first_step_without_depth_is_reported_as_identity_fallback(tmp_path):
    good = rigid(rotation([0, 1, 0], 3.0), [0.05, 0.0, -0.04])
    seq, sp = synthetic_sequence(tmp_path, [good, good], zero_depth={0})
    result = vo.run_odometry(seq, sp, progress=False)
    first, second = result.steps
    assert not first.ok and first.points == 0 and "0 matched points with depth" in first.reason
    assert first.fallback == "identity (no motion estimated yet)"
    assert second.ok
    np.testing.assert_allclose(np.array(second.motion), good, atol=1e-3)


@requires("evo")
def test_monocular_chain_recovers_relative_step_lengths(tmp_path):
    short = rigid(rotation([0, 1, 0], 2.0), [0.06, 0.0, -0.08])  # 0.1 m
    long = rigid(rotation([1, 0, 0], -1.5), [0.0, 0.15, 0.2])  # 0.25 m
    seq, sp = synthetic_sequence(tmp_path, [short, long, short])
    result = vo.run_odometry(seq, sp, vo.OdometryConfig(mode="mono"), progress=False)
    assert result.mode == "mono" and not result.failures
    lengths = [np.linalg.norm(np.array(s.motion)[:3, 3]) for s in result.steps]
    np.testing.assert_allclose(np.array(lengths) / lengths[0], [1.0, 2.5, 1.0], rtol=1e-2)
    assert "shared points" in result.steps[1].scale
    for step, truth in zip(result.steps, (short, long, short)):
        assert angle_deg(np.array(step.motion)[:3, :3].T @ truth[:3, :3]) < 0.05
    from superpoint_dpu.evaluation.trajectory_metrics import trajectory_errors

    m = trajectory_errors(seq.groundtruth, result.trajectory, "sim3")
    assert m.scale == pytest.approx(0.1 / lengths[0], rel=1e-2) and m.ape_translation_m < 5e-3


def test_detect_in_source_maps_fitted_keypoints_back_exactly():
    class Brightest:
        def detect(self, image):
            y, x = np.unravel_index(np.argmax(image), image.shape)
            return Features(np.array([[x, y]], np.float32), np.ones(1, np.float32), None, image.shape[:2])

    image = np.zeros((96, 160), np.uint8)
    image[40:42, 100:102] = 255  # a 2x2 block, centre (100.5, 40.5): one pixel after halving
    features = vo.detect_in_source(Brightest(), image, (48, 64))
    np.testing.assert_allclose(features.keypoints, [[100.5, 40.5]])
    assert features.image_size == (96, 160)


# ---------------------------------------------------------------- evo metrics


def _gt_like(n: int = 12) -> Trajectory:
    poses = [np.eye(4)]
    for k in range(1, n):
        poses.append(poses[-1] @ rigid(rotation([0.1, 1, 0.2], 4.0 + k), [0.05, 0.01 * k, 0.02]))
    return Trajectory(100.0 + 0.1 * np.arange(n), np.stack(poses))


@requires("evo")
def test_metrics_identical_trajectories_are_zero():
    from superpoint_dpu.evaluation.trajectory_metrics import evaluate_trajectory

    gt = _gt_like()
    out = evaluate_trajectory(gt, Trajectory(gt.timestamps, gt.poses.copy()), frame_rate=10.0)
    for alignment in ("none", "se3", "sim3"):
        m = out[alignment]
        for key in (
            "ape_translation_m",
            "ape_rotation_deg",
            "rpe_translation_m",
            "rpe_rotation_deg",
            "rpe_translation_m_per_s",
            "rpe_rotation_deg_per_s",
        ):
            assert m[key] == pytest.approx(0.0, abs=1e-6), (alignment, key)
    assert out["none"]["rpe_per_second_delta_frames"] == 10 and out["none"]["rpe_pairs"] == 11


@requires("evo")
def test_metrics_known_offsets():
    from superpoint_dpu.evaluation.trajectory_metrics import trajectory_errors

    gt = _gt_like()
    shifted = gt.poses.copy()
    shifted[:, :3, 3] += [0.03, -0.04, 0.0]  # 5 cm in the world frame
    m = trajectory_errors(gt, Trajectory(gt.timestamps, shifted), "none")
    assert m.ape_translation_m == pytest.approx(0.05) and m.ape_rotation_deg == pytest.approx(0.0, abs=1e-6)
    assert m.rpe_translation_m == pytest.approx(0.0, abs=1e-9)
    assert trajectory_errors(gt, Trajectory(gt.timestamps, shifted), "se3").ape_translation_m < 1e-9

    turned = gt.poses @ rigid(rotation([0, 0, 1], 5.0), [0, 0, 0])  # 5 deg in the camera frame
    m = trajectory_errors(gt, Trajectory(gt.timestamps, turned), "none")
    assert m.ape_rotation_deg == pytest.approx(5.0) and m.ape_translation_m == pytest.approx(0.0, abs=1e-9)

    scaled = gt.poses.copy()
    scaled[:, :3, 3] *= 0.25  # a monocular estimate at a quarter of the scale
    m = trajectory_errors(gt, Trajectory(gt.timestamps, scaled), "sim3")
    assert m.scale == pytest.approx(4.0) and m.ape_translation_m < 1e-9 and m.rpe_translation_m < 1e-9
    assert trajectory_errors(gt, Trajectory(gt.timestamps, scaled), "none").ape_translation_m > 0.05


@requires("evo")
def test_metrics_skip_alignment_of_two_poses_and_refuse_disjoint_times():
    from superpoint_dpu.evaluation.trajectory_metrics import (
        TrajectoryMetricsError,
        evaluate_trajectory,
        trajectory_errors,
    )

    gt = _gt_like()
    pair = Trajectory(gt.timestamps[:2], gt.poses[:2])
    out = evaluate_trajectory(gt, pair)
    assert "at least 3 poses" in out["se3"]["skipped"] and out["none"]["rpe_pairs"] == 1
    with pytest.raises(TrajectoryMetricsError, match="associate"):
        trajectory_errors(gt, Trajectory(gt.timestamps + 50.0, gt.poses))


def test_roll_pitch_yaw_of_a_known_rotation():
    from superpoint_dpu.evaluation.plots import roll_pitch_yaw

    r = rotation([0, 0, 1], 30) @ rotation([0, 1, 0], 10) @ rotation([1, 0, 0], -20)
    np.testing.assert_allclose(roll_pitch_yaw(rigid(r, [0, 0, 0])[None])[0], [-20, 10, 30], atol=1e-9)


# ---------------------------------------------------------------- real frames


def test_monocular_odometry_on_real_tum_frames(tmp_path, torch_backend):
    from superpoint_dpu.runtime.pipeline import SuperPoint

    report = vo.evaluate_odometry(load_sequence(FR2), SuperPoint(torch_backend), tmp_path, progress=False)
    assert report["mode"] == "mono" and report["primary"] == "sim3" and report["failed_steps"] == 0
    sim3 = report["metrics"]["sim3"]
    assert sim3["poses"] == 4 and sim3["rpe_rotation_deg"] < 3.0 and sim3["ape_translation_m"] < 0.1


@requires("evo", "torch")
def test_cli_eval_vo_rgbd_on_icl_frames(tmp_path, capsys):
    from superpoint_dpu.cli import main

    assert main(["eval", "vo", str(ICL_TUM), "--backend", "torch", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "rgbd" in printed and "0 failed step(s) of 1" in printed
    report = json.loads((tmp_path / "metrics.json").read_text())
    step = report["steps"][0]
    assert step["ok"] and step["inliers"] >= 10
    none = report["metrics"]["none"]
    # frames 1 and 3 are 0.94 m and 42 degrees apart
    assert none["rpe_translation_m"] < 0.10 and none["rpe_rotation_deg"] < 3.0
    assert read_tum_trajectory(tmp_path / "trajectory.txt").poses.shape == (2, 4, 4)
    assert (tmp_path / "trajectory.png").is_file() and (tmp_path / "rpy.png").is_file()


def test_cli_eval_vo_reports_bad_folders(tmp_path, capsys):
    from superpoint_dpu.cli import main

    assert main(["eval", "vo", str(tmp_path), "--backend", "torch"]) == 2
    assert "not a sequence folder" in capsys.readouterr().err


def test_odometry_modules_import_nothing_heavy():
    from conftest import heavy_imports

    modules = ["superpoint_dpu.evaluation." + m for m in ("odometry", "sequences", "plots", "trajectory_metrics")]
    assert heavy_imports(modules, ("torch", "onnxruntime", "matplotlib", "evo")) == []
