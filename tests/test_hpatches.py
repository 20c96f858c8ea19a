"""HPatches metrics on cases with known answers, the HPatches-layout loader, and `eval hpatches`."""

import json
import math

import cv2
import numpy as np
import pytest
from conftest import BOAT

from superpoint_dpu.core.contract import PostprocessConfig
from superpoint_dpu.core.errors import ConfigError
from superpoint_dpu.core.io import read_image
from superpoint_dpu.evaluation.detector_metrics import (
    aggregate,
    matching_metrics,
    pair_metrics,
    repeatability,
    shared_top_k,
    visible,
)
from superpoint_dpu.evaluation.homography import read_homography, warp_points
from superpoint_dpu.evaluation.hpatches import input_grid_pair, list_pairs, load_pair, noisy_pair
from superpoint_dpu.evaluation.hpatches_eval import evaluate_hpatches, format_report, resolve_size
from superpoint_dpu.runtime.pipeline import Features, SuperPoint

SHIFT = np.array([[1.0, 0, 5], [0, 1, -2], [0, 0, 1]])
PERSPECTIVE = np.array([[0.9, 0.05, 12.0], [-0.04, 1.1, -7.0], [2e-4, -1e-4, 1.0]])


def _features(points, scores=None, descriptors=None):
    points = np.asarray(points, np.float32).reshape(-1, 2)
    scores = np.linspace(1.0, 0.5, len(points)).astype(np.float32) if scores is None else np.asarray(scores)
    return Features(points, scores, descriptors, (0, 0))


def _unit(rng, n):
    d = rng.standard_normal((n, 256)).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_identity_gives_full_repeatability_and_no_error():
    points = np.array([[3, 4], [50, 60], [10.5, 70.25], [99, 0]])
    out = repeatability(points, points, np.eye(3))
    assert out == {"repeatability": 1.0, "localisation_error": 0.0, "count1": 4, "count2": 4, "n1": 4, "n2": 4}


def test_shift_with_hand_placed_points():
    kp1 = np.array([[10, 10], [20, 20], [30, 30], [40, 40]], float)
    # exact, 0.5 px off, 2*sqrt(2) = 2.83 px off (still within 3), far away
    kp2 = np.array([[15, 8], [25.5, 18], [37, 30], [100, 100]], float)
    out = repeatability(kp1, kp2, SHIFT)
    assert (out["count1"], out["count2"], out["n1"], out["n2"]) == (3, 3, 4, 4)
    assert out["repeatability"] == pytest.approx(6 / 8)
    assert out["localisation_error"] == pytest.approx((2 * 0.5 + 2 * math.sqrt(8)) / 6)
    assert repeatability(kp1, kp2, SHIFT, epsilon=1.0)["repeatability"] == pytest.approx(4 / 8)


def test_counts_are_per_image_and_epsilon_is_inclusive():
    kp1 = np.array([[0, 0], [2, 0]], float)  # both within 3 px of the single point of image 2
    kp2 = np.array([[1, 0]], float)
    out = repeatability(kp1, kp2, np.eye(3))
    assert (out["count1"], out["count2"]) == (2, 1)
    assert out["repeatability"] == pytest.approx(3 / 3)
    assert repeatability(np.array([[0, 0]]), np.array([[3, 0]]), np.eye(3))["count1"] == 1
    assert repeatability(np.array([[0, 0]]), np.array([[3.001, 0]]), np.eye(3))["count1"] == 0


def test_empty_sets_and_bad_epsilon():
    empty = np.zeros((0, 2))
    out = repeatability(empty, np.array([[1.0, 1.0]]), np.eye(3))
    assert out["repeatability"] == 0.0 and math.isnan(out["localisation_error"]) and out["n2"] == 1
    far = repeatability(np.array([[0.0, 0.0]]), np.array([[50.0, 50.0]]), np.eye(3))
    assert far["repeatability"] == 0.0 and math.isnan(far["localisation_error"])
    with pytest.raises(ConfigError, match="epsilon"):
        repeatability(empty, empty, np.eye(3), epsilon=0)


