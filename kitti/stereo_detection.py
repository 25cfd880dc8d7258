"""Scoring stereo 2D detections (a left box and a right box per object) beside the official 2D AP.

* **Right-view ground truth.** KITTI labels image_2 only; where a right-view instance map exists (the
  synthetic world's ``instance_gt_3``) each labelled object's right box is the box of its pixels
  there (``shape_prior.render.mask_boxes``), and :func:`right_view_labels` swaps it into the label records, so that the official
  evaluation (``kitti.evaluation``) scores right boxes by the same rules and difficulties.
* **Stereo AP.** A detection counts only if both of its boxes reach the overlap with one GT pair:
  :func:`stereo_misses` finds the detections whose left box matches a GT (the GT it overlaps most)
  but whose right box does not reach ``min_overlap`` with that GT's right box, and
  :func:`move_out_of_view` makes them false positives (moved far outside the image, height kept, so
  the devkit's rules still count them); the official 2D AP of the left boxes is then the stereo AP.
* :func:`greedy_matches` pairs detections with GT boxes, best score first, for per-object
  figures (mask IoU, box-pair disparity).
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from kitti.box_iou import greedy_assign, iou_2d
from kitti.formats import LabelRecord

__all__ = ["right_view_labels", "stereo_misses", "move_out_of_view", "greedy_matches"]

_FAR = 1.0e5  # pixels: a moved box lies this far right of any image


def right_view_labels(labels: Sequence[LabelRecord], right_boxes: dict[int, tuple]) -> list[LabelRecord]:
    """The label records with each object's right-view box (``right_boxes``: label line -> box).
    An object without right-view pixels is left out (nothing of it can be detected there);
    DontCare regions are kept with their left-view box."""
    out = []
    for line, rec in enumerate(labels, start=1):
        if rec.type == "DontCare":
            out.append(rec)
        elif line in right_boxes:
            out.append(dataclasses.replace(rec, bbox=tuple(right_boxes[line])))
    return out


def stereo_misses(gt_left: np.ndarray, gt_right: np.ndarray, det_left: np.ndarray, det_right: np.ndarray,
                  min_overlap: float) -> np.ndarray:
    """(D,) bool: detections whose left box reaches ``min_overlap`` with a GT (the one it overlaps
    most) while their right box does not reach it with that GT's right box (NaN rows: no right
    box, always a miss)."""
    d = len(det_left)
    if d == 0 or len(gt_left) == 0:
        return np.zeros(d, bool)
    iou_l = iou_2d(np.asarray(det_left, float), np.asarray(gt_left, float))
    best = iou_l.argmax(axis=1)
    matched = iou_l[np.arange(d), best] >= min_overlap
    gt_r = np.asarray(gt_right, float)[best]
    known = np.all(np.isfinite(gt_r), axis=1)
    iou_r = np.zeros(d)
    if known.any():
        iou_r[known] = np.diag(iou_2d(np.asarray(det_right, float)[known], gt_r[known]))
    return matched & (iou_r < min_overlap)


def move_out_of_view(records: Sequence[LabelRecord], which: np.ndarray) -> list[LabelRecord]:
    """The records, those flagged in ``which`` moved far to the right (same size and score)."""
    out = []
    for rec, flag in zip(records, which):
        if flag:
            x1, y1, x2, y2 = rec.bbox
            rec = dataclasses.replace(rec, bbox=(x1 + _FAR, y1, x2 + _FAR, y2))
        out.append(rec)
    return out


def greedy_matches(gt_boxes: np.ndarray, det_boxes: np.ndarray, scores: np.ndarray, min_iou: float) -> np.ndarray:
    """(D,) index of the GT each detection takes, or -1: detections best score first, each taking
    the free GT its 2D box overlaps most if that reaches ``min_iou`` (``box_iou.greedy_assign``)."""
    if len(det_boxes) == 0 or len(gt_boxes) == 0:
        return np.full(len(det_boxes), -1, np.int64)
    return greedy_assign(iou_2d(np.asarray(det_boxes, float), np.asarray(gt_boxes, float)), scores, min_iou)
