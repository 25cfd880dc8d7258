"""The 3D detector on instance point clouds (Disp R-CNN §3.3 runs PointRCNN on iDispNet's clouds).

Ours, chosen by measurement on 2 cores (issue 17's prototypes, batch 32 x 512 points, one core: a
PointNet++ SSG encoder 3.2 s per step, PointRCNN's stage 1 28 s, this design 0.27 s), is an
F-PointNet-v1-like estimator at reduced width with PointRCNN's canonical refinement:

* **Canonical input.** Each cloud is rotated about the camera's y axis so that its centroid ray is
  the z axis, then centred on the centroid (:func:`canonicalise`); the heading in that frame is
  close to KITTI's observation angle ``alpha``, which is what the points show.
* **Stage 1 (box estimation).** A T-Net-like PointNet regresses a first centre shift; a second
  PointNet on the shifted points predicts the centre residual, a bin-based heading (``heading_bins``
  classes plus a normalised residual per bin) and the size as a log-ratio to the class mean
  (:class:`BoxCoder`). Losses: centre (both estimates), heading class and residual, size, and
  F-PointNet's corner loss (flip-tolerant).
* **Stage 2 (canonical refinement).** The points are moved into the stage-1 box's frame (its centre
  the origin, its heading the x axis); a third PointNet predicts residuals of centre, heading and
  size and a confidence trained towards the refined box's 3D IoU with its GT (binary cross-entropy
  with a soft target), so that ``score = 2D score x predicted IoU`` ranks detections by box quality.

Every normalisation is GroupNorm, so a sample's output does not depend on its batch: one process
and N ``torchrun`` ranks compute the same thing.

Conventions (KITTI rect frame, x right, y down, z forward). A canonical box is ``(cx, cy, cz, h, w,
l, ry)`` with ``(cx, cy, cz)`` its *geometric* centre (not KITTI's bottom centre).
``R_y(a)`` maps object to camera coordinates as in ``kitti.geometry.rotation_y``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from networks.configs import MEAN_CAR_HWL, Box3DConfig

__all__ = ["MEAN_CAR_HWL", "Box3DConfig", "BoxCoder", "Box3DNet", "Box3DOutput", "canonicalise",
           "boxes_to_canonical", "canonical_to_boxes", "mirrored_heading", "mirror_canonical", "average_boxes", "box_corners",
           "rotate_y", "box3d_losses", "BOX3D_LOSS_NAMES"]

BOX3D_LOSS_NAMES = ("center", "heading_class", "heading_residual", "size", "corner", "refine", "iou")


# ------------------------------------------------------------------------------------------------
# Geometry: rotations about y, the canonical frame, corners
# ------------------------------------------------------------------------------------------------


def rotate_y(points: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """``R_y(angle) @ p`` for points (..., 3) and angles broadcastable to points[..., 0]."""
    c, s = torch.cos(angle), torch.sin(angle)
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    return torch.stack([c * x + s * z, y, -s * x + c * z], dim=-1)


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def canonicalise(points: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """One instance cloud (M, 3) rect -> (canonical points (M, 3), angle, centroid).

    ``angle = atan2(x_c, z_c)`` of the centroid ``c``; canonical points are ``R_y(-angle) p - c'``
    with ``c' = R_y(-angle) c`` = ``(0, y_c, |c|_xz)``, the rotated centroid (returned).
    """
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or not len(p):
        raise ValueError(f"an instance cloud must be a non-empty (M, 3) array, got shape {p.shape}")
    c = p.mean(axis=0)
    angle = float(np.arctan2(c[0], c[2]))
    rot = rotate_y(torch.from_numpy(p), torch.tensor(-angle, dtype=torch.float64)).numpy()
    centroid = rotate_y(torch.from_numpy(c), torch.tensor(-angle, dtype=torch.float64)).numpy()
    return rot - centroid, angle, centroid


def boxes_to_canonical(boxes: np.ndarray, angle: np.ndarray, centroid: np.ndarray) -> np.ndarray:
    """KITTI boxes (N, 7) ``(x, y, z, h, w, l, ry)`` (bottom centre) -> canonical boxes (N, 7) of
    the instances with these ``angle`` (N,) and rotated ``centroid`` (N, 3)."""
    b = torch.as_tensor(np.array(boxes, np.float64)).reshape(-1, 7)
    a = torch.as_tensor(np.asarray(angle, np.float64)).reshape(-1)
    centre = b[:, :3].clone()
    centre[:, 1] -= b[:, 3] / 2
    canon = rotate_y(centre, -a) - torch.as_tensor(np.asarray(centroid, np.float64)).reshape(-1, 3)
    return torch.cat([canon, b[:, 3:6], _wrap(b[:, 6] - a)[:, None]], dim=1).numpy()


def canonical_to_boxes(canonical: np.ndarray, angle: np.ndarray, centroid: np.ndarray) -> np.ndarray:
    """Inverse of :func:`boxes_to_canonical`: canonical boxes -> KITTI boxes, ``ry`` in [-pi, pi)."""
    b = torch.as_tensor(np.asarray(canonical, np.float64)).reshape(-1, 7)
    a = torch.as_tensor(np.asarray(angle, np.float64)).reshape(-1)
    centre = rotate_y(b[:, :3] + torch.as_tensor(np.asarray(centroid, np.float64)).reshape(-1, 3), a)
    centre[:, 1] += b[:, 3] / 2
    return torch.cat([centre, b[:, 3:6], _wrap(b[:, 6] + a)[:, None]], dim=1).numpy()


def mirrored_heading(heading):
    """A canonical heading (numpy array or tensor) mirrored about the centroid ray's vertical plane:
    ``pi - ry``, wrapped to [-pi, pi). The flip augmentation's map (training) and its inverse
    (prediction's mirrored draws)."""
    return (math.pi - heading + math.pi) % (2 * math.pi) - math.pi


def mirror_canonical(boxes: np.ndarray) -> np.ndarray:
    """Canonical boxes (N, 7) mirrored about the centroid ray's vertical plane (``x -> -x``,
    :func:`mirrored_heading`): the training's flip augmentation, its own inverse."""
    out = np.array(boxes, np.float64).reshape(-1, 7)
    out[:, 0] *= -1
    out[:, 6] = mirrored_heading(out[:, 6])
    return out


def average_boxes(estimates: np.ndarray) -> np.ndarray:
    """K canonical estimates of each of N boxes (K, N, 7) -> one box each (N, 7).

    The centre is the mean, the size the geometric mean (sizes are regressed as log-ratios). A box
    and its turn by pi are the same box, so the heading's axis is the mean of the doubled angles;
    it then points the way the first estimate points. (A vote of the estimates turned more cars
    the wrong way than the first draw alone: on the demo's val detections 166 of 724 against 139.
    The devkit's 3D IoU does not see a car's direction, but a user and KITTI's AOS do.) One
    estimate is returned as it is."""
    est = np.asarray(estimates, np.float64)
    if est.ndim != 3 or est.shape[2] != 7 or not est.shape[0]:
        raise ValueError(f"estimates must be (K >= 1, N, 7), got shape {est.shape}")
    if est.shape[0] == 1:
        return est[0].copy()
    out = np.empty(est.shape[1:])
    out[:, :3] = est[:, :, :3].mean(axis=0)
    out[:, 3:6] = np.exp(np.log(est[:, :, 3:6]).mean(axis=0))
    heading = est[:, :, 6]
    axis = 0.5 * np.arctan2(np.sin(2 * heading).sum(axis=0), np.cos(2 * heading).sum(axis=0))
    axis = np.where(np.cos(heading[0] - axis) < 0, axis + math.pi, axis)
    out[:, 6] = np.remainder(axis + math.pi, 2 * math.pi) - math.pi
    return out


_CORNER_SIGNS = torch.tensor([[1, 1, 1], [1, 1, -1], [-1, 1, -1], [-1, 1, 1],
                              [1, -1, 1], [1, -1, -1], [-1, -1, -1], [-1, -1, 1]], dtype=torch.float64)


def box_corners(centre: torch.Tensor, dims: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """(B, 8, 3) corners of boxes with geometric ``centre`` (B, 3), ``dims`` (B, 3) = (h, w, l) and
    ``heading`` (B,); the order of ``kitti.geometry.Boxes3D.corners`` (bottom ring first)."""
    signs = _CORNER_SIGNS.to(centre.dtype)
    half = torch.stack([dims[:, 2], dims[:, 0], dims[:, 1]], dim=1) / 2  # (l, h, w) / 2 along (x, y, z)
    local = signs[None] * half[:, None, :]
    return rotate_y(local, heading[:, None]) + centre[:, None, :]


# ------------------------------------------------------------------------------------------------
# The box coder
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BoxCoder:
    """Bin-based heading and class-mean size, as F-PointNet encodes them.

    Heading: bin ``k`` of ``bins`` is centred at ``k * 2 pi / bins`` (bin 0 at 0); an angle belongs
    to the bin whose centre is nearest (half-open: an angle exactly between two centres goes to the
    upper bin), and its residual is ``(angle - centre_k) / (pi / bins)``, in [-1, 1). Size:
    ``log(hwl / mean)``.
    """

    bins: int
    mean_size: tuple[float, float, float] = MEAN_CAR_HWL
    _mean: torch.Tensor = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_mean", torch.tensor(self.mean_size, dtype=torch.float64))

    @property
    def bin_width(self) -> float:
        return 2 * math.pi / self.bins

    def encode_heading(self, angle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        w = self.bin_width
        a = torch.remainder(angle.to(torch.float64), 2 * math.pi)  # [0, 2 pi)
        k = torch.floor((a + w / 2) / w)
        residual = (a - k * w) / (w / 2)
        return torch.remainder(k.long(), self.bins), residual.to(angle.dtype)

    def decode_heading(self, bin_index: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        w = self.bin_width
        return _wrap(bin_index.to(residual.dtype) * w + residual * (w / 2))

    def encode_size(self, dims: torch.Tensor) -> torch.Tensor:
        return torch.log(dims / self._mean.to(dims.dtype))

    def decode_size(self, code: torch.Tensor) -> torch.Tensor:
        return self._mean.to(code.dtype) * torch.exp(code)


# ------------------------------------------------------------------------------------------------
# The network
# ------------------------------------------------------------------------------------------------


class _PointNet(nn.Module):
    """Shared per-point MLP (1x1 convolutions, GroupNorm, ReLU) then a max over the points."""

    def __init__(self, channels: list[int], groups: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for c_in, c_out in zip(channels[:-1], channels[1:]):
            layers += [nn.Conv1d(c_in, c_out, 1, bias=False), nn.GroupNorm(groups, c_out), nn.ReLU(inplace=True)]
        self.mlp = nn.Sequential(*layers)

    def forward(self, points: torch.Tensor) -> torch.Tensor:  # (B, P, C) -> (B, C_out)
        return self.mlp(points.transpose(1, 2)).amax(dim=2)


def _head(channels: list[int], groups: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for c_in, c_out in zip(channels[:-2], channels[1:-1]):
        layers += [nn.Linear(c_in, c_out, bias=False), nn.GroupNorm(groups, c_out), nn.ReLU(inplace=True)]
    layers.append(nn.Linear(channels[-2], channels[-1]))
    return nn.Sequential(*layers)


@dataclass
class Box3DOutput:
    """The network's predictions for a batch, all in the canonical frame."""

    tnet_center: torch.Tensor  # (B, 3) the first centre estimate
    center: torch.Tensor  # (B, 3) stage 1's centre
    heading_scores: torch.Tensor  # (B, bins) logits
    heading_residuals: torch.Tensor  # (B, bins) normalised residual per bin
    size_code: torch.Tensor  # (B, 3) log(hwl / mean)
    stage1: torch.Tensor  # (B, 7) stage 1's decoded box (predicted bin), canonical
    refine: torch.Tensor | None  # (B, 7) stage 2's residuals: centre (box frame), heading, log size
    iou_logit: torch.Tensor | None  # (B,)
    boxes: torch.Tensor  # (B, 7) the final canonical boxes (refined where refine is on)


class Box3DNet(nn.Module):
    """Canonical instance clouds (B, P, 3) and their centroid depths (B,) -> :class:`Box3DOutput`."""

    def __init__(self, config: Box3DConfig) -> None:
        super().__init__()
        self.config = config
        self.coder = BoxCoder(config.heading_bins, config.mean_size)
        c, g, nh = config.channels, config.norm_groups, config.heading_bins
        self.tnet = _PointNet([3, c(128), c(128), c(256)], g)
        self.tnet_head = _head([c(256) + 1, c(256), c(128), 3], g)
        self.box_net = _PointNet([3, c(128), c(128), c(256), c(512)], g)
        self.box_head = _head([c(512) + 1, c(512), c(256), 3 + 2 * nh + 3], g)
        if config.refine:
            self.refine_net = _PointNet([3, c(128), c(128), c(256), c(512)], g)
            self.refine_head = _head([c(512) + 1 + 3, c(512), c(256), 3 + 1 + 3 + 1], g)

    def forward(self, points: torch.Tensor, depth: torch.Tensor) -> Box3DOutput:
        cfg, nh = self.config, self.config.heading_bins
        d = (depth / cfg.depth_scale)[:, None].to(points.dtype)
        tnet_center = self.tnet_head(torch.cat([self.tnet(points), d], dim=1))
        shifted = points - tnet_center[:, None, :]
        out = self.box_head(torch.cat([self.box_net(shifted), d], dim=1))
        center = tnet_center + out[:, :3]
        scores, residuals = out[:, 3:3 + nh], out[:, 3 + nh:3 + 2 * nh]
        size_code = out[:, 3 + 2 * nh:]
        k = scores.argmax(dim=1)
        heading = self.coder.decode_heading(k, residuals.gather(1, k[:, None])[:, 0])
        stage1 = torch.cat([center, self.coder.decode_size(size_code), heading[:, None]], dim=1)
        refine = iou_logit = None
        boxes = stage1
        if cfg.refine:
            first = stage1.detach()
            local = rotate_y(points - first[:, None, :3], -first[:, None, 6])
            dims = first[:, 3:6] / self.coder._mean.to(first.dtype)
            res = self.refine_head(torch.cat([self.refine_net(local), d, dims], dim=1))
            refine, iou_logit = res[:, :7], res[:, 7]
            boxes = apply_refinement(first, refine)
        return Box3DOutput(tnet_center, center, scores, residuals, size_code, stage1, refine, iou_logit, boxes)


def apply_refinement(first: torch.Tensor, refine: torch.Tensor) -> torch.Tensor:
    """Stage 2's residuals on stage 1's boxes: the centre moves by ``R_y(ry_1) dc`` (``dc`` in the
    first box's frame), the heading by ``dry``, the size by ``exp(ds)``."""
    center = first[:, :3] + rotate_y(refine[:, :3], first[:, 6])
    heading = _wrap(first[:, 6] + refine[:, 3])
    return torch.cat([center, first[:, 3:6] * torch.exp(refine[:, 4:7]), heading[:, None]], dim=1)


# ------------------------------------------------------------------------------------------------
# Losses
# ------------------------------------------------------------------------------------------------


def _corner_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """F-PointNet's corner loss per box: Huber of the corner distances, against the GT box or the GT
    box turned by pi, whichever is closer (a car's box is the same box either way)."""
    pc = box_corners(pred[:, :3], pred[:, 3:6], pred[:, 6])
    tc = box_corners(target[:, :3], target[:, 3:6], target[:, 6])
    tf = box_corners(target[:, :3], target[:, 3:6], target[:, 6] + math.pi)
    dist = torch.minimum((pc - tc).norm(dim=2).sum(1), (pc - tf).norm(dim=2).sum(1))
    return F.huber_loss(dist, torch.zeros_like(dist), reduction="none", delta=1.0)


def _huber(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return F.huber_loss(a, b, reduction="none", delta=1.0).reshape(len(a), -1).sum(1)


def box3d_losses(net: Box3DNet, out: Box3DOutput, target: torch.Tensor, has_target: torch.Tensor,
                 iou_target: torch.Tensor | None) -> dict[str, torch.Tensor]:
    """The training losses, each a mean over the batch's samples with a GT box (``iou`` over every
    sample: an instance without GT learns a confidence of 0). ``target`` (B, 7) canonical GT boxes
    (any finite values where ``has_target`` is false), ``iou_target`` (B,) the refined boxes' 3D IoU
    with their GT (0 without one), needed when the network refines."""
    cfg, coder = net.config, net.coder
    pos = has_target.to(out.center.dtype)
    n_pos = pos.sum().clamp(min=1.0)

    def mean(v: torch.Tensor) -> torch.Tensor:
        return (v * pos).sum() / n_pos

    gt_center, gt_dims, gt_heading = target[:, :3], target[:, 3:6], target[:, 6]
    gt_bin, gt_res = coder.encode_heading(gt_heading)
    res_of_gt_bin = out.heading_residuals.gather(1, gt_bin[:, None])[:, 0]
    # Stage 1's box with the GT bin (F-PointNet): the corner loss trains centre, residual and size.
    with_gt_bin = torch.cat([out.center, coder.decode_size(out.size_code),
                             coder.decode_heading(gt_bin, res_of_gt_bin)[:, None]], dim=1)
    losses = {
        "center": mean(_huber(out.center, gt_center) + _huber(out.tnet_center, gt_center)),
        "heading_class": mean(F.cross_entropy(out.heading_scores, gt_bin, reduction="none")),
        "heading_residual": cfg.residual_weight * mean(_huber(res_of_gt_bin, gt_res)),
        "size": cfg.residual_weight * mean(_huber(out.size_code, coder.encode_size(gt_dims))),
        "corner": cfg.corner_weight * mean(_corner_loss(with_gt_bin, target)),
    }
    zero = out.center.sum() * 0
    losses["refine"], losses["iou"] = zero, zero
    if out.refine is not None:
        first = out.stage1.detach()
        dc = rotate_y(gt_center - first[:, :3], -first[:, 6])
        # the heading change to the nearer of the GT heading and its turn by pi
        dh = torch.remainder(gt_heading - first[:, 6] + math.pi / 2, math.pi) - math.pi / 2
        ds = torch.log(gt_dims / first[:, 3:6])
        res_target = torch.cat([dc, dh[:, None], ds], dim=1)
        losses["refine"] = mean(_huber(out.refine, res_target)) + cfg.corner_weight * mean(
            _corner_loss(out.boxes, target))
        if iou_target is None:
            raise ValueError("a refining network needs iou_target")
        losses["iou"] = F.binary_cross_entropy_with_logits(out.iou_logit, iou_target.to(out.iou_logit.dtype))
    return losses
