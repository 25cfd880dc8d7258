"""Full-frame stereo matching with OpenCV's semi-global block matching, a left-right consistency
check, and disparity error metrics."""
from __future__ import annotations

from typing import Any

import cv2
import numpy as np


def sgbm_disparity(left_rgb: np.ndarray, right_rgb: np.ndarray, *, num_disparities: int = 192,
                   block_size: int = 5, uniqueness: int = 10, speckle_window: int = 100,
                   speckle_range: int = 2, lr_max_diff: int = 1, p1_scale: int = 8,
                   p2_scale: int = 32) -> np.ndarray:
    """Disparity of the left image in pixels (float32), 0 where SGBM gives no valid match.

    ``lr_max_diff`` is OpenCV's left-right consistency check (``disp12MaxDiff``); negative disables it.
    The smoothness penalties are ``P1 = p1_scale * block_size**2`` and ``P2 = p2_scale * block_size**2``
    (OpenCV's suggested 8 and 32 for one channel).
    """
    if left_rgb.shape != right_rgb.shape:
        raise ValueError(f"left {left_rgb.shape} and right {right_rgb.shape} images differ in size")
    num_disparities = int(np.ceil(num_disparities / 16) * 16)
    gray_l = cv2.cvtColor(left_rgb, cv2.COLOR_RGB2GRAY)
    gray_r = cv2.cvtColor(right_rgb, cv2.COLOR_RGB2GRAY)
    matcher = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=num_disparities, blockSize=block_size,
        P1=p1_scale * block_size**2, P2=p2_scale * block_size**2, disp12MaxDiff=lr_max_diff,
        uniquenessRatio=uniqueness, speckleWindowSize=speckle_window, speckleRange=speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    raw = matcher.compute(gray_l, gray_r).astype(np.float32) / 16.0  # fixed point, 4 fractional bits
    raw[raw <= 0] = 0.0
    return raw


def sgbm_disparity_right(left_rgb: np.ndarray, right_rgb: np.ndarray, **sgbm: Any) -> np.ndarray:
    """Disparity of the *right* image (float32, 0 = invalid): right pixel x matches left x + d.

    SGBM only searches leftwards, so it runs on the mirrored pair (mirrored right image as the
    reference, mirrored left as the target), where that correspondence becomes an ordinary positive
    disparity, and the result is mirrored back. SGBM leaves the first ``num_disparities`` columns of
    its reference invalid, which here is the right image's right edge, whose matches in the left
    view do exist: left of the mirrored pair is padded by that many replicated columns, so those
    pixels get a disparity and a left-right check can test the left pixels that land there.
    Keyword arguments are ``sgbm_disparity``'s."""
    pad = int(np.ceil(sgbm.get("num_disparities", 192) / 16) * 16)
    ref = cv2.copyMakeBorder(np.ascontiguousarray(right_rgb[:, ::-1]), 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    target = cv2.copyMakeBorder(np.ascontiguousarray(left_rgb[:, ::-1]), 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    mirrored = sgbm_disparity(ref, target, **sgbm)[:, pad:]
    return np.ascontiguousarray(mirrored[:, ::-1])


def left_right_check(disp_left: np.ndarray, disp_right: np.ndarray, max_diff: float) -> np.ndarray:
    """Bool mask of the left pixels that pass the left-right consistency check.

    Left pixel (y, x) with disparity d > 0 is kept when its match in the right view,
    ``xr = floor(x - d + 0.5)`` (the nearest right pixel; no interpolation, so an invalid right
    neighbour never leaks into the test), lies in the image, has a valid right disparity and
    ``|d - disp_right[y, xr]| <= max_diff``. Pixels with d <= 0 are never kept.
    """
    if disp_left.shape != disp_right.shape or disp_left.ndim != 2:
        raise ValueError(f"left {disp_left.shape} and right {disp_right.shape} disparities must be equal HxW")
    h, w = disp_left.shape
    d = disp_left.astype(np.float64)
    xr = np.floor(np.arange(w)[None, :] - d + 0.5).astype(np.int64)
    inside = (d > 0) & (xr >= 0) & (xr < w)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    dr = np.zeros_like(d)
    dr[inside] = disp_right[rows[inside], xr[inside]]
    return inside & (dr > 0) & (np.abs(d - dr) <= max_diff)


def error_summary(abs_err: np.ndarray, gt: np.ndarray, region_pixels: int) -> dict:
    """EPE, median, D1 (|err| > 3 px and > 5 % of gt, KITTI 2015) and density of matched pixels.

    ``abs_err`` and ``gt`` hold the matched pixels only; ``region_pixels`` counts every pixel of the
    region, matched or not."""
    n = len(abs_err)
    return {
        "pixels": int(region_pixels),
        "density": float(n / max(int(region_pixels), 1)),
        "epe": float(abs_err.mean()) if n else float("nan"),
        "median": float(np.median(abs_err)) if n else float("nan"),
        "d1": float(((abs_err > 3.0) & (abs_err > 0.05 * gt)).mean()) if n else float("nan"),
    }
