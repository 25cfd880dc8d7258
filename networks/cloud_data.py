"""Instance point clouds as the 3D detector's samples: canonical clouds stored ragged (every point
kept), sampled to ``num_points`` per step, with their canonical GT boxes.

A :class:`CloudSet` holds N instances: ``points`` (M, 3) float32, the canonical points of all
instances one after another (instance i is ``points[offsets[i]:offsets[i + 1]]``), the canonical
frame of each (``angle``, ``centroid``: see ``networks.box3d.canonicalise``), its centroid depth,
and its GT box in that frame where it has one (``has_target``; an instance matched to no labelled
car is a negative: it trains only the confidence, towards 0).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from kitti.box_iou import iou_3d
from networks.box3d import (Box3DNet, average_boxes, boxes_to_canonical, canonical_to_boxes, canonicalise,
                            mirror_canonical)

__all__ = ["CloudSet", "build_cloud_set", "sample_points", "canonical_iou", "draw_seed", "predict_boxes"]


@dataclass
class CloudSet:
    points: torch.Tensor  # (M, 3) float32, canonical
    offsets: torch.Tensor  # (N + 1,) int64
    angle: torch.Tensor  # (N,) float64
    centroid: torch.Tensor  # (N, 3) float64, the rotated centroid
    depth: torch.Tensor  # (N,) float32, |centroid| in the ground plane
    target: torch.Tensor  # (N, 7) float32 canonical GT boxes (zeros where has_target is false)
    has_target: torch.Tensor  # (N,) bool

    def __len__(self) -> int:
        return int(self.angle.shape[0])

    def counts(self) -> torch.Tensor:
        return self.offsets[1:] - self.offsets[:-1]


def build_cloud_set(clouds: Sequence[np.ndarray], boxes: Sequence[np.ndarray | None]) -> CloudSet:
    """Instance clouds (each (M_i, 3) rect, non-empty) and their GT KITTI boxes ((7,) or None)."""
    if len(clouds) != len(boxes):
        raise ValueError(f"{len(clouds)} clouds but {len(boxes)} boxes")
    pts, angles, centroids, targets, has = [], [], [], [], []
    for k, (cloud, box) in enumerate(zip(clouds, boxes)):
        if not len(cloud):
            raise ValueError(f"instance {k} has no point")
        canon, angle, centroid = canonicalise(cloud)
        pts.append(canon.astype(np.float32))
        angles.append(angle)
        centroids.append(centroid)
        if box is None:
            targets.append(np.zeros(7))
            has.append(False)
        else:
            targets.append(boxes_to_canonical(np.asarray(box, np.float64)[None], np.array([angle]), centroid[None])[0])
            has.append(True)
    counts = np.array([len(p) for p in pts], np.int64)
    centroid_arr = np.array(centroids, np.float64).reshape(-1, 3)
    return CloudSet(
        points=torch.from_numpy(np.concatenate(pts) if pts else np.zeros((0, 3), np.float32)),
        offsets=torch.from_numpy(np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)),
        angle=torch.tensor(angles, dtype=torch.float64),
        centroid=torch.from_numpy(centroid_arr),
        depth=torch.from_numpy(np.hypot(centroid_arr[:, 0], centroid_arr[:, 2]).astype(np.float32)),
        target=torch.from_numpy(np.array(targets, np.float32).reshape(-1, 7)),
        has_target=torch.tensor(has, dtype=torch.bool))


def sample_points(data: CloudSet, indices: torch.Tensor, num_points: int, generator: torch.Generator) -> torch.Tensor:
    """(B, num_points, 3): each instance's points drawn uniformly with replacement, one draw per step."""
    counts = data.counts()[indices]
    u = torch.rand((len(indices), num_points), generator=generator, dtype=torch.float64)
    pick = data.offsets[indices][:, None] + (u * counts[:, None]).long().clamp(max=(counts - 1)[:, None])
    return data.points[pick]


def canonical_iou(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(B,) 3D IoU of each canonical box (geometric centre) with its own target: the devkit's
    ``box3DOverlap`` (``kitti.box_iou.iou_3d``) on bottom-centred copies. The canonical frame is a
    rotation about y plus a shift of the real one, which leaves every IoU as it is."""
    a, b = np.array(pred, np.float64).reshape(-1, 7), np.array(target, np.float64).reshape(-1, 7)
    a[:, 1] += a[:, 3] / 2
    b[:, 1] += b[:, 3] / 2
    return np.array([iou_3d(a[k:k + 1], b[k:k + 1])[0, 0] for k in range(len(a))])


def draw_seed(seed: int, draw: int) -> int:
    """The generator seed of an instance's ``draw``-th point draw: ``seed`` itself for the first, so
    one draw gives the bytes it always gave (instance seeds are crc32 values, below 2**32)."""
    return int(seed) + int(draw) * 2**32


def predict_boxes(net: Box3DNet, clouds: Sequence[np.ndarray], seeds: Sequence[int],
                  batch_size: int = 64, draws: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Instance clouds (each (M_i, 3) rect, non-empty) -> (KITTI boxes (N, 7), predicted 3D IoU (N,)).

    Each instance's points are drawn with its own generator (``draw_seed(seeds[i], k)``), so an
    instance's box does not depend on the others in its batch (GroupNorm; up to float rounding).
    With ``draws > 1`` the network sees ``draws`` draws of each cloud, every second one mirrored
    about the centroid ray's plane (as the training's flip augmentation does), and the estimates are
    averaged (:func:`networks.box3d.average_boxes`; the predicted IoU by its mean): a box that does
    not hang on which points one draw picked. Without the refinement stage the predicted IoU is 1."""
    if draws < 1:
        raise ValueError(f"draws must be >= 1, got {draws}")
    if not len(clouds):
        return np.zeros((0, 7)), np.zeros(0)
    data = build_cloud_set(clouds, [None] * len(clouds))
    n = net.config.num_points
    boxes, ious = [], []
    with torch.no_grad():
        for start in range(0, len(clouds), batch_size):
            idx = torch.arange(start, min(start + batch_size, len(clouds)))
            estimates, confidences = [], []
            for k in range(draws):
                pts = torch.cat([sample_points(data, idx[j:j + 1], n,
                                               torch.Generator().manual_seed(draw_seed(seeds[int(i)], k)))
                                 for j, i in enumerate(idx)])
                mirrored = k % 2 == 1
                if mirrored:
                    pts[:, :, 0] *= -1
                out = net(pts, data.depth[idx])
                box = out.boxes.double().numpy()
                estimates.append(mirror_canonical(box) if mirrored else box)
                confidences.append(torch.sigmoid(out.iou_logit).double().numpy() if out.iou_logit is not None
                                   else np.ones(len(idx)))
            boxes.append(canonical_to_boxes(average_boxes(np.stack(estimates)), data.angle[idx].numpy(),
                                            data.centroid[idx].numpy()))
            ious.append(np.mean(confidences, axis=0))  # one draw: its own values, exactly
    return np.concatenate(boxes), np.concatenate(ious)
