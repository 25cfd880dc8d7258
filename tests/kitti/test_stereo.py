"""SGBM wrapper and the disparity error summary, on cases with known answers."""
from __future__ import annotations

import numpy as np

from kitti.stereo import error_summary, sgbm_disparity


def test_error_summary_by_hand() -> None:
    err = np.array([0.5, 1.0, 4.0, 10.0])
    gt = np.array([20.0, 20.0, 100.0, 50.0])  # 4 px > 3 but < 5 % of 100: not an outlier
    out = error_summary(err, gt, region_pixels=8)
    assert out == {"pixels": 8, "density": 0.5, "epe": 3.875, "median": 2.5, "d1": 0.25}
    assert np.isnan(error_summary(np.zeros(0), np.zeros(0), 3)["epe"])


def test_sgbm_recovers_a_known_shift() -> None:
    rng = np.random.default_rng(0)
    texture = (rng.random((120, 260)) * 255).astype(np.uint8)
    texture = np.repeat(np.repeat(texture, 2, axis=0), 2, axis=1)[:120, :260]  # features > 1 px
    shift = 12
    left = np.stack([texture[:, : 260 - shift]] * 3, axis=2)
    right = np.stack([texture[:, shift:]] * 3, axis=2)  # a point at left column x sits at x - shift
    disp = sgbm_disparity(np.ascontiguousarray(left), np.ascontiguousarray(right), num_disparities=32)
    interior = disp[10:-10, 60:-10]
    assert np.median(interior[interior > 0]) == shift
    assert (interior > 0).mean() > 0.9


def _brute_force_lr(disp_left: np.ndarray, disp_right: np.ndarray, max_diff: float) -> np.ndarray:
    import math

    h, w = disp_left.shape
    keep = np.zeros((h, w), bool)
    for y in range(h):
        for x in range(w):
            d = float(disp_left[y, x])
            if d <= 0:
                continue
            xr = math.floor(x - d + 0.5)
            if 0 <= xr < w and disp_right[y, xr] > 0 and abs(d - float(disp_right[y, xr])) <= max_diff:
                keep[y, x] = True
    return keep


def test_left_right_check_equals_a_per_pixel_loop() -> None:
    from kitti.stereo import left_right_check

    rng = np.random.default_rng(1)
    h, w = 9, 40
    # Quarter-pixel disparities hit the rounding halves (x - d = k + 0.5) and the max_diff bound exactly.
    left = rng.integers(0, 48, size=(h, w)) / 4.0
    right = np.clip(left + rng.integers(-6, 7, size=(h, w)) / 4.0, 0, None)
    right[rng.random((h, w)) < 0.1] = 0
    left[:, -3:] = w + 5  # matches left of the image
    for max_diff in (0.0, 0.5, 1.0):
        expected = _brute_force_lr(left, right, max_diff)
        assert (left_right_check(left.astype(np.float32), right.astype(np.float32), max_diff) == expected).all()
    assert 0 < expected.mean() < 1


def test_right_view_sgbm_recovers_the_shift_up_to_the_right_edge() -> None:
    from kitti.stereo import left_right_check, sgbm_disparity_right

    rng = np.random.default_rng(0)
    texture = (rng.random((120, 280)) * 255).astype(np.uint8)
    texture = np.repeat(np.repeat(texture, 2, axis=0), 2, axis=1)[:120, :280]
    shift = 12
    left = np.ascontiguousarray(np.stack([texture[:, : 280 - shift]] * 3, axis=2))
    right = np.ascontiguousarray(np.stack([texture[:, shift:]] * 3, axis=2))
    disp_l = sgbm_disparity(left, right, num_disparities=32, lr_max_diff=-1)
    disp_r = sgbm_disparity_right(left, right, num_disparities=32, lr_max_diff=-1)
    # The last 32 columns are SGBM's unsearched band in the mirrored pair: padding must cover it.
    edge = disp_r[10:-10, -30:-10]
    assert np.median(edge[edge > 0]) == shift and (edge > 0).mean() > 0.9
    keep = left_right_check(disp_l, disp_r, 1.0)
    interior = (disp_l > 0)[10:-10, 40:-10]
    assert keep[10:-10, 40:-10][interior].mean() > 0.95
    # A wrong right view is rejected.
    assert not left_right_check(disp_l, disp_r + 5, 1.0).any()
