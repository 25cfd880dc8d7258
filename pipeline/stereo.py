"""Full-frame stereo matching with OpenCV's semi-global block matching, and disparity error metrics."""
from __future__ import annotations

import cv2
import numpy as np


def sgbm_disparity(left_rgb: np.ndarray, right_rgb: np.ndarray, *, num_disparities: int = 192,
                   block_size: int = 5, uniqueness: int = 10, speckle_window: int = 100,
                   speckle_range: int = 2, lr_max_diff: int = 1) -> np.ndarray:
    """Disparity of the left image in pixels (float32), 0 where SGBM gives no valid match.

    ``lr_max_diff`` is OpenCV's left-right consistency check (``disp12MaxDiff``); negative disables it.
    """
    if left_rgb.shape != right_rgb.shape:
        raise ValueError(f"left {left_rgb.shape} and right {right_rgb.shape} images differ in size")
    num_disparities = int(np.ceil(num_disparities / 16) * 16)
    gray_l = cv2.cvtColor(left_rgb, cv2.COLOR_RGB2GRAY)
    gray_r = cv2.cvtColor(right_rgb, cv2.COLOR_RGB2GRAY)
    matcher = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=num_disparities, blockSize=block_size,
        P1=8 * block_size**2, P2=32 * block_size**2, disp12MaxDiff=lr_max_diff,
        uniquenessRatio=uniqueness, speckleWindowSize=speckle_window, speckleRange=speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    raw = matcher.compute(gray_l, gray_r).astype(np.float32) / 16.0  # fixed point, 4 fractional bits
    raw[raw <= 0] = 0.0
    return raw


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
