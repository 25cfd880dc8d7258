"""Stereo RoI crop-and-align of Disp R-CNN (Sun, Chen et al., CVPR 2020, eqs. 2-4).

Per instance, a left box in ``image_2`` and a right box in ``image_3`` become two crops of the same
size that share the rows and have the same width, each anchored at its own box's left edge. Cutting
the crops there removes the global offset ``b_l - b_r`` from the disparity, so iDispNet only sees
the *instance disparity* ``D_i = D_f - (b_l - b_r)``, rescaled to the crop's width
``D'_i = D_i * W / w`` with ``w = max(w_l, w_r)`` (the paper's ``D_i / max(w_l, w_r) * W``).

Conventions (the only ones used here):

* **RoI coordinates are pixel-edge coordinates**, the convention of ``torchvision.ops.roi_align``
  with ``aligned=True`` (and Detectron2): pixel column ``u`` covers ``[u, u + 1)`` and its centre is at
  ``u + 0.5``; a box ``(x1, y1, x2, y2)`` is the continuous region ``[x1, x2] x [y1, y2]`` and its width
  is ``x2 - x1``. KITTI labels and ``kitti.geometry.Boxes2D`` put pixel centres at integer
  coordinates and name the first and last pixel a box contains: :func:`edge_boxes` converts them
  (``x2 + 1``, ``y2 + 1``). The offset ``b_l - b_r`` and all disparities are differences of columns, so
  they are the same in either convention; full-frame arrays are indexed ``[row v, column u]`` and
  pixel ``[v, u]`` projects (``Calibration``) at image coordinates ``(u, v)``.
* Disparity is positive and referenced to the left image (``kitti.geometry.Calibration``):
  ``D_f = u_left - u_right``, ``0`` (or less, or NaN) means "no measurement".
* **Clipping**: :func:`make_rois` clips both boxes to the image ``[0, W_img] x [0, H_img]`` *before*
  anything else, so ``b_l``, ``b_r``, the widths and the offset are those of the clipped boxes (a
  truncated object's box starts at the image border). With ``clip=False`` the boxes are taken as
  they are (whole projections of an object reaching past the border, as render-pseudo-gt's RoI
  pair): the crops then cover image and beyond, and the offset keeps the object's geometry. A box
  that does not overlap the image at all is an error.
* **Rows**: both crops use the union of the two (clipped) boxes' vertical extents,
  ``[min(y1_l, y1_r), max(y2_l, y2_r)]``, as the paper does. The crops must share their rows so that
  epipolar lines stay crop rows; for a rectified pair an object occupies the same rows in both views,
  so the union only absorbs the detector's noise.
* **Width**: ``w = max(w_l, w_r)``; each crop is ``[b, b + w]`` with ``b`` its box's left edge, so the
  narrower box is widened on its *right* side. The widened part may leave the image on the right:
  the image crops there read ``roi_align``'s border handling (the edge pixel up to half a pixel out,
  zeros beyond), and the targets there are invalid.
* **Resampling**: images go through ``roi_align`` (bilinear, ``aligned=True``, ``sampling_ratio``
  samples per bin and axis, averaged). Disparity and masks use *nearest* sampling, so a disparity is
  never blended across an object edge: crop pixel ``(i, j)`` has its centre at
  ``x = b + (j + 0.5) w / W``, ``y = top + (i + 0.5) h / H`` and takes the image pixel that contains it,
  ``[floor(y), floor(x)]`` -- the same geometry in which ``roi_align`` puts that bin's centre.
  :func:`to_full_frame` inverts this map (nearest, or bilinear among valid crop pixels only).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np
import torch

from kitti.geometry import Boxes2D, Calibration

__all__ = [
    "StereoRoIs",
    "edge_boxes",
    "make_rois",
    "crop_pair",
    "crop_targets",
    "to_full_frame",
    "to_points",
    "photometric_jitter",
]

BoxesLike = torch.Tensor | np.ndarray | Boxes2D | Sequence[Sequence[float]]


@dataclass(frozen=True, eq=False)
class StereoRoIs:
    """N stereo RoIs, all float64 on one device (``batch_index`` int64). Build with :func:`make_rois`.

    ``left_boxes`` / ``right_boxes``: the input boxes clipped to the image (edge coordinates).
    ``crop_boxes_left`` / ``crop_boxes_right``: the regions actually cropped,
    ``(b, top, b + width, bottom)`` with ``b`` = the clipped box's ``x1``.
    ``width``: ``max(w_l, w_r)`` of the clipped boxes; ``height``: ``bottom - top``.
    ``offset``: ``b_l - b_r`` (pixels; full-frame disparity = instance disparity + offset).
    ``image_size``: ``(H_img, W_img)`` as in a tensor's ``shape[-2:]``.
    """

    left_boxes: torch.Tensor
    right_boxes: torch.Tensor
    batch_index: torch.Tensor
    crop_boxes_left: torch.Tensor
    crop_boxes_right: torch.Tensor
    width: torch.Tensor
    offset: torch.Tensor
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return int(self.batch_index.shape[0])

    @property
    def height(self) -> torch.Tensor:
        return self.crop_boxes_left[:, 3] - self.crop_boxes_left[:, 1]

    def roi_align_boxes(self, side: Literal["left", "right"]) -> torch.Tensor:
        """(N, 5) ``(batch index, x1, y1, x2, y2)`` of one side's crops, as ``roi_align`` takes them."""
        if side not in ("left", "right"):
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        boxes = self.crop_boxes_left if side == "left" else self.crop_boxes_right
        return torch.cat([self.batch_index.to(boxes.dtype)[:, None], boxes], dim=1)


