"""``shape_prior.render.nearer_evidence`` and ``nearest_disparity_map`` against direct loops."""
from __future__ import annotations

import numpy as np

from shape_prior.render import nearer_evidence, nearest_disparity_map


def test_nearest_disparity_map_keeps_the_largest_disparity_per_pixel() -> None:
    rng = np.random.default_rng(0)
    uv = rng.uniform(-2, 12, size=(500, 2))
    d = rng.uniform(-1, 30, size=500)
    d[::17] = np.nan
    out = nearest_disparity_map(uv, d, 10, 8)
    expect = np.zeros((8, 10))
    for (u, v), di in zip(uv, d):
        iu, iv = int(np.round(u)), int(np.round(v))
        if 0 <= iu < 10 and 0 <= iv < 8 and np.isfinite(di) and di > 0:
            expect[iv, iu] = max(expect[iv, iu], di)
    np.testing.assert_array_equal(out, expect)


def test_only_a_clearly_nearer_surface_with_support_takes_pixels() -> None:
    instance = np.zeros((20, 30), np.uint16)
    instance[2:18, 2:28] = 1
    disparity = np.where(instance > 0, 20.0, 0.0)
    evidence = disparity.copy()
    evidence[4:9, 4:9] = 26.0  # nearer by 6 px (> 3 px and > 10 %): a 5x5 occluder
    evidence[12, 12] = 40.0  # one stereo outlier: no support
    evidence[4:9, 15:20] = 22.5  # nearer by 2.5 px: within the margin
    evidence[12:16, 20:24] = 0.0  # no evidence at all
    front = nearer_evidence(instance, disparity, evidence, 3.0, 0.1, 3)
    expect = np.zeros_like(front)
    expect[4:9, 4:9] = True
    np.testing.assert_array_equal(front, expect)
    # the relative margin alone: 6 px is under 10 % of a disparity of 70
    assert not nearer_evidence(instance, disparity * 3.5, evidence * 3.5 - 15.0, 3.0, 0.1, 3).any()
    # support 1 keeps the isolated outlier too
    lone = nearer_evidence(instance, disparity, evidence, 3.0, 0.1, 1)
    assert lone[12, 12] and lone[4:9, 4:9].all() and lone.sum() == 26
    # pixels outside any instance never count
    assert not nearer_evidence(np.zeros_like(instance), disparity, evidence, 3.0, 0.1, 1).any()
