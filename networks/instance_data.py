"""The samples iDispNet and the full-frame baseline train on, built from the pipeline's artifacts.

* :func:`build_roi_set`: per instance, the stereo RoI crops (``networks.roi_align``, paper eqs. 2-4)
  of a pseudo-GT instance and its instance-disparity target on its rendered mask. The RoI is
  render-pseudo-gt's pair: the fitted mesh projected into each camera, *unclipped*, so both boxes
  describe one geometry even where a neighbour hides part of the car or the image border cuts it,
  and ``b_l - b_r`` stays the car's disparity at its left edge (clipping both boxes at a border
  would make the offset 0 and push a truncated car's instance disparity out of the network's
  range). render-pseudo-gt projects only the vertices camera 2 sees inside its image, so the left
  box stays in the image; the right crop may reach past the border, where ``roi_align`` reads
  zeros.
  Every instance gets a status row; only ``ok`` ones become samples.
* :func:`full_frame_sample`: a full-frame pair and its sparse LiDAR disparity, for the baseline.

Images are stored as uint8 (N, 3, H, W) and normalised by :func:`normalise` when a batch is made.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

import numpy as np
import torch

from kitti.instances import box2d_columns
from networks.roi_align import crop_pair, crop_targets, edge_boxes, make_rois

#: Per-channel mean and std of the 0..1 images (KITTI-like; fixed so that a checkpoint is portable).
IMAGE_MEAN = (0.36, 0.38, 0.38)
IMAGE_STD = (0.28, 0.28, 0.29)

#: Instance statuses, in the order they are checked.
STATUSES = ("ok", "empty_mask", "bad_box", "out_of_range")

LEFT_BOX = box2d_columns("roi_left")
RIGHT_BOX = box2d_columns("roi_right")


def normalise(images: torch.Tensor) -> torch.Tensor:
    """uint8 (N, 3, H, W) -> float32, each channel standardised."""
    x = images.to(torch.float32) / 255.0
    mean = torch.tensor(IMAGE_MEAN, dtype=x.dtype, device=x.device)[:, None, None]
    std = torch.tensor(IMAGE_STD, dtype=x.dtype, device=x.device)[:, None, None]
    return (x - mean) / std


def image_tensor(image: np.ndarray) -> torch.Tensor:
    """HxWx3 uint8 -> (1, 3, H, W) float32 in 0..255 (``roi_align`` resamples floats)."""
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))).to(torch.float32)[None]


@dataclass
class RoISet:
    """N stereo RoI samples: crops, targets on the crop grid, and the rows describing them."""

    left: torch.Tensor  # (N, 3, S, S) uint8
    right: torch.Tensor  # (N, 3, S, S) uint8
    target: torch.Tensor  # (N, S, S) float32, instance disparity D'_i at crop resolution
    valid: torch.Tensor  # (N, S, S) bool: mask pixels with a target inside the network's range
    scale: torch.Tensor  # (N,) float64: w / S, crop-grid disparity -> image pixels
    rows: list[dict]  # one per sample, in order (image_id, line, boxes, offset, width, ...)

    def __len__(self) -> int:
        return int(self.left.shape[0])

    @staticmethod
    def empty(size: int) -> RoISet:
        return RoISet(torch.zeros((0, 3, size, size), dtype=torch.uint8), torch.zeros((0, 3, size, size), dtype=torch.uint8),
                      torch.zeros((0, size, size)), torch.zeros((0, size, size), dtype=torch.bool),
                      torch.zeros(0, dtype=torch.float64), [])

    def first(self, n: int) -> RoISet:
        return RoISet(self.left[:n], self.right[:n], self.target[:n], self.valid[:n], self.scale[:n], self.rows[:n])

    @staticmethod
    def concat(parts: Iterable[RoISet], size: int) -> RoISet:
        parts = [p for p in parts if len(p)]
        if not parts:
            return RoISet.empty(size)
        return RoISet(torch.cat([p.left for p in parts]), torch.cat([p.right for p in parts]),
                      torch.cat([p.target for p in parts]), torch.cat([p.valid for p in parts]),
                      torch.cat([p.scale for p in parts]), [r for p in parts for r in p.rows])


def box_problem(left: list[float], right: list[float], height: int, width: int) -> str:
    """Why a (left, right) pair of pixel-centre boxes cannot make a RoI, or "" when it can."""
    for side, box in (("left", left), ("right", right)):
        if not all(math.isfinite(c) for c in box):
            return f"{side} box has non-finite coordinates {box}"
        x1, y1, x2, y2 = box
        if x2 <= x1 or y2 <= y1:
            return f"{side} box has zero or negative width or height {box}"
        if x2 < 0 or y2 < 0 or x1 > width - 1 or y1 > height - 1:
            return f"{side} box lies outside the {width}x{height} image {box}"
    return ""


def instance_rois(instances: list[dict], height: int, width: int) -> tuple[list[dict], list[dict]]:
    """Split a frame's pseudo-GT instance rows into (usable, rejected): rejected rows carry
    ``status`` and ``reason``. A usable instance has rendered pixels and two valid boxes."""
    usable, rejected = [], []
    for r in instances:
        left = [float(r[k]) for k in LEFT_BOX]
        right = [float(r[k]) for k in RIGHT_BOX]
        if int(r.get("pixels", 0)) <= 0:
            rejected.append({**_ids(r), "status": "empty_mask", "reason": "the rendered mask has no pixel"})
            continue
        problem = box_problem(left, right, height, width)
        if problem:
            rejected.append({**_ids(r), "status": "bad_box", "reason": problem})
            continue
        usable.append({**r, "left_box": left, "right_box": right})
    return usable, rejected


def _ids(r: dict) -> dict:
    return {"image_id": r["image_id"], "line": int(r["line"])}


def jitter_roi_boxes(instances: list[dict], share: float, rng: np.random.Generator) -> list[dict]:
    """Copies of pseudo-GT instance rows with their RoI pair moved the way a detector misplaces it.

    Each of the left box's four edges and the right box's two vertical edges moves by its own
    normal draw of std ``share`` x the box's width (x edges) or height (y edges); the right box
    keeps the left box's rows, as the stereo box head predicts them. So the pair's offset
    ``x1_l - x1_r`` moves by ``N(0, 2 share^2 w^2)``, and the network has to find the car's
    disparity by matching instead of trusting a pair that is exact only on the pseudo-GT (the
    targets are recomputed from the moved pair by ``crop_targets``). A move that would leave a box
    under 2 px wide or high is shrunk to keep it that size.
    """
    out = []
    for r in instances:
        left = np.array([float(r[k]) for k in LEFT_BOX])
        right = np.array([float(r[k]) for k in RIGHT_BOX])
        w, h = left[2] - left[0], left[3] - left[1]
        wr = right[2] - right[0]
        moved_left = left + rng.normal(0.0, share, 4) * np.array([w, h, w, h])
        moved_right = right + rng.normal(0.0, share, 4) * np.array([wr, 0.0, wr, 0.0])
        for box in (moved_left, moved_right):
            for lo, hi in ((0, 2), (1, 3)):
                if box[hi] - box[lo] < 2.0:
                    mid = 0.5 * (box[hi] + box[lo])
                    box[lo], box[hi] = mid - 1.0, mid + 1.0
        moved_right[1], moved_right[3] = moved_left[1], moved_left[3]
        out.append({**r, **dict(zip(LEFT_BOX, moved_left.tolist())), **dict(zip(RIGHT_BOX, moved_right.tolist()))})
    return out


def unclip_right_boxes(rows: list[dict], border: float = 0.5) -> list[dict]:
    """Detected RoI rows with each right box that a detector clipped at the image's left border
    rebuilt from its right edge.

    A car cut by the left border of the right image has its right box's ``x1`` at 0, while the
    left box (the car sits further right there) may be whole or cut too; the pair's offset
    ``x1_l - x1_r`` is then the car's disparity minus the cut, and the crop's residual leaves
    iDispNet's range (on the demo's val detections: 59 of the 87 pairs whose offset was over 10 px
    off). Such a pair (``roi_right_x1 <= border``) gets ``x1_r = x2_r - (x2_l - x1_l)``: the left
    box's width, and the offset of the right edges, which no left border cuts. The right crop
    then reaches past the image, where ``roi_align`` reads zeros, as for the pseudo-GT's pairs."""
    out = []
    for r in rows:
        left_w = float(r["roi_left_x2"]) - float(r["roi_left_x1"])
        if float(r["roi_right_x1"]) <= border and float(r["roi_right_x2"]) - left_w < float(r["roi_right_x1"]):
            r = {**r, "roi_right_x1": float(r["roi_right_x2"]) - left_w}
        out.append(r)
    return out


