"""A detected box pair's horizontal offset checked against the images, before crop-and-align.

iDispNet predicts a car's disparity relative to its RoI pair's offset ``x1_l - x1_r`` and can move
it by at most its crop range: ``[min_disp, max_disp)`` crop pixels, +-14 % of the box width in the
demo. Detected pairs whose offset is off by more than that get no usable disparity at all (on the
demo's val detections, a fifth of them, mostly weak duplicates and loose boxes on occluded cars;
docs/notebook.md, 2026-12-25). :func:`realign_far_pairs` measures each pair's offset by matching
its mask's pixels between the views (zero-mean normalised cross-correlation of the grey values
over every whole-pixel shift along the row) and moves the right box only where that match is
farther from the detector's offset than ``share`` of the box width: the pairs iDispNet cannot
correct. The others keep the detector's offset, the one iDispNet was trained to refine.
"""
from __future__ import annotations

import numpy as np

#: Pixels of a mask matched per detection (evenly spaced through the mask, so the result is
#: deterministic); more cost time and do not move a whole-pixel peak.
MATCH_SAMPLES = 1024
#: Least share of the sampled pixels that must land inside the right image at a shift for it to count.
MIN_VALID = 0.5


def grey(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> (H, W) float32 mean of the channels."""
    return image.astype(np.float32).mean(axis=2)


def zncc_profile(left_grey: np.ndarray, right_grey: np.ndarray, v: np.ndarray, u: np.ndarray,
                 shifts: np.ndarray) -> np.ndarray:
    """ZNCC between the left image at pixels ``(v, u)`` and the right image at ``(v, u - s)`` for
    each shift ``s``: ``(S,)``, NaN where under :data:`MIN_VALID` of the pixels fall inside the
    right image or either side is flat."""
    cols = u[:, None] - shifts[None, :]  # (N, S)
    inside = (cols >= 0) & (cols < right_grey.shape[1])
    r = np.where(inside, right_grey[v[:, None], np.clip(cols, 0, right_grey.shape[1] - 1)], 0.0).astype(np.float64)
    lv = left_grey[v, u].astype(np.float64)
    w = inside.astype(np.float64)
    n = w.sum(axis=0)
    # sums over the pixels inside the right image at each shift, as products with the indicator
    sum_l, sum_ll = lv @ w, (lv * lv) @ w
    sum_r, sum_rr, sum_lr = r.sum(axis=0), (r * r).sum(axis=0), lv @ r
    with np.errstate(invalid="ignore", divide="ignore"):
        cov = sum_lr - sum_l * sum_r / n
        var_l = sum_ll - sum_l * sum_l / n
        var_r = sum_rr - sum_r * sum_r / n
        score = cov / np.sqrt(var_l * var_r)
    score[(n < MIN_VALID * len(u)) | ~(var_l > 0) | ~(var_r > 0)] = np.nan
    return score


def matched_offset(left_grey: np.ndarray, right_grey: np.ndarray, mask: np.ndarray,
                   max_disp: int) -> float | None:
    """The whole-pixel shift in ``[0, max_disp]`` at which the mask's pixels match best, or None
    (an empty mask, or no shift with enough of it inside the right image)."""
    v, u = np.nonzero(mask)
    if len(v) == 0:
        return None
    if len(v) > MATCH_SAMPLES:
        keep = np.linspace(0, len(v) - 1, MATCH_SAMPLES).round().astype(np.int64)
        v, u = v[keep], u[keep]
    score = zncc_profile(left_grey, right_grey, v, u, np.arange(max_disp + 1))
    if np.all(np.isnan(score)):
        return None
    return float(np.nanargmax(score))


def realign_far_pairs(rows: list[dict], left: np.ndarray, right: np.ndarray, masks: np.ndarray,
                      share: float, max_disp: int) -> tuple[list[dict], int]:
    """Detected RoI rows (``roi_left_*``, ``roi_right_*``, ``line`` = the detection's value in
    ``masks``) with each right box moved, rows and width kept, to the matched offset where that is
    more than ``share`` x the left box's width from the pair's own; ``share <= 0`` returns the rows
    as they are. Returns the rows and how many were moved."""
    if share <= 0 or not rows:
        return list(rows), 0
    gl, gr = grey(left), grey(right)
    out, moved = [], 0
    for r in rows:
        width = float(r["roi_left_x2"]) - float(r["roi_left_x1"])
        offset = float(r["roi_left_x1"]) - float(r["roi_right_x1"])
        found = matched_offset(gl, gr, masks == int(r["line"]), max_disp)
        if found is not None and width > 0 and abs(found - offset) > share * width:
            step = offset - found
            r = {**r, "roi_right_x1": float(r["roi_right_x1"]) + step, "roi_right_x2": float(r["roi_right_x2"]) + step}
            moved += 1
        out.append(r)
    return out, moved