def _boxes_tensor(boxes: BoxesLike, name: str) -> torch.Tensor:
    if isinstance(boxes, Boxes2D):
        boxes = boxes.array
    if isinstance(boxes, torch.Tensor):
        t = boxes.detach().to(torch.float64).clone()
    else:
        try:
            t = torch.from_numpy(np.array(boxes, dtype=np.float64))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} must be numeric: {exc}") from None
    if t.numel() == 0:
        t = t.reshape(0, 4)
    if t.ndim != 2 or t.shape[1] != 4:
        raise ValueError(f"{name} must have shape (N, 4) (x1, y1, x2, y2), got {tuple(t.shape)}")
    return t


def edge_boxes(boxes: BoxesLike, inclusive: bool = True) -> torch.Tensor:
    """Boxes in the project's pixel-centre convention (``Boxes2D``, KITTI) -> this module's edge
    coordinates, as a float64 (N, 4) tensor.

    ``inclusive=True``: ``x1..x2`` name the first and last pixel the box contains (KITTI labels, boxes
    of rendered masks): ``(x1, y1, x2 + 1, y2 + 1)``. ``inclusive=False``: the box is a continuous
    region in pixel-centre coordinates (e.g. a projected 3D box): every coordinate ``+ 0.5``.
    """
    t = _boxes_tensor(boxes, "boxes")
    if inclusive:
        return t + torch.tensor([0.0, 0.0, 1.0, 1.0], dtype=t.dtype, device=t.device)
    return t + 0.5


def _check_side(boxes: torch.Tensor, side: str, height: int, width: int) -> None:
    finite = torch.isfinite(boxes).all(dim=1)
    if not bool(finite.all()):
        n = int(torch.nonzero(~finite)[0, 0])
        raise ValueError(f"{side} box of instance {n} has non-finite coordinates: {boxes[n].tolist()}")
    empty = (boxes[:, 2] <= boxes[:, 0]) | (boxes[:, 3] <= boxes[:, 1])
    if bool(empty.any()):
        n = int(torch.nonzero(empty)[0, 0])
        raise ValueError(
            f"{side} box of instance {n} has zero or negative width or height (needs x2 > x1 and y2 > y1): "
            f"{boxes[n].tolist()}"
        )
    outside = (boxes[:, 0] >= width) | (boxes[:, 2] <= 0) | (boxes[:, 1] >= height) | (boxes[:, 3] <= 0)
    if bool(outside.any()):
        n = int(torch.nonzero(outside)[0, 0])
        raise ValueError(
            f"{side} box of instance {n} lies wholly outside the {width}x{height} image: {boxes[n].tolist()}"
        )