def test_visibility_and_shared_top_k():
    h = np.array([[1.0, 0, 50], [0, 1, 0], [0, 0, 1]])  # x2 = x1 + 50 in a 100 x 80 (W x H) image 2
    points = np.array([[49.9, 10], [50, 10], [0, 0], [10, 79.9], [10, 80], [-50, 5], [20, 30]])
    np.testing.assert_array_equal(visible(points, h, 80, 100), [True, False, True, True, False, True, True])
    scores = np.array([0.9, 1.0, 0.2, 0.5, 0.8, 0.5, 0.7])
    np.testing.assert_array_equal(shared_top_k(points, scores, h, (80, 100), None), [0, 6, 3, 5, 2])
    np.testing.assert_array_equal(shared_top_k(points, scores, h, (80, 100), 3), [0, 6, 3])
    with pytest.raises(ConfigError, match="top-k"):
        shared_top_k(points, scores, h, (80, 100), 0)


def test_matching_metrics_on_exact_correspondences():
    rng = np.random.default_rng(1)
    kp1 = rng.uniform([0, 0], [320, 240], (60, 2))
    kp2 = warp_points(kp1, PERSPECTIVE)
    desc = _unit(rng, 60)
    perm = rng.permutation(60)
    # two wrong correspondences: points 0 and 1 swap their descriptors in image 2
    wrong = desc.copy()
    wrong[[0, 1]] = wrong[[1, 0]]
    out = matching_metrics(kp1, desc, kp2[perm], wrong[perm], PERSPECTIVE, 240, 320)
    assert out["matches"] == 60
    assert out["precision@1px"] == pytest.approx(58 / 60) and out["precision@3px"] == pytest.approx(58 / 60)
    assert out["homography@1px"] == 1.0 and out["corner_error"] < 1e-3
    none = matching_metrics(kp1[:3], desc[:3], kp2[:3], desc[:3], PERSPECTIVE, 240, 320)
    assert none["matches"] == 3 and none["homography@5px"] == 0.0 and none["corner_error"] == float("inf")


def test_pair_metrics_keep_only_shared_points():
    rng = np.random.default_rng(2)
    kp1 = np.array([[10, 10], [20, 20], [30, 30], [95, 40]], float)  # the last one leaves image 2 (W = 100)
    kp2 = warp_points(kp1, SHIFT)
    desc = _unit(rng, 4)
    row = pair_metrics(
        _features(kp1, descriptors=desc), _features(kp2, descriptors=desc), SHIFT, (80, 100), (80, 100), top_k=1000
    )
    assert (row["keypoints1"], row["keypoints2"]) == (3, 4)  # point 4 of image 2 maps back to x = 95 (inside)
    assert row["repeatability"] == pytest.approx(6 / 7) and row["localisation_error"] == 0.0
    assert row["matches"] == 3 and row["precision@3px"] == 1.0
    top = pair_metrics(
        _features(kp1, descriptors=desc), _features(kp2, descriptors=desc), SHIFT, (80, 100), (80, 100), top_k=2
    )
    assert (top["keypoints1"], top["keypoints2"], top["repeatability"]) == (2, 2, 1.0)


def test_aggregate_pools_precision_and_skips_undefined_localisation():
    base = {
        "keypoints1": 10,
        "keypoints2": 20,
        "homography@1px": 0.0,
        "homography@3px": 1.0,
        "homography@5px": 1.0,
        "corner_error": 2.0,
    }
    rows = [
        dict(
            base, repeatability=0.5, localisation_error=1.0, matches=10, **{"precision@1px": 0.5, "precision@3px": 1.0}
        ),
        dict(
            base,
            repeatability=0.0,
            localisation_error=float("nan"),
            matches=30,
            **{"precision@1px": 0.0, "precision@3px": 0.0},
        ),
    ]
    m = aggregate(rows)
    assert m["repeatability"] == 0.25 and m["localisation_error"] == 1.0 and m["pairs"] == 2
    assert m["MMA@3px"] == 0.5 and m["matching_precision"] == pytest.approx(10 / 40)
    assert m["MMA@1px"] == 0.25 and m["matches"] == 20 and m["keypoints"] == 15 and m["homography@3px"] == 1.0
    with pytest.raises(ConfigError):
        aggregate([])


