"""3D detections against the labels, beyond the devkit's APs: which car each detection found, and
how far its box is from the car's (the figures a user reads next to AP_3d).

* :func:`match_3d`: detections best score first, each taking the free GT car its box overlaps most
  in 3D (``box_iou.iou_3d``) if that reaches ``min_iou``.
* :func:`box_errors`: per matched pair, the centre error split along the GT centre's viewing ray in
  the ground plane (depth) and across it (lateral), the heading error wrapped to [0, pi], and the
  size error (mean absolute error of h, w, l).
"""
from __future__ import annotations

import numpy as np

from kitti.box_iou import greedy_assign, iou_3d

__all__ = ["match_3d", "box_errors"]


def match_3d(gt_boxes: np.ndarray, det_boxes: np.ndarray, scores: np.ndarray, min_iou: float) -> np.ndarray:
    """(D,) the GT index each detection (x, y, z, h, w, l, ry) takes, or -1."""
    gt, det = np.asarray(gt_boxes, float).reshape(-1, 7), np.asarray(det_boxes, float).reshape(-1, 7)
    if not len(gt) or not len(det):
        return np.full(len(det), -1, np.int64)
    return greedy_assign(iou_3d(det, gt), scores, min_iou)


def box_errors(gt_boxes: np.ndarray, det_boxes: np.ndarray) -> dict[str, np.ndarray]:
    """Per pair (N each, rows aligned): ``depth``, ``lateral`` (m, absolute), ``heading`` (rad) and ``size`` (m)."""
    gt, det = np.asarray(gt_boxes, float).reshape(-1, 7), np.asarray(det_boxes, float).reshape(-1, 7)
    ray = gt[:, [0, 2]] / np.maximum(np.linalg.norm(gt[:, [0, 2]], axis=1, keepdims=True), 1e-9)
    d = det[:, [0, 2]] - gt[:, [0, 2]]
    heading = np.abs((det[:, 6] - gt[:, 6] + np.pi) % (2 * np.pi) - np.pi)
    return {"depth": np.abs(np.sum(d * ray, axis=1)), "lateral": np.abs(d[:, 0] * ray[:, 1] - d[:, 1] * ray[:, 0]),
            "heading": heading, "size": np.abs(det[:, 3:6] - gt[:, 3:6]).mean(axis=1)}