def offsets_from_disparity(rows: list[dict], masks: np.ndarray, disparity: np.ndarray, switch: float,
                           min_pixels: int) -> tuple[list[dict], int]:
    """Detected RoI rows with the right box of each far-off pair moved to a full-frame disparity's
    offset: ``(rows, how many moved)``.

    iDispNet corrects a pair's offset ``x1_l - x1_r`` by about +-14 % of the box width at most (its
    crop range), and a fifth of the demo's detected pairs are off by more. A full-frame stereo map
    (SGBM), whose smoothness terms see the whole scene, places the car far more reliably than a
    box regressor or a match of the mask alone. Per row, ``d`` is the median of ``disparity``
    (H, W; <= 0 or NaN = none) over the pixels of ``masks`` (the frame's label map) equal to the row's
    ``line``; where at least ``min_pixels`` of them have a value and ``|offset - d|`` exceeds
    ``switch`` x the left box's width, the right box is shifted (its width kept) so that the offset
    is ``d``. Other rows are returned unchanged. ``switch = inf`` moves nothing."""
    out, moved = [], 0
    for r in rows:
        values = disparity[masks == int(r["line"])]
        values = values[np.isfinite(values) & (values > 0)]
        if len(values) >= min_pixels:
            target = float(np.median(values))
            offset = float(r["roi_left_x1"]) - float(r["roi_right_x1"])
            width = float(r["roi_left_x2"]) - float(r["roi_left_x1"])
            if abs(offset - target) > switch * width:
                shift = offset - target
                r = {**r, "roi_right_x1": float(r["roi_right_x1"]) + shift,
                     "roi_right_x2": float(r["roi_right_x2"]) + shift}
                moved += 1
        out.append(r)
    return out, moved