def _photometric_error(pair, h):
    """Mean |image 2 - image 1 warped by h| (grey, [0, 1]) where the warp is defined, away from its edge."""
    g1, g2 = (cv2.cvtColor(im, cv2.COLOR_BGR2GRAY).astype(np.float32) / 255 for im in (pair.image1, pair.image2))
    size = (g2.shape[1], g2.shape[0])
    warped = cv2.warpPerspective(g1, h, size, flags=cv2.INTER_LINEAR)
    mask = cv2.erode(cv2.warpPerspective(np.ones_like(g1), h, size), np.ones((7, 7), np.uint8)) > 0.99
    return float(np.abs(warped - g2)[mask].mean())


def test_fit_mode_adapts_the_homography():
    entry = list_pairs(BOAT)[0]
    native, fitted = load_pair(entry), load_pair(entry, (240, 320))
    assert fitted.image1.shape[:2] == (240, 320) and fitted.image2.shape[:2] == (240, 320)
    stored = read_homography(BOAT / "H_1_2")
    np.testing.assert_allclose(native.h, stored / stored[2, 2])
    # the adapted H aligns the fitted images better than the same H moved by one pixel either way
    best = _photometric_error(fitted, fitted.h)
    assert best < 0.05
    for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        moved = np.array([[1.0, 0, dx], [0, 1, dy], [0, 0, 1]]) @ fitted.h
        assert _photometric_error(fitted, moved) > best * 1.5, (dx, dy)
    assert fitted.sequence == "boat_gf"


def _layout(tmp_path):
    """v_shift: image 2 is image 1 moved by (-16, -8) px; i_same: image 2 is image 1."""
    image = read_image(BOAT / "1.png")
    dx, dy = 16, 8
    first = image[200:440, 250:570]
    for name, second, h in (
        ("v_shift", image[200 + dy : 440 + dy, 250 + dx : 570 + dx], np.array([[1.0, 0, -dx], [0, 1, -dy], [0, 0, 1]])),
        ("i_same", first, np.eye(3)),
    ):
        folder = tmp_path / name
        folder.mkdir(parents=True)
        cv2.imwrite(str(folder / "1.png"), first)
        cv2.imwrite(str(folder / "2.png"), second)
        np.savetxt(folder / "H_1_2", h)
    return tmp_path


def test_evaluate_on_a_synthetic_shift_and_an_identical_pair(tmp_path, torch_backend):
    root = _layout(tmp_path)
    sp = SuperPoint(torch_backend, max_keypoints=None)
    report = evaluate_hpatches(sp, root, ("ps", "ps-sparse"), size="native", top_k=300, progress=False)
    assert report.configurations == ["torch ps", "torch ps-sparse"] and report.mode == "native"
    same, shift = report.rows[0], report.rows[1]
    assert same["pair"] == "i_same/1-2" and shift["pair"] == "v_shift/1-2"
    assert same["torch ps"] == same["torch ps-sparse"]
    s = same["torch ps"]
    assert s["repeatability"] == 1.0 and s["localisation_error"] == 0.0 and s["precision@1px"] == 1.0
    assert s["homography@1px"] == 1.0 and s["keypoints1"] == 300
    t = shift["torch ps"]
    assert t["repeatability"] > 0.8 and t["localisation_error"] < 0.5 and t["homography@3px"] == 1.0
    assert t["precision@3px"] > 0.9, t
    assert set(report.subsets) == {"illumination", "viewpoint"}
    assert report.subsets["illumination"]["torch ps"]["repeatability"] == 1.0
    assert report.means["torch ps"]["repeatability"] == pytest.approx((1.0 + t["repeatability"]) / 2)
    text = format_report(report)
    assert "v_shift/1-2" in text and "torch ps-sparse" in text and "Table I" in text


def test_resize_rules():
    assert resolve_size(None, None) == (480, 640)
    assert resolve_size(None, (120, 160)) == (120, 160)
    assert resolve_size("native", None) is None
    assert resolve_size((240, 320), None) == (240, 320)
    with pytest.raises(ConfigError, match="native size"):
        resolve_size("native", (480, 640))
    with pytest.raises(ConfigError, match="--size 480x640"):
        resolve_size((240, 320), (480, 640))
    with pytest.raises(ConfigError, match="multiples of 8"):
        resolve_size((250, 320), None)


