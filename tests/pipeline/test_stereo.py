"""SGBM wrapper and the disparity error summary, on cases with known answers."""
from __future__ import annotations

import numpy as np

from pipeline.stereo import error_summary, sgbm_disparity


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
