"""pairs make: H_1_k maps view 1 onto view k (a known point lands where H says, with and without photometric
changes), the same seed writes the same bytes, and eval hpatches reads the result unchanged."""

import json

import cv2
import numpy as np
import pytest

from superpoint_dpu.core.errors import ConfigError
from superpoint_dpu.evaluation.homography import read_homography
from superpoint_dpu.evaluation.hpatches import list_pairs
from superpoint_dpu.evaluation.pairs import make_pairs, overlap

SIZE = (96, 128)


def _blobs(path, points, shape=(300, 400)):
    """A dark photograph with bright Gaussian blobs at ``points`` (x, y), saved to ``path``."""
    ys, xs = np.mgrid[0 : shape[0], 0 : shape[1]]
    image = np.zeros(shape, np.float64)
    for x, y in points:
        image += 200.0 * np.exp(-((xs - x) ** 2 + (ys - y) ** 2) / (2 * 3.0**2))
    cv2.imwrite(str(path), np.clip(image + 20, 0, 255).astype(np.uint8))


def _centroid(image, near, radius=6):
    """The intensity-weighted centre (x, y) of the blob around ``near``."""
    x0, y0 = int(round(near[0])), int(round(near[1]))
    patch = image[max(0, y0 - radius) : y0 + radius + 1, max(0, x0 - radius) : x0 + radius + 1].astype(np.float64)
    weights = np.clip(patch - np.median(image), 0, None)
    ys, xs = np.mgrid[max(0, y0 - radius) : y0 + radius + 1, max(0, x0 - radius) : x0 + radius + 1]
    return np.array([(weights * xs).sum() / weights.sum(), (weights * ys).sum() / weights.sum()])


def _warp(h, p):
    q = h @ np.array([p[0], p[1], 1.0])
    return q[:2] / q[2]


@pytest.mark.parametrize("kind", ["viewpoint", "illumination"])
def test_h_maps_view_1_onto_view_k(tmp_path, kind):
    _blobs(tmp_path / "photo.png", [(200, 150)])
    made = make_pairs(
        [tmp_path / "photo.png"], tmp_path / "out", per_image=8, seed=3, size=SIZE, kinds=(kind,), progress=False
    )
    folder = tmp_path / "out" / ("v_photo" if kind == "viewpoint" else "i_photo")
    view1 = cv2.imread(str(folder / "1.png"), cv2.IMREAD_GRAYSCALE)
    p1 = _centroid(view1, np.unravel_index(np.argmax(view1), view1.shape)[::-1])
    assert np.allclose(p1, [(SIZE[1] - 1) / 2, (SIZE[0] - 1) / 2], atol=0.3)  # the photograph's centre
    checked = 0
    for k in range(2, 10):
        h = read_homography(folder / f"H_1_{k}")
        expected = _warp(h, p1)
        if not (8 <= expected[0] < SIZE[1] - 8 and 8 <= expected[1] < SIZE[0] - 8):
            continue
        viewk = cv2.imread(str(folder / f"{k}.png"), cv2.IMREAD_GRAYSCALE)
        assert np.linalg.norm(_centroid(viewk, expected) - expected) < 0.5, (k, made.sequences[folder.name][k - 2])
        checked += 1
        if kind == "illumination":
            assert np.array_equal(h, np.eye(3))
    assert checked >= 5


def test_the_same_seed_gives_the_same_bytes_and_another_seed_other_views(tmp_path):
    _blobs(tmp_path / "a.png", [(120, 80), (300, 200), (200, 150)])
    runs = [
        make_pairs(
            [tmp_path / "a.png"],
            tmp_path / name,
            per_image=3,
            seed=seed,
            size=SIZE,
            kinds=("viewpoint", "illumination"),
            progress=False,
        )
        for name, seed in (("one", 7), ("two", 7), ("three", 8))
    ]
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("*") if p.is_file())
    assert len(files) == 2 * (1 + 3 + 3) + 1
    for f in files:
        if f.name == "pairs.json":  # names its own folder
            one, two = (json.loads((tmp_path / run / f).read_text()) for run in ("one", "two"))
            assert {**one, "out": ""} == {**two, "out": ""}
        else:
            assert (tmp_path / "one" / f).read_bytes() == (tmp_path / "two" / f).read_bytes(), f
    assert (tmp_path / "one" / "v_a" / "H_1_2").read_text() != (tmp_path / "three" / "v_a" / "H_1_2").read_text()
    assert runs[0].pairs == 6 and json.loads((tmp_path / "one" / "pairs.json").read_text())["seed"] == 7


def test_views_overlap_the_reference_and_hpatches_reads_them(tmp_path):
    _blobs(tmp_path / "b.png", [(100, 100)], shape=(360, 480))
    make_pairs([tmp_path / "b.png"], tmp_path / "out", per_image=6, seed=0, size=SIZE, progress=False)
    entries = list_pairs(tmp_path / "out")
    assert [e[0] for e in entries] == [f"v_b/1-{k}" for k in range(2, 8)]
    for _, _, _, h_file in entries:
        assert overlap(read_homography(h_file), SIZE) >= 0.5


def test_bad_arguments_are_refused(tmp_path):
    _blobs(tmp_path / "c.png", [(100, 100)])
    with pytest.raises(ConfigError, match="multiples of 8"):
        make_pairs([tmp_path / "c.png"], tmp_path / "o", size=(100, 128), progress=False)
    with pytest.raises(ConfigError, match="--per-image"):
        make_pairs([tmp_path / "c.png"], tmp_path / "o", per_image=0, progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="no images"):
        make_pairs([tmp_path / "empty"], tmp_path / "o2", progress=False)
    with pytest.raises(ConfigError, match="--kind"):
        make_pairs([tmp_path / "c.png"], tmp_path / "o", kinds=("zoom",), progress=False)