def make_rois(
    left_boxes: BoxesLike,
    right_boxes: BoxesLike,
    batch_index: torch.Tensor | np.ndarray | Sequence[int] | None,
    image_size: tuple[int, int],
    clip: bool = True,
) -> StereoRoIs:
    """Validate, clip (unless ``clip=False``) and align N left/right box pairs (edge coordinates, see
    the module docstring).

    ``batch_index`` (N,) names each instance's image in the batch (``None``: all image 0).
    ``image_size`` is ``(H_img, W_img)``. Raises ValueError, naming the instance, for non-finite
    coordinates, ``x2 <= x1`` or ``y2 <= y1``, a box wholly outside the image, a negative or
    non-integer batch index, or different numbers of left and right boxes.
    """
    if len(image_size) != 2 or any(int(s) != s or s < 1 for s in image_size):
        raise ValueError(f"image_size must be (height, width) with positive integers, got {image_size!r}")
    height, width = int(image_size[0]), int(image_size[1])
    left = _boxes_tensor(left_boxes, "left_boxes")
    right = _boxes_tensor(right_boxes, "right_boxes").to(left.device)
    nl, nr = left.shape[0], right.shape[0]
    if nl != nr:
        missing, side = (nr, "right") if nl > nr else (nl, "left")
        raise ValueError(
            f"{nl} left boxes but {nr} right boxes: instance {missing} has no {side} box"
        )
    n = nl
    if batch_index is None:
        bidx = torch.zeros(n, dtype=torch.int64, device=left.device)
    else:
        raw = batch_index if isinstance(batch_index, torch.Tensor) else torch.as_tensor(np.asarray(batch_index))
        raw = raw.detach().to(left.device)
        if raw.numel() == 0:
            raw = raw.reshape(0)
        if raw.ndim != 1 or raw.shape[0] != n:
            raise ValueError(f"batch_index must have shape ({n},), got {tuple(raw.shape)}")
        if raw.is_floating_point():
            bad = ~torch.isfinite(raw) | (raw != torch.floor(raw))
            if bool(bad.any()):
                k = int(torch.nonzero(bad)[0, 0])
                raise ValueError(f"batch_index of instance {k} is not an integer: {raw[k].item()}")
        bidx = raw.to(torch.int64)
        if bool((bidx < 0).any()):
            k = int(torch.nonzero(bidx < 0)[0, 0])
            raise ValueError(f"batch_index of instance {k} is negative: {int(bidx[k])}")
    _check_side(left, "left", height, width)
    _check_side(right, "right", height, width)

    def clip_to_image(b: torch.Tensor) -> torch.Tensor:
        out = b.clone()
        out[:, 0::2] = out[:, 0::2].clamp(0.0, float(width))
        out[:, 1::2] = out[:, 1::2].clamp(0.0, float(height))
        return out

    if clip:
        left, right = clip_to_image(left), clip_to_image(right)
    crop_width = torch.maximum(left[:, 2] - left[:, 0], right[:, 2] - right[:, 0])
    top = torch.minimum(left[:, 1], right[:, 1])
    bottom = torch.maximum(left[:, 3], right[:, 3])
    crop_left = torch.stack([left[:, 0], top, left[:, 0] + crop_width, bottom], dim=1)
    crop_right = torch.stack([right[:, 0], top, right[:, 0] + crop_width, bottom], dim=1)
    return StereoRoIs(
        left_boxes=left,
        right_boxes=right,
        batch_index=bidx,
        crop_boxes_left=crop_left,
        crop_boxes_right=crop_right,
        width=crop_width,
        offset=left[:, 0] - right[:, 0],
        image_size=(height, width),
    )


