"""Preprocessing, the pipeline object, and bad inputs."""

import cv2
import numpy as np
import pytest
from conftest import BOAT, TUM

from superpoint_dpu.core.errors import ImageError
from superpoint_dpu.core.io import read_image
from superpoint_dpu.runtime.pipeline import SuperPoint
from superpoint_dpu.runtime.preprocess import preprocess, quantize_input, to_grey_float


@pytest.fixture(scope="module")
def sp(torch_backend):
    return SuperPoint(torch_backend)


def test_preprocess_crops_centred_to_multiples_of_8():
    image = np.zeros((101, 67), np.uint8)
    pre = preprocess(image)
    assert pre.size == (96, 64) and pre.offset == (1, 2) and pre.source_size == (101, 67)
    assert pre.image.dtype == np.float32


def test_keypoints_are_in_the_callers_pixel_frame(sp):
    base = read_image(TUM[1])[:240, :320]
    ref = sp.detect(base)
    # Pad by 3 px left and 5 px top (and a little on the other sides): sizes are no longer multiples of 8.
    padded = cv2.copyMakeBorder(base, 5, 2, 3, 4, cv2.BORDER_REFLECT)
    assert padded.shape[0] % 8 and padded.shape[1] % 8
    pre = preprocess(padded)
    assert pre.offset == (3, 3) and pre.size == (240, 320)
    got = sp.detect(padded)
    # the crop starts at (3, 3) in the padded image; the original at (3, 5): content shifted by 2 rows
    crop_in_base = padded[3:243, 3:323]
    direct = sp.detect(crop_in_base)
    np.testing.assert_array_equal(got.keypoints, direct.keypoints + [3, 3])
    # and the same scene points land at the same place of the original picture (shift (3, 5))
    shared = set(map(tuple, (got.keypoints - [3, 5]).astype(int))) & set(map(tuple, ref.keypoints.astype(int)))
    assert len(shared) > 0.5 * len(ref.keypoints)


def test_colour_and_16_bit_images_equal_their_grey_version(sp):
    colour = read_image(BOAT / "1.png")[:200, :256]
    assert colour.ndim == 3 and colour.shape[2] == 3
    grey = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)
    f_colour, f_grey = sp.detect(colour), sp.detect(grey)
    np.testing.assert_array_equal(f_colour.keypoints, f_grey.keypoints)
    bgra = cv2.cvtColor(colour, cv2.COLOR_BGR2BGRA)
    np.testing.assert_array_equal(sp.detect(bgra).keypoints, f_grey.keypoints)
    sixteen = grey.astype(np.uint16) * 257  # same intensities on the 16-bit scale
    f16 = sp.detect(sixteen)
    np.testing.assert_allclose(to_grey_float(sixteen), to_grey_float(grey), atol=1e-6)
    assert abs(len(f16) - len(f_grey)) <= 2
    floats = grey.astype(np.float32) / 255
    np.testing.assert_array_equal(sp.detect(floats).keypoints, f_grey.keypoints)


def test_constant_and_black_images_give_no_keypoints(sp):
    for value in (0, 128, 255):
        feats = sp.detect(np.full((64, 80), value, np.uint8))
        assert len(feats) == 0 and feats.keypoints.shape == (0, 2) and feats.descriptors.shape == (0, 256)


@pytest.mark.parametrize(
    "image, match",
    [
        (np.zeros((12, 40), np.uint8), "at least 16x16"),
        (np.zeros((40, 15), np.uint8), "at least 16x16"),
        (np.zeros((0, 0), np.uint8), "empty"),
        (np.zeros((32, 32, 2), np.uint8), "grey"),
        (np.zeros((32, 32), np.int32), "dtype"),
        (np.full((32, 32), 3.0, np.float32), r"\[0, 1\]"),
        (np.full((32, 32), np.nan, np.float32), "finite"),
        ("not an array", "does not exist"),
    ],
)
def test_bad_images_raise_image_error(sp, image, match):
    with pytest.raises(ImageError, match=match):
        sp.detect(image)


def test_a_file_that_is_not_an_image(sp, tmp_path):
    path = tmp_path / "notes.png"
    path.write_text("hello")
    with pytest.raises(ImageError, match="not an image"):
        sp.detect(path)
    empty = tmp_path / "empty.jpg"
    empty.write_bytes(b"")
    with pytest.raises(ImageError, match="not an image"):
        read_image(empty)


def test_quantize_input_rounds_half_up_and_saturates():
    image = np.array([[0.0, 1 / 128, 1.5 / 128, 2.5 / 128, 0.5, 1.0, 127.5 / 128]], np.float32)
    q = quantize_input(np.repeat(image, 2, axis=0), 7)
    assert q.dtype == np.int8 and q.shape == (1, 2, 7, 1)
    np.testing.assert_array_equal(q[0, 0, :, 0], [0, 1, 2, 3, 64, 127, 127])
    np.testing.assert_array_equal(quantize_input(image, 6)[0, 0, :, 0], [0, 1, 1, 1, 32, 64, 64])


def test_features_carry_timings_and_placement(sp):
    feats = sp.detect(read_image(TUM[0])[:160, :160])
    assert feats.backend == "torch" and feats.softmax == "ps" and feats.image_size == (160, 160)
    for stage in ("preprocess", "backend", "softmax", "nms", "descriptors", "total"):
        assert feats.timings[stage] >= 0
    assert feats.descriptors.dtype == np.float32 and len(feats.scores) == len(feats)
    assert np.all(np.diff(feats.scores) <= 0)
