"""Disparity and instance-mask quality on object pixels (Disp R-CNN's Table 3 definitions).

The region is the ground-truth car pixels: ``gt > 0`` and ``instances > 0``; a prediction counts
where it is valid (``pred > 0``, and ``valid_pred`` when given). On those pixels:

* pixel-wise EPE: mean |pred - gt| over every valid pixel;
* object-wise EPE: mean |pred - gt| within each instance, then the mean over instances (each car
  weighs the same however many pixels it covers). An instance with no valid pixel has no error and
  is left out of it (it still lowers ``density`` and is counted in ``instances_unmatched``);
* depth RMSE in metres, Z = f*B / d for both pred and gt (needs ``focal_baseline``);
* D1: the fraction of valid pixels with |pred - gt| > 3 px *and* > 5 % of gt (KITTI 2015; a pixel
  exactly at either bound is not an outlier);
* density: valid pixels / region pixels.

``DisparityAccumulator`` pools frames exactly: it keeps sums, not means, so the pixel-wise figures
of many frames are those of all their pixels together, and the object-wise ones those of all their
instances together. Library code: plain arrays in, plain numbers out.
"""
from __future__ import annotations

import math
from typing import Iterable

import numpy as np


class DisparityAccumulator:
    """Sums over the GT car pixels of any number of frames; ``summary()`` gives the pooled metrics."""

    def __init__(self) -> None:
        self.region_pixels = 0
        self.valid_pixels = 0
        self.abs_sum = 0.0
        self.outliers = 0
        self.depth_sq_sum = 0.0
        self.depth_pixels = 0
        self.instances = 0
        self.instance_epes: list[float] = []  # one per instance with a valid pixel, over all frames

    def add(self, pred: np.ndarray, gt: np.ndarray, instances: np.ndarray, focal_baseline: float | None = None,
            valid_pred: np.ndarray | None = None) -> None:
        """Add one frame: HxW disparities in pixels (0 = invalid), HxW instance ids (0 = background).

        ``focal_baseline`` is f*B in pixel-metres for the depth RMSE (None: this frame adds no depth
        pixels). Instance ids are per frame: id 1 of two frames are two instances."""
        pred = np.asarray(pred, dtype=np.float64)
        gt = np.asarray(gt, dtype=np.float64)
        instances = np.asarray(instances)
        if not (pred.shape == gt.shape == instances.shape) or pred.ndim != 2:
            raise ValueError(f"pred {pred.shape}, gt {gt.shape} and instances {instances.shape} must be equal HxW")
        region = (gt > 0) & (instances > 0)
        valid = region & (pred > 0)
        if valid_pred is not None:
            if np.shape(valid_pred) != pred.shape:
                raise ValueError(f"valid_pred {np.shape(valid_pred)} must match pred {pred.shape}")
            valid &= np.asarray(valid_pred, dtype=bool)
        err = np.abs(pred[valid] - gt[valid])
        g = gt[valid]
        self.region_pixels += int(region.sum())
        self.valid_pixels += int(valid.sum())
        self.abs_sum += float(err.sum())
        self.outliers += int(((err > 3.0) & (err > 0.05 * g)).sum())
        if focal_baseline is not None:
            if not focal_baseline > 0:
                raise ValueError(f"focal_baseline must be > 0, got {focal_baseline}")
            dz = focal_baseline / pred[valid] - focal_baseline / g
            self.depth_sq_sum += float((dz * dz).sum())
            self.depth_pixels += int(valid.sum())
        self.instances += len(np.unique(instances[region]))
        ids = instances[valid]
        if ids.size:
            # Per-instance sums in one pass: unique ids, then bincount over their positions.
            uniq, pos = np.unique(ids, return_inverse=True)
            sums = np.bincount(pos, weights=err, minlength=len(uniq))
            counts = np.bincount(pos, minlength=len(uniq))
            self.instance_epes.extend((sums / counts).tolist())

    def summary(self) -> dict:
        """Pooled metrics; NaN where nothing was measured (no valid pixel, or no f*B given)."""
        nan = float("nan")
        n = self.valid_pixels
        return {
            "pixel_epe": self.abs_sum / n if n else nan,
            "object_epe": float(np.mean(self.instance_epes)) if self.instance_epes else nan,
            "depth_rmse": math.sqrt(self.depth_sq_sum / self.depth_pixels) if self.depth_pixels else nan,
            "d1": self.outliers / n if n else nan,
            "density": n / self.region_pixels if self.region_pixels else nan,
            "pixels": self.region_pixels,
            "valid_pixels": n,
            "instances": self.instances,
            "instances_unmatched": self.instances - len(self.instance_epes),
        }


def disparity_errors(pred: np.ndarray, gt: np.ndarray, instances: np.ndarray, focal_baseline: float | None = None,
                     valid_pred: np.ndarray | None = None) -> dict:
    """The metrics of one frame (see the module docstring); the accumulator over that frame alone."""
    acc = DisparityAccumulator()
    acc.add(pred, gt, instances, focal_baseline, valid_pred)
    return acc.summary()