def _check_size(size: tuple[int, int]) -> tuple[int, int]:
    if len(size) != 2 or any(int(s) != s or s < 1 for s in size):
        raise ValueError(f"size must be (H, W) with positive integers, got {size!r}")
    return int(size[0]), int(size[1])


def crop_pair(
    left_images: torch.Tensor,
    right_images: torch.Tensor,
    rois: StereoRoIs,
    size: tuple[int, int] = (224, 224),
    sampling_ratio: int = 2,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Crop and align every RoI of the batch: ``(left_crops, right_crops)``, each (N, C, H, W).

    ``left_images`` / ``right_images``: (B, C, H_img, W_img) float tensors of the same shape (C = 3 for
    RGB). One batched ``roi_align`` call per side (``aligned=True``, ``spatial_scale=1``).
    """
    H, W = _check_size(size)
    if int(sampling_ratio) != sampling_ratio or sampling_ratio < 1:
        raise ValueError(f"sampling_ratio must be a positive integer, got {sampling_ratio!r}")
    for name, t in (("left_images", left_images), ("right_images", right_images)):
        if not isinstance(t, torch.Tensor) or t.ndim != 4 or not t.is_floating_point():
            raise ValueError(f"{name} must be a (B, C, H_img, W_img) float tensor")
    if left_images.shape != right_images.shape:
        raise ValueError(
            f"left_images and right_images must have the same shape, got {tuple(left_images.shape)} "
            f"and {tuple(right_images.shape)}"
        )
    if tuple(left_images.shape[-2:]) != rois.image_size:
        raise ValueError(f"images are {tuple(left_images.shape[-2:])} but the RoIs were made for {rois.image_size}")
    n = len(rois)
    b, c = left_images.shape[:2]
    if n == 0:
        empty = left_images.new_zeros((0, c, H, W))
        return empty, empty.clone()
    if int(rois.batch_index.max()) >= b:
        k = int(torch.nonzero(rois.batch_index >= b)[0, 0])
        raise ValueError(f"batch_index of instance {k} is {int(rois.batch_index[k])} but the batch has {b} images")
    # imported here: training processes (torchrun ranks, passive children) use this module's
    # jitter only and so start without torchvision, about 3 s sooner on 2 cores
    from torchvision.ops import roi_align

    out = []
    for images, side in ((left_images, "left"), (right_images, "right")):
        boxes = rois.roi_align_boxes(side).to(device=images.device, dtype=images.dtype)
        out.append(
            roi_align(images, boxes, output_size=(H, W), spatial_scale=1.0, sampling_ratio=int(sampling_ratio), aligned=True)
        )
    return out[0], out[1]


def _grid_pixels(rois: StereoRoIs, size: tuple[int, int], device: torch.device):
    """Source pixels of the crop grid's centres: rows (N,H), cols (N,W) int64 clamped into the image,
    and whether each row / column is inside it."""
    H, W = size
    h_img, w_img = rois.image_size
    crop = rois.crop_boxes_left.to(device)
    j = torch.arange(W, dtype=torch.float64, device=device) + 0.5
    i = torch.arange(H, dtype=torch.float64, device=device) + 0.5
    x = crop[:, 0:1] + j[None, :] * ((crop[:, 2] - crop[:, 0]) / W)[:, None]
    y = crop[:, 1:2] + i[None, :] * ((crop[:, 3] - crop[:, 1]) / H)[:, None]
    cols = torch.floor(x).to(torch.int64)
    rows = torch.floor(y).to(torch.int64)
    in_x = (cols >= 0) & (cols < w_img)
    in_y = (rows >= 0) & (rows < h_img)
    return rows.clamp(0, h_img - 1), cols.clamp(0, w_img - 1), in_y, in_x


def crop_targets(
    disparity: torch.Tensor,
    masks: torch.Tensor | None,
    rois: StereoRoIs,
    size: tuple[int, int] = (224, 224),
    masks_per: Literal["instance", "image"] = "instance",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Training targets on the left crop grid: ``(target (N, H, W), valid (N, H, W) bool)``.

    ``disparity``: (B, H_img, W_img) full-frame left disparity (``<= 0`` or NaN = invalid).
    ``masks``: bool, (N, H_img, W_img) one per instance (``masks_per="instance"``) or (B, H_img, W_img)
    one per image, shared by that image's instances (``masks_per="image"``); ``None`` = every pixel.
    Both are sampled nearest (module docstring). ``valid`` = inside the image, in the mask, and
    ``D_f > 0``; there ``target = (D_f - offset) * W / width``, elsewhere 0. The target has the
    disparity's dtype (arithmetic in float64).
    """
    H, W = _check_size(size)
    if not isinstance(disparity, torch.Tensor) or disparity.ndim != 3 or not disparity.is_floating_point():
        raise ValueError("disparity must be a (B, H_img, W_img) float tensor")
    if tuple(disparity.shape[-2:]) != rois.image_size:
        raise ValueError(f"disparity is {tuple(disparity.shape[-2:])} but the RoIs were made for {rois.image_size}")
    if masks_per not in ("instance", "image"):
        raise ValueError(f"masks_per must be 'instance' or 'image', got {masks_per!r}")
    n, b = len(rois), disparity.shape[0]
    device = disparity.device
    if masks is not None:
        if not isinstance(masks, torch.Tensor) or masks.ndim != 3 or tuple(masks.shape[-2:]) != rois.image_size:
            raise ValueError(f"masks must be a (N or B, {rois.image_size[0]}, {rois.image_size[1]}) bool tensor")
        expected = n if masks_per == "instance" else b
        if masks.shape[0] != expected:
            raise ValueError(f"masks_per={masks_per!r} needs {expected} masks, got {masks.shape[0]}")
        masks = masks.to(device=device, dtype=torch.bool)
    if n == 0:
        return disparity.new_zeros((0, H, W)), torch.zeros((0, H, W), dtype=torch.bool, device=device)
    bidx = rois.batch_index.to(device)
    if int(bidx.max()) >= b:
        k = int(torch.nonzero(bidx >= b)[0, 0])
        raise ValueError(f"batch_index of instance {k} is {int(bidx[k])} but disparity has {b} images")
    rows, cols, in_y, in_x = _grid_pixels(rois, (H, W), device)
    r, c = rows[:, :, None], cols[:, None, :]
    d = disparity[bidx[:, None, None], r, c].to(torch.float64)
    valid = in_y[:, :, None] & in_x[:, None, :] & torch.isfinite(d) & (d > 0)
    if masks is not None:
        which = torch.arange(n, device=device) if masks_per == "instance" else bidx
        valid &= masks[which[:, None, None], r, c]
    scale = (W / rois.width.to(device))[:, None, None]
    target = (d - rois.offset.to(device)[:, None, None]) * scale
    target = torch.where(valid, target, torch.zeros_like(target))
    return target.to(disparity.dtype), valid


def to_full_frame(
    pred: torch.Tensor,
    rois: StereoRoIs,
    valid: torch.Tensor | None = None,
    mode: Literal["nearest", "bilinear"] = "nearest",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Crop-grid instance disparity ``D'_i`` (N, H, W) -> full-frame left disparity, per instance:
    ``(disparity (N, H_img, W_img), valid (N, H_img, W_img) bool)``.

    ``D_f = D'_i * width / W + offset`` at the image pixels whose centre lies inside the left crop
    region; 0 and invalid elsewhere, where ``valid`` (N, H, W; default all True) is False, and where
    the resulting ``D_f <= 0`` (no measurement). Image pixel ``[v, u]`` maps to the crop point
    ``((u + 0.5 - b) W / w, (v + 0.5 - top) H / h)``. ``mode="nearest"`` takes the crop pixel that
    contains it (the exact inverse of :func:`crop_targets` where the two maps are 1:1, e.g.
    ``W == w`` with integer crop boxes); ``mode="bilinear"`` interpolates among *valid* crop pixels
    only (weights renormalised), while the validity itself is always the nearest crop pixel's, so
    masks stay crisp and no value is blended across a mask edge. Arithmetic in float64; the result
    has ``pred``'s dtype.
    """
    if mode not in ("nearest", "bilinear"):
        raise ValueError(f"mode must be 'nearest' or 'bilinear', got {mode!r}")
    if not isinstance(pred, torch.Tensor) or pred.ndim != 3 or not pred.is_floating_point():
        raise ValueError("pred must be an (N, H, W) float tensor")
    n, H, W = pred.shape
    if n != len(rois):
        raise ValueError(f"pred has {n} instances but there are {len(rois)} RoIs")
    device = pred.device
    if valid is None:
        valid = torch.ones(pred.shape, dtype=torch.bool, device=device)
    elif not isinstance(valid, torch.Tensor) or tuple(valid.shape) != tuple(pred.shape):
        raise ValueError(f"valid must be a bool tensor of pred's shape {tuple(pred.shape)}")
    valid = valid.to(device=device, dtype=torch.bool)
    h_img, w_img = rois.image_size
    if n == 0:
        return pred.new_zeros((0, h_img, w_img)), torch.zeros((0, h_img, w_img), dtype=torch.bool, device=device)
    crop = rois.crop_boxes_left.to(device)
    u = torch.arange(w_img, dtype=torch.float64, device=device) + 0.5
    v = torch.arange(h_img, dtype=torch.float64, device=device) + 0.5
    jc = (u[None, :] - crop[:, 0:1]) * (W / (crop[:, 2] - crop[:, 0]))[:, None]  # (N, W_img)
    ic = (v[None, :] - crop[:, 1:2]) * (H / (crop[:, 3] - crop[:, 1]))[:, None]  # (N, H_img)
    inside = ((ic >= 0) & (ic < H))[:, :, None] & ((jc >= 0) & (jc < W))[:, None, :]
    j = torch.floor(jc).clamp(0, W - 1).to(torch.int64)
    i = torch.floor(ic).clamp(0, H - 1).to(torch.int64)
    k = torch.arange(n, device=device)[:, None, None]
    ok = inside & valid[k, i[:, :, None], j[:, None, :]]
    p = pred.to(torch.float64)
    if mode == "nearest":
        inst = p[k, i[:, :, None], j[:, None, :]]
    else:
        gx = (2.0 * jc / W - 1.0)[:, None, :].expand(n, h_img, w_img)
        gy = (2.0 * ic / H - 1.0)[:, :, None].expand(n, h_img, w_img)
        grid = torch.stack([gx, gy], dim=-1)
        w8 = valid.to(torch.float64)[:, None]
        num = torch.nn.functional.grid_sample(
            (torch.where(valid, p, torch.zeros_like(p)))[:, None], grid, mode="bilinear",
            padding_mode="border", align_corners=False,
        )[:, 0]
        den = torch.nn.functional.grid_sample(w8, grid, mode="bilinear", padding_mode="border", align_corners=False)[:, 0]
        ok &= den > 0
        inst = num / torch.where(den > 0, den, torch.ones_like(den))
    full = inst * (rois.width.to(device) / W)[:, None, None] + rois.offset.to(device)[:, None, None]
    ok &= torch.isfinite(full) & (full > 0)
    full = torch.where(ok, full, torch.zeros_like(full))
    return full.to(pred.dtype), ok


def to_points(disparity: torch.Tensor, valid: torch.Tensor, calib: Calibration) -> list[np.ndarray]:
    """Full-frame left disparity -> rect-frame points, one float64 (M_n, 3) array per instance.

    ``disparity`` / ``valid``: (N, H_img, W_img) as :func:`to_full_frame` returns them (or one
    (H_img, W_img) map, giving a one-element list). Pixel ``[v, u]`` with ``D > 0`` becomes
    ``Calibration.img_to_rect(u, v, Z)`` with ``Z = f_u B / D`` (``Calibration.disparity_to_depth``),
    in row-major pixel order.
    """
    if disparity.ndim == 2:
        disparity, valid = disparity[None], valid[None]
    if disparity.ndim != 3 or tuple(valid.shape) != tuple(disparity.shape):
        raise ValueError(
            f"disparity and valid must both be (N, H_img, W_img), got {tuple(disparity.shape)} and {tuple(valid.shape)}"
        )
    d_all = disparity.detach().to("cpu", torch.float64).numpy()
    v_all = valid.detach().to("cpu", torch.bool).numpy()
    out = []
    for d, m in zip(d_all, v_all):
        rows, cols = np.nonzero(m & np.isfinite(d) & (d > 0))
        z = calib.disparity_to_depth(d[rows, cols])
        out.append(calib.img_to_rect(cols.astype(np.float64), rows.astype(np.float64), z, camera=2))
    return out


def photometric_jitter(
    left_crops: torch.Tensor,
    right_crops: torch.Tensor,
    generator: torch.Generator | None = None,
    brightness: float = 0.2,
    contrast: float = 0.2,
    shared: bool = True,
    value_range: tuple[float, float] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random per-instance colour change of (N, C, H, W) crop pairs; geometry is untouched.

    Per instance, ``x -> ((x - m) * c + m) * s`` with contrast ``c ~ U(1 - contrast, 1 + contrast)``,
    brightness ``s ~ U(1 - brightness, 1 + brightness)`` and pivot ``m`` the crop's mean over channels
    and pixels (multiplicative, so it works for any value scale). ``shared=True`` applies the *same*
    map to both views (same ``c``, ``s`` and the pivot = mean of both crops), keeping them
    photometrically consistent for matching; ``shared=False`` draws independent ``c``, ``s`` and uses
    each crop's own mean (simulating the two cameras' exposure differences). Draw order from the CPU
    ``generator``: ``c`` (N), ``s`` (N), then for ``shared=False`` the right view's ``c``, ``s``.
    ``value_range=(lo, hi)`` clamps the result; ``None`` leaves it unclamped.
    """
    for name, t in (("left_crops", left_crops), ("right_crops", right_crops)):
        if not isinstance(t, torch.Tensor) or t.ndim != 4 or not t.is_floating_point():
            raise ValueError(f"{name} must be an (N, C, H, W) float tensor")
    if left_crops.shape != right_crops.shape:
        raise ValueError(
            f"left_crops and right_crops must have the same shape, got {tuple(left_crops.shape)} and {tuple(right_crops.shape)}"
        )
    for name, val in (("brightness", brightness), ("contrast", contrast)):
        if not (math.isfinite(val) and 0.0 <= val < 1.0):
            raise ValueError(f"{name} must be in [0, 1), got {val!r}")
    n = left_crops.shape[0]

    def draw(strength: float) -> torch.Tensor:
        r = torch.rand(n, generator=generator, dtype=torch.float64)
        return (1.0 + (2.0 * r - 1.0) * strength).to(device=left_crops.device, dtype=left_crops.dtype)[:, None, None, None]

    c_l, s_l = draw(contrast), draw(brightness)
    if shared:
        c_r, s_r = c_l, s_l
        m_l = m_r = 0.5 * (left_crops.mean(dim=(1, 2, 3), keepdim=True) + right_crops.mean(dim=(1, 2, 3), keepdim=True))
    else:
        c_r, s_r = draw(contrast), draw(brightness)
        m_l = left_crops.mean(dim=(1, 2, 3), keepdim=True)
        m_r = right_crops.mean(dim=(1, 2, 3), keepdim=True)
    left = ((left_crops - m_l) * c_l + m_l) * s_l
    right = ((right_crops - m_r) * c_r + m_r) * s_r
    if value_range is not None:
        lo, hi = value_range
        left, right = left.clamp(lo, hi), right.clamp(lo, hi)
    return left, right
