"""What the stereo Mask R-CNN trains on and how its inputs are prepared: a LiDAR-free user's targets
(left boxes from ``label_2``, right boxes and masks from the pseudo-GT), images resized to the
network's scale, and detections mapped back to image pixels.

**The box pair.** A target pair frames the same part of the car in both views, as iDispNet's RoI
pair does (render-pseudo-gt's ``roi_left`` / ``roi_right``: the visible mesh projected with P2 and
P3). The left box is the label's; the right box is that box moved by the RoI pair's disparity at
each edge, ``x1_r = x1_l - (roi_left_x1 - roi_right_x1)`` (and x2 alike), on the same rows. So a
predicted pair means what a training pair of iDispNet means, and ``u_l - u_r`` is the disparity of
the box's edges. A car the pseudo-GT did not render (no fit, no RoI) keeps its left box with
``right_valid = False``; one without rendered pixels gets ``mask_valid = False``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
import torch

from kitti.instances import Instances
from networks.instance_data import normalise, pad_to_multiple
from networks.smrcnn import SIZE_DIVISIBLE, StereoTargets

__all__ = ["FrameTargets", "frame_targets", "network_size", "resize_image", "StereoFrameSet", "batch_inputs",
           "TARGET_CLASSES"]

TARGET_CLASSES = ("Car",)


@dataclass
class FrameTargets:
    """One frame's targets in image pixels: (G, 4) float32 boxes, flags, and each object's label
    line (its id in the pseudo-GT instance map)."""

    lines: np.ndarray  # (G,) int64
    left: np.ndarray
    right: np.ndarray
    right_valid: np.ndarray  # (G,) bool
    mask_valid: np.ndarray  # (G,) bool


def frame_targets(labels: Sequence, pseudo_gt: Instances | None) -> FrameTargets:
    """The targets of one frame from its label records (``kitti.formats.LabelRecord``, in file
    order: line k is record k - 1) and its rows of render-pseudo-gt's instance table (or None)."""
    rows = {}
    if pseudo_gt is not None and len(pseudo_gt):
        roi_l, roi_r = pseudo_gt.box2d("roi_left"), pseudo_gt.box2d("roi_right")
        for i, line in enumerate(np.asarray(pseudo_gt["line"], np.int64)):
            rows[int(line)] = (roi_l[i], roi_r[i], int(pseudo_gt["pixels"][i]))
    lines, left, right, rv, mv = [], [], [], [], []
    for line, rec in enumerate(labels, start=1):
        if rec.type not in TARGET_CLASSES:
            continue
        box = np.asarray(rec.bbox, np.float64)
        if not (np.all(np.isfinite(box)) and box[2] > box[0] and box[3] > box[1]):
            continue
        roi = rows.get(line)
        ok = roi is not None and bool(np.all(np.isfinite(roi[0])) and np.all(np.isfinite(roi[1])))
        shift = (roi[0][[0, 2]] - roi[1][[0, 2]]) if ok else np.zeros(2)
        lines.append(line)
        left.append(box)
        right.append([box[0] - shift[0], box[1], box[2] - shift[1], box[3]])
        rv.append(ok)
        mv.append(roi is not None and roi[2] > 0)
    return FrameTargets(np.asarray(lines, np.int64), np.asarray(left, np.float32).reshape(-1, 4),
                        np.asarray(right, np.float32).reshape(-1, 4), np.asarray(rv, bool), np.asarray(mv, bool))


def network_size(height: int, width: int, scale: float) -> tuple[int, int]:
    """The (height, width) an image of that size has at the network's ``scale``."""
    return max(1, int(round(height * scale))), max(1, int(round(width * scale)))


def resize_image(image: np.ndarray, size: tuple[int, int], nearest: bool = False) -> np.ndarray:
    """An HxW(xC) image at ``size`` = (height, width): area averaging (nearest for label maps)."""
    h, w = size
    if image.shape[:2] == (h, w):
        return image
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


def box_scale(image_size: tuple[int, int], net_size: tuple[int, int]) -> np.ndarray:
    """(sx, sy, sx, sy): image pixels -> network pixels."""
    sy, sx = net_size[0] / image_size[0], net_size[1] / image_size[1]
    return np.array([sx, sy, sx, sy], np.float64)


@dataclass
class StereoFrameSet:
    """N training frames at network scale, all of one size: images uint8 (N, 3, h, w), each
    frame's pseudo-GT instance map (N, h, w) int16 (label lines), and the targets of all frames
    flat, frame ``k`` owning rows ``offsets[k]:offsets[k + 1]`` (flat tensors travel to torchrun
    ranks as they are)."""

    left: torch.Tensor
    right: torch.Tensor
    instance: torch.Tensor
    offsets: torch.Tensor  # (N + 1,) int64
    lines: torch.Tensor  # (G,) int64
    boxes_left: torch.Tensor  # (G, 4) float32, network pixels
    boxes_right: torch.Tensor
    right_valid: torch.Tensor  # (G,) bool
    mask_valid: torch.Tensor  # (G,) bool

    def __len__(self) -> int:
        return int(self.left.shape[0])

    @staticmethod
    def build(frames: list[tuple[np.ndarray, np.ndarray, np.ndarray, FrameTargets]], scale: float) -> "StereoFrameSet":
        """From (left RGB, right RGB, pseudo-GT instance map or None-sized zeros, targets) in image
        pixels: every frame resized to the network's scale of the *first* frame's size."""
        if not frames:
            raise ValueError("no training frame")
        size = network_size(*frames[0][0].shape[:2], scale)
        lefts, rights, insts, offs = [], [], [], [0]
        lines, bl, br, rv, mv = [], [], [], [], []
        for left, right, instance, t in frames:
            k = box_scale(left.shape[:2], size)
            lefts.append(resize_image(left, size).transpose(2, 0, 1))
            rights.append(resize_image(right, size).transpose(2, 0, 1))
            insts.append(resize_image(instance.astype(np.int16), size, nearest=True))
            lines.append(t.lines)
            bl.append(t.left * k)
            br.append(t.right * k)
            rv.append(t.right_valid)
            mv.append(t.mask_valid)
            offs.append(offs[-1] + len(t.lines))
        cat = np.concatenate
        return StereoFrameSet(torch.from_numpy(np.stack(lefts)), torch.from_numpy(np.stack(rights)),
                              torch.from_numpy(np.stack(insts)), torch.tensor(offs, dtype=torch.int64),
                              torch.from_numpy(cat(lines).astype(np.int64)),
                              torch.from_numpy(cat(bl).astype(np.float32)).reshape(-1, 4),
                              torch.from_numpy(cat(br).astype(np.float32)).reshape(-1, 4),
                              torch.from_numpy(cat(rv).astype(bool)), torch.from_numpy(cat(mv).astype(bool)))

    def targets(self, k: int) -> StereoTargets:
        a, b = int(self.offsets[k]), int(self.offsets[k + 1])
        lines = self.lines[a:b]
        masks = (self.instance[k][None].to(torch.int64) == lines[:, None, None]).to(torch.uint8)
        return StereoTargets(self.boxes_left[a:b], self.boxes_right[a:b], self.right_valid[a:b], masks,
                             self.mask_valid[a:b])


def batch_inputs(left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """uint8 (N, 3, h, w) pairs -> normalised float, padded at the bottom and right to the FPN's
    multiple (boxes are unchanged by it)."""
    lp, _ = pad_to_multiple(normalise(left), SIZE_DIVISIBLE)
    rp, _ = pad_to_multiple(normalise(right), SIZE_DIVISIBLE)
    return lp, rp