def instance_bias(pred: np.ndarray, gt: np.ndarray, instances: np.ndarray,
                  valid_pred: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per GT instance with a valid pixel (the module's region and validity): its ``id``, signed
    mean error ``bias`` = mean(pred - gt) in px (a car's depth error is mostly this shift: at 20 m,
    0.1 px of disparity is about 0.1 m), ``gt_median`` (median GT disparity, the car's depth is
    f*B / gt_median) and ``pixels``. Arrays sorted by id."""
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    instances = np.asarray(instances)
    if not (pred.shape == gt.shape == instances.shape) or pred.ndim != 2:
        raise ValueError(f"pred {pred.shape}, gt {gt.shape} and instances {instances.shape} must be equal HxW")
    valid = (gt > 0) & (instances > 0) & (pred > 0)
    if valid_pred is not None:
        valid &= np.asarray(valid_pred, dtype=bool)
    ids = instances[valid].astype(np.int64)
    uniq, pos = np.unique(ids, return_inverse=True)
    counts = np.bincount(pos, minlength=len(uniq))
    bias = np.bincount(pos, weights=pred[valid] - gt[valid], minlength=len(uniq)) / np.maximum(counts, 1)
    g = gt[valid]
    medians = np.array([np.median(g[pos == k]) for k in range(len(uniq))], dtype=np.float64)
    return {"id": uniq, "bias": bias, "gt_median": medians, "pixels": counts}


def _overlaps(gt: np.ndarray, pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joint histogram of (gt id, pred id) over the pixels where both are > 0: ``(pairs (2, K),
    counts (K,))``, pairs sorted by gt id, then pred id."""
    both = (gt > 0) & (pred > 0)
    return np.unique(np.stack([gt[both], pred[both]]), axis=1, return_counts=True)


def overlap_matches(gt_instances: np.ndarray, pred_instances: np.ndarray) -> dict[int, tuple[int, int]]:
    """Each GT instance's (id > 0) predicted id (> 0) sharing the most pixels with it (ties: the
    lowest id), with that pixel count: ``{gt_id: (pred_id, shared)}``; GT instances without any
    overlapping prediction are absent. Several GT instances may pick one prediction."""
    pairs, counts = _overlaps(np.asarray(gt_instances).astype(np.int64), np.asarray(pred_instances).astype(np.int64))
    order = np.lexsort((pairs[1], -counts, pairs[0]))  # per gt id: most pixels first, then the lowest pred id
    pairs, counts = pairs[:, order], counts[order]
    first = np.r_[True, pairs[0, 1:] != pairs[0, :-1]] if counts.size else np.zeros(0, bool)
    return {int(g): (int(d), int(n)) for g, d, n in zip(pairs[0][first], pairs[1][first], counts[first])}


def own_detection_pixels(instances: np.ndarray, detections: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels of each reference instance (id > 0) that lie in the mask of its own
    detection, the one :func:`overlap_matches` gives it.

    A detected map gives a car's pixels inside a neighbour's mask that neighbour's disparity; those
    pixels measure the mask, not the disparity, so a per-car bias of detected RoIs reads only these.
    """
    inst = np.asarray(instances).astype(np.int64)
    det = np.asarray(detections).astype(np.int64)
    if inst.shape != det.shape:
        raise ValueError(f"instances {inst.shape} and detections {det.shape} differ in size")
    own = np.zeros(int(inst.max(initial=0)) + 1, np.int64)
    for gid, (did, _) in overlap_matches(inst, det).items():
        own[gid] = did
    return (inst > 0) & (det > 0) & (det == own[inst])


def mask_iou(pred_instances: np.ndarray, gt_instances: np.ndarray, match: str = "overlap") -> dict[int, float]:
    """IoU of each GT instance (id > 0) with its predicted mask, ``{gt_id: iou}``.

    ``match="overlap"``: the predicted id (> 0) sharing the most pixels with the GT instance (ties:
    the lowest id, :func:`overlap_matches`), as for detector output whose ids mean nothing; several
    GT instances may pick one prediction. ``match="id"``: the predicted mask with the same id, for
    maps whose ids are the label lines (pseudo-GT renders do this). A GT instance with no
    overlapping prediction scores 0.
    """
    pred = np.asarray(pred_instances).astype(np.int64)
    gt = np.asarray(gt_instances).astype(np.int64)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} instance maps differ in size")
    if match not in ("overlap", "id"):
        raise ValueError(f"match must be 'overlap' or 'id', got {match!r}")
    gt_ids, gt_area = np.unique(gt[gt > 0], return_counts=True)
    pred_ids, pred_area = np.unique(pred[pred > 0], return_counts=True)
    pred_area_of = dict(zip(pred_ids.tolist(), pred_area.tolist()))
    if match == "overlap":
        chosen = overlap_matches(gt, pred)
    else:
        pairs, counts = _overlaps(gt, pred)
        same = pairs[0] == pairs[1]
        chosen = {int(g): (int(g), int(n)) for g, n in zip(pairs[0][same], counts[same])}
    out: dict[int, float] = {}
    for gid, area in zip(gt_ids.tolist(), gt_area.tolist()):
        if gid not in chosen:
            out[gid] = 0.0
            continue
        pid, i = chosen[gid]
        out[gid] = i / (area + pred_area_of[pid] - i)
    return out


def mean_mask_iou(frames: Iterable[dict[int, float]]) -> dict:
    """Pooled over every GT instance of every frame: ``{"instances": n, "mean_iou": ...}``."""
    values = [v for frame in frames for v in frame.values()]
    return {"instances": len(values), "mean_iou": float(np.mean(values)) if values else float("nan")}