def frame_rois(usable: list[dict], height: int, width: int):
    """The ``StereoRoIs`` of a frame's usable instances (pixel-centre boxes -> edge boxes, unclipped)."""
    left = edge_boxes([r["left_box"] for r in usable], inclusive=False)
    right = edge_boxes([r["right_box"] for r in usable], inclusive=False)
    return make_rois(left, right, None, (height, width), clip=False)


def build_roi_set(
    left_image: np.ndarray,
    right_image: np.ndarray,
    disparity: np.ndarray,
    instance_map: np.ndarray,
    instances: list[dict],
    size: int,
    disparity_range: tuple[int, int],
    max_out_of_range: float = 0.5,
) -> tuple[RoISet, list[dict]]:
    """One frame's RoI samples and a status row per instance.

    ``disparity``/``instance_map``: the pseudo-GT arrays (ids = label lines); ``instances``: the
    frame's rows of render-pseudo-gt's ``instances.parquet``. Target pixels outside the network's
    ``[min, max)`` range cannot be represented by its soft-argmin and are left out of ``valid``; an
    instance with more than ``max_out_of_range`` of its mask pixels out of range is ``out_of_range``.
    """
    height, width = instance_map.shape
    usable, rows = instance_rois(instances, height, width)
    if not usable:
        return RoISet.empty(size), rows
    rois = frame_rois(usable, height, width)
    lt, rt = crop_pair(image_tensor(left_image), image_tensor(right_image), rois, (size, size))
    lines = torch.tensor([int(r["line"]) for r in usable])
    masks = torch.from_numpy(instance_map.astype(np.int64))[None] == lines[:, None, None]
    target, valid = crop_targets(torch.from_numpy(disparity.astype(np.float32))[None], masks, rois, (size, size))
    lo, hi = disparity_range
    in_range = valid & (target >= lo) & (target <= hi - 1)
    keep = []
    for k, r in enumerate(usable):
        n_mask, n_ok = int(valid[k].sum()), int(in_range[k].sum())
        row = {**_ids(r), "offset": float(rois.offset[k]), "roi_width": float(rois.width[k]),
               "roi_height": float(rois.height[k]), "mask_pixels": n_mask, "target_pixels": n_ok,
               "out_of_range": 1.0 - n_ok / n_mask if n_mask else 0.0}
        if n_mask == 0:
            row.update(status="empty_mask", reason="no mask pixel falls on the crop grid")
        elif row["out_of_range"] > max_out_of_range:
            row.update(status="out_of_range",
                       reason=f"{row['out_of_range']:.0%} of the mask outside the disparity range [{lo}, {hi})")
        else:
            row.update(status="ok", reason="")
            keep.append(k)
        rows.append(row)
    idx = torch.tensor(keep, dtype=torch.int64)
    quantised = lambda t: t.round().clamp(0, 255).to(torch.uint8)  # noqa: E731
    samples = RoISet(quantised(lt[idx]), quantised(rt[idx]), target[idx].to(torch.float32), in_range[idx],
                     (rois.width[idx] / size).to(torch.float64), [rows[len(rows) - len(usable) + k] for k in keep])
    return samples, rows


def pad_to_multiple(x: torch.Tensor, multiple: int) -> tuple[torch.Tensor, tuple[int, int]]:
    """Zero-pad the last two dims of ``x`` at the bottom and right up to a multiple; returns the
    padded tensor and the original (H, W)."""
    h, w = x.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph or pw:
        x = torch.nn.functional.pad(x, (0, pw, 0, ph))
    return x, (h, w)


def random_crop_origin(height: int, width: int, crop: tuple[int, int], generator: torch.Generator) -> tuple[int, int]:
    """Top-left corner of a uniformly random ``crop = (h, w)`` window inside an image."""
    ch, cw = crop
    if ch > height or cw > width:
        raise ValueError(f"crop {crop} is larger than the {height}x{width} image")
    top = int(torch.randint(0, height - ch + 1, (1,), generator=generator))
    left = int(torch.randint(0, width - cw + 1, (1,), generator=generator))
    return top, left