def test_cli_writes_strict_json_and_refuses_bad_options(tmp_path, capsys, weights_path):
    from superpoint_dpu.cli import main

    root = _layout(tmp_path / "pairs")
    out = tmp_path / "hp.json"
    argv = ["eval", "hpatches", str(root), "--weights", str(weights_path), "--size", "240x320", "--top-k", "200"]
    assert main(argv + ["--means-only", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "torch ps" in printed and "fitted to 240x320" in printed and "v_shift/1-2" not in printed

    def no_constants(name):
        raise AssertionError(f"non-standard JSON constant {name}")

    data = json.loads(out.read_text(), parse_constant=no_constants)
    assert data["size"] == [240, 320] and len(data["rows"]) == 2 and data["top_k"] == 200
    assert data["rows"][0]["torch ps"]["keypoints1"] <= 200
    assert main(argv + ["--softmax", "dpu"]) == 2
    assert "dpu" in capsys.readouterr().err
    assert main(["eval", "hpatches", str(root), "--size", "250x320"]) == 2
    assert "multiples of 8" in capsys.readouterr().err


class _Counting:
    """An anchor detector that counts its detections."""

    def __init__(self, kind="sift"):
        from superpoint_dpu.evaluation.anchors import OpenCvDetector

        self.inner = OpenCvDetector(kind, 500)
        self.backend = self.inner
        self.has_placements = False
        self.calls = 0

    def detect_placements(self, image, placements):
        self.calls += 1
        return self.inner.detect_placements(image, placements)


def _sequences(tmp_path):
    from superpoint_dpu.evaluation.pairs import make_pairs

    photo = read_image(BOAT / "1.png")
    cv2.imwrite(str(tmp_path / "boat.png"), photo)
    make_pairs(
        [tmp_path / "boat.png"],
        tmp_path / "pairs",
        per_image=3,
        seed=0,
        size=(240, 320),
        kinds=("viewpoint", "illumination"),
        progress=False,
    )
    return tmp_path / "pairs"


def test_sift_and_orb_anchor_rows_go_through_the_same_metrics(tmp_path):
    from superpoint_dpu.evaluation.anchors import OpenCvDetector

    root = _sequences(tmp_path)
    for kind in ("sift", "orb"):
        report = evaluate_hpatches(OpenCvDetector(kind, 1000), root, size=(240, 320), progress=False)
        assert report.configurations == [kind] and len(report.rows) == 6
        assert report.subsets["illumination"][kind]["homography@3px"] == 1.0  # H = identity, photometry only
        assert report.means[kind]["homography@3px"] >= 0.5
    bits = np.random.default_rng(0).integers(0, 256, size=(20, 32), dtype=np.uint8)
    signs = np.unpackbits(bits, axis=1).astype(np.float32) * 2 - 1
    unit = signs / np.linalg.norm(signs, axis=1, keepdims=True)
    hamming = np.unpackbits(bits[:, None, :] ^ bits[None, :, :], axis=2).sum(-1)
    l2 = ((unit[:, None, :] - unit[None, :, :]) ** 2).sum(-1)
    np.testing.assert_allclose(l2, 4.0 * hamming / 256, atol=1e-5)  # the L2 order is the Hamming order


def test_a_reference_runs_once_and_an_interrupted_run_resumes(tmp_path, monkeypatch):
    root = _sequences(tmp_path)
    counting = _Counting()
    full = evaluate_hpatches(counting, root, size=(240, 320), progress=False, cache=tmp_path / "cache")
    assert counting.calls == 1 + 6  # v_boat and i_boat share their reference image: one run, then six views
    assert len(list((tmp_path / "cache").glob("*__1-*.json"))) == 6
    for path in sorted((tmp_path / "cache").glob("v_boat__*.json"))[1:]:
        path.unlink()  # as if interrupted after three pairs
    again = _Counting()
    resumed = evaluate_hpatches(again, root, size=(240, 320), progress=False, cache=tmp_path / "cache")
    assert again.calls == 1 + 2 and json.dumps(resumed.to_dict()) == json.dumps(full.to_dict())
    assert format_report(resumed) == format_report(full)  # per-pair lines too, NaN where undefined
    with pytest.raises(ConfigError, match="holds rows of another run.*top_k"):
        evaluate_hpatches(_Counting(), root, size=(240, 320), top_k=10, progress=False, cache=tmp_path / "cache")
    with pytest.raises(ConfigError, match="holds rows of another run.*weights"):  # same backend, other weights
        evaluate_hpatches(_Counting(), root, size=(240, 320), weights="0" * 64, cache=tmp_path / "cache")
    other = _Counting()
    other.config = PostprocessConfig(threshold=0.02)  # a pipeline's detection settings, here another threshold
    with pytest.raises(ConfigError, match="holds rows of another run.*detection"):
        evaluate_hpatches(other, root, size=(240, 320), cache=tmp_path / "cache")


def test_grey_noise_moves_every_image_by_one_level_the_same_way_each_time(tmp_path):
    root = _sequences(tmp_path)
    pair = load_pair(list_pairs(root)[0], (240, 320))
    noisy = noisy_pair(pair, 0)
    step = noisy.image1.astype(int) - pair.image1.astype(int)
    assert np.abs(step).max() == 1 and (step != 0).mean() > 0.5 and np.array_equal(noisy.h, pair.h)
    assert np.array_equal(noisy_pair(pair, 0).image2, noisy.image2)  # seeded by the seed and the image
    assert not np.array_equal(noisy_pair(pair, 1).image2, noisy.image2)
    clean = evaluate_hpatches(_Counting(), root, size=(240, 320), progress=False)
    counting = _Counting()
    moved = evaluate_hpatches(counting, root, size=(240, 320), progress=False, grey_noise=0, cache=tmp_path / "c")
    assert counting.calls == 1 + 6 and moved.grey_noise == 0 and "grey level (seed 0)" in format_report(moved)
    assert [r["pair"] for r in moved.rows] == [r["pair"] for r in clean.rows]
    assert json.dumps(moved.rows) != json.dumps(clean.rows)  # SIFT sees the noise
    again = evaluate_hpatches(_Counting(), root, size=(240, 320), progress=False, grey_noise=0, cache=tmp_path / "c")
    assert json.dumps(again.to_dict()) == json.dumps(moved.to_dict())
    with pytest.raises(ConfigError, match="holds rows of another run.*grey_noise"):
        evaluate_hpatches(_Counting(), root, size=(240, 320), progress=False, cache=tmp_path / "c")


def test_input_grid_puts_every_image_on_the_int8_input_codes(tmp_path):
    root = _sequences(tmp_path)
    pair = load_pair(list_pairs(root)[0], (240, 320))
    grid = input_grid_pair(pair, 7)
    codes = grid.image1 * 128
    assert grid.image1.dtype == np.float32 and np.array_equal(codes, np.round(codes)) and np.array_equal(grid.h, pair.h)
    grey = cv2.cvtColor(pair.image1, cv2.COLOR_BGR2GRAY) if pair.image1.ndim == 3 else pair.image1
    assert np.array_equal(codes, np.minimum(np.floor(grey / 255.0 * 128 + 0.5), 127))
    report = evaluate_hpatches(_Counting(), root, size=(240, 320), progress=False, input_grid=7, cache=tmp_path / "c")
    assert report.input_grid == 7 and "input grid at fix point 7" in format_report(report)
    with pytest.raises(ConfigError, match="holds rows of another run.*input_grid"):
        evaluate_hpatches(_Counting(), root, size=(240, 320), progress=False, cache=tmp_path / "c")


def test_the_input_grid_changes_nothing_for_the_int8_model_and_something_for_fp32(tmp_path, int8_model, torch_backend):
    from conftest import INT8_SIZE

    from superpoint_dpu.runtime.emulation import EmulationBackend

    root = _sequences(tmp_path)
    emulation = SuperPoint(EmulationBackend(int8_model.model))
    fix_point = emulation.backend.input.fix_point
    clean, grid = (
        evaluate_hpatches(emulation, root, size=INT8_SIZE, progress=False, input_grid=g) for g in (None, fix_point)
    )
    assert json.dumps(clean.rows) == json.dumps(grid.rows)  # the DPU input sees the same codes either way
    fp32 = SuperPoint(torch_backend)
    clean, grid = (evaluate_hpatches(fp32, root, size=INT8_SIZE, progress=False, input_grid=g) for g in (None, 7))
    assert json.dumps(clean.rows) != json.dumps(grid.rows)
