"""The offset check of detected box pairs (networks.pair_offset) against OpenCV and a known shift."""
import cv2
import numpy as np
import pytest

from networks.pair_offset import matched_offset, realign_far_pairs, zncc_profile

H, W = 120, 400


def _pair(shift: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (H, W + 120)).astype(np.float32), (5, 5), 1.5)
    return tex[:, :W].copy(), tex[:, shift:shift + W].copy()


def test_profile_is_opencv_normalised_correlation_on_a_rectangle():
    left, right = _pair(29)
    mask = np.zeros((H, W), bool)
    mask[30:80, 150:260] = True
    v, u = np.nonzero(mask)
    shifts = np.arange(0, 120)
    ours = zncc_profile(left, right, v, u, shifts)
    # TM_CCOEFF_NORMED at x = 150 - s is the same ZNCC of the 50 x 110 patch with the right image
    ref = cv2.matchTemplate(right[30:80, :260], left[30:80, 150:260], cv2.TM_CCOEFF_NORMED)[0]
    np.testing.assert_allclose(ours, ref[150 - shifts], atol=1e-5)
    assert int(np.nanargmax(ours)) == 29


def test_matched_offset_finds_the_shift_of_an_irregular_mask():
    left, right = _pair(53, seed=3)
    yy, xx = np.mgrid[:H, :W]
    mask = (yy - 60) ** 2 / 40 ** 2 + (xx - 250) ** 2 / 90 ** 2 < 1  # 11k pixels: subsampled
    assert matched_offset(left, right, mask, 192) == 53.0


def test_matched_offset_without_pixels_or_texture_is_none():
    left, right = _pair(10)
    assert matched_offset(left, right, np.zeros((H, W), bool), 50) is None
    mask = np.zeros((H, W), bool)
    mask[10:20, 0:4] = True
    flat = np.full((H, W), 7.0, np.float32)
    assert matched_offset(flat, flat, mask, 2) is None  # no texture: no correlation is defined


def test_matched_offset_counts_only_shifts_that_keep_half_the_mask_in_view():
    left, right = _pair(10)
    mask = np.zeros((H, W), bool)
    mask[10:20, 0:4] = True  # at the true shift, 10, all of it falls left of the right image
    assert matched_offset(left, right, mask, 60) in (0.0, 1.0, 2.0)


def _row(line: int, x1_l: float, x2_l: float, offset: float) -> dict:
    return {"line": line, "roi_left_x1": x1_l, "roi_left_y1": 30.0, "roi_left_x2": x2_l, "roi_left_y2": 80.0,
            "roi_right_x1": x1_l - offset, "roi_right_y1": 30.0, "roi_right_x2": x2_l - offset - 3.0,
            "roi_right_y2": 80.0}


def test_only_pairs_beyond_the_share_are_moved_to_the_match():
    shift = 41
    grey_left, grey_right = _pair(shift, seed=5)
    left, right = np.repeat(grey_left[..., None], 3, 2), np.repeat(grey_right[..., None], 3, 2)
    masks = np.zeros((H, W), np.uint16)
    masks[30:80, 150:250] = 1
    masks[30:80, 260:360] = 2
    far = _row(1, 150.0, 250.0, shift + 30.0)  # 30 % of the width off
    near = _row(2, 260.0, 360.0, shift + 5.0)  # 5 % off: iDispNet's to correct
    out, moved = realign_far_pairs([far, near], left.astype(np.uint8), right.astype(np.uint8), masks, 0.1, 120)
    assert moved == 1
    assert out[0]["roi_left_x1"] - out[0]["roi_right_x1"] == pytest.approx(shift)
    # moved, not resized, and on the same rows
    assert out[0]["roi_right_x2"] - out[0]["roi_right_x1"] == pytest.approx(far["roi_right_x2"] - far["roi_right_x1"])
    assert (out[0]["roi_right_y1"], out[0]["roi_right_y2"]) == (30.0, 80.0)
    assert out[1] == near
    same, none = realign_far_pairs([far, near], left.astype(np.uint8), right.astype(np.uint8), masks, 0.0, 120)
    assert none == 0 and same == [far, near]
