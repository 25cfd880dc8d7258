"""Stereo RoI crop-and-align (networks.roi_align): geometry, targets, round trip, bad inputs."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from kitti.geometry import Boxes2D, Calibration
from networks.roi_align import (
    StereoRoIs,
    crop_pair,
    crop_targets,
    edge_boxes,
    make_rois,
    photometric_jitter,
    to_full_frame,
    to_points,
)


def _rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


# ---- RoI geometry --------------------------------------------------------------------------------


def test_make_rois_width_offset_rows_and_clipping() -> None:
    rois = make_rois(
        [[10.0, 5.0, 30.0, 25.0], [-5.0, 8.0, 20.0, 30.0]],
        [[4.0, 6.0, 28.0, 24.0], [-12.0, 9.0, 10.0, 45.0]],
        [1, 0],
        (40, 60),
    )
    assert isinstance(rois, StereoRoIs) and len(rois) == 2
    # instance 0: w_l = 20, w_r = 24 -> w = 24; rows = union [5, 25]; left crop widened on its right.
    assert rois.width[0].item() == 24.0
    assert rois.offset[0].item() == 6.0
    assert rois.crop_boxes_left[0].tolist() == [10.0, 5.0, 34.0, 25.0]
    assert rois.crop_boxes_right[0].tolist() == [4.0, 5.0, 28.0, 25.0]
    # instance 1: clipped to the image first: left (0, 8, 20, 30), right (0, 9, 10, 40).
    assert rois.left_boxes[1].tolist() == [0.0, 8.0, 20.0, 30.0]
    assert rois.right_boxes[1].tolist() == [0.0, 9.0, 10.0, 40.0]
    assert rois.width[1].item() == 20.0 and rois.offset[1].item() == 0.0
    assert rois.crop_boxes_right[1].tolist() == [0.0, 8.0, 20.0, 40.0]
    assert rois.height.tolist() == [20.0, 32.0]
    assert rois.batch_index.tolist() == [1, 0] and rois.image_size == (40, 60)
    assert rois.roi_align_boxes("right")[0].tolist() == [1.0, 4.0, 5.0, 28.0, 25.0]


def test_edge_boxes_converts_pixel_centre_boxes() -> None:
    kitti = Boxes2D([[100.0, 50.0, 199.0, 80.0]])  # first and last pixel: 100 px wide
    assert edge_boxes(kitti).tolist() == [[100.0, 50.0, 200.0, 81.0]]
    assert edge_boxes(kitti, inclusive=False).tolist() == [[100.5, 50.5, 199.5, 80.5]]


def test_crop_grid_matches_roi_align_geometry() -> None:
    """A ramp image through roi_align gives each crop pixel's centre; the nearest sampling of the
    targets must pick the pixel containing that same point (never more than half a pixel away)."""
    h_img, w_img = 40, 70
    cols = torch.arange(w_img, dtype=torch.float64).expand(h_img, w_img)
    rows = torch.arange(h_img, dtype=torch.float64)[:, None].expand(h_img, w_img)
    image = torch.stack([cols, rows, cols]).unsqueeze(0)
    rois = make_rois([[10.3, 4.6, 41.1, 30.2]], [[3.0, 5.0, 30.0, 29.0]], [0], (h_img, w_img))
    size = (11, 17)
    left, right = crop_pair(image, image, rois, size)
    w, h = 41.1 - 10.3, 30.2 - 4.6
    j = torch.arange(17, dtype=torch.float64)
    i = torch.arange(11, dtype=torch.float64)
    # roi_align (aligned=True): value at edge coordinate x is x - 0.5 on a column ramp.
    torch.testing.assert_close(left[0, 0], (10.3 + (j + 0.5) * w / 17 - 0.5).expand(11, 17), atol=1e-9, rtol=0)
    torch.testing.assert_close(left[0, 1], (4.6 + (i + 0.5) * h / 11 - 0.5)[:, None].expand(11, 17), atol=1e-9, rtol=0)
    torch.testing.assert_close(right[0, 0], (3.0 + (j + 0.5) * w / 17 - 0.5).expand(11, 17), atol=1e-9, rtol=0)
    # nearest targets: D_f = column + 50 and D_f = row + 50 recover the sampled pixel index.
    scale = w / 17
    for chan, ramp in ((0, cols), (1, rows)):
        target, valid = crop_targets((ramp + 50.0)[None], None, rois, size)
        assert bool(valid.all())
        index = target[0] * scale + rois.offset[0] - 50.0
        assert torch.allclose(index, torch.round(index), atol=1e-9)  # an integer pixel index
        assert float((index - left[0, chan]).abs().max()) <= 0.5 + 1e-9


# ---- stereo crops --------------------------------------------------------------------------------


def _stereo_scene(d: int, d_bg: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Left/right (3, 60, 120) with a textured rectangle at columns [40, 80), rows [15, 45) of the
    left view at disparity d, on a background at another disparity d_bg."""
    rng = _rng(seed)
    h, w = 60, 120
    bg = rng.random((3, h, w + d_bg))
    obj = rng.random((3, 30, 40))
    left = bg[:, :, :w].copy()
    right = bg[:, :, d_bg:d_bg + w].copy()  # right(x) = bg(x + d_bg)
    left[:, 15:45, 40:80] = obj
    right[:, 15:45, 40 - d:80 - d] = obj  # right(x) = left(x + d) on the object
    return torch.from_numpy(left).float(), torch.from_numpy(right).float()


def test_crops_match_on_the_object_after_alignment() -> None:
    d = 9
    left, right = _stereo_scene(d, d_bg=3)
    other_l, other_r = _stereo_scene(4, d_bg=1, seed=5)
    left_b = torch.stack([other_l, left])  # the instance lives in image 1 of the batch
    right_b = torch.stack([other_r, right])
    # right box wider than the left one (on its right): w = 44, rows = union [14, 46].
    rois = make_rois([[40.0, 15.0, 80.0, 45.0]], [[40.0 - d, 14.0, 75.0, 46.0]], [1], (60, 120))
    assert rois.width.item() == 44.0 and rois.offset.item() == d
    size = (24, 30)
    lc, rc = crop_pair(left_b, right_b, rois, size)
    assert lc.shape == rc.shape == (1, 3, 24, 30)
    # Interior: crop pixels whose bilinear support lies wholly on the object (rows 15..44 are
    # crop-relative 1..31 at 4/3 px per crop row; columns 0..39 at 44/30 px per crop column).
    inner = (slice(None), slice(3, 21), slice(2, 26))
    err = (lc[0][inner] - rc[0][inner]).abs().max().item()
    assert err < 1e-4, err
    assert (lc[0][inner] - lc[0][inner].mean()).abs().mean() > 0.1  # the interior is textured
    # Without removing the offset (right crop at the left box's position) they do not match,
    # nor do they when the wrong image of the batch is cropped.
    wrong = make_rois([[40.0, 15.0, 80.0, 45.0]], [[40.0, 14.0, 84.0, 46.0]], [1], (60, 120))
    _, rc_wrong = crop_pair(left_b, right_b, wrong, size)
    assert (lc[0][inner] - rc_wrong[0][inner]).abs().mean() > 0.1
    wrong_image = make_rois([[40.0, 15.0, 80.0, 45.0]], [[40.0 - d, 14.0, 75.0, 46.0]], [0], (60, 120))
    lc0, rc0 = crop_pair(left_b, right_b, wrong_image, size)
    assert (lc0[0][inner] - rc[0][inner]).abs().mean() > 0.1


def test_crops_match_at_subpixel_disparity() -> None:
    h, w, d = 50, 100, 5.3
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")

    def f(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.stack([np.sin(0.3 * x + 0.2 * y), np.cos(0.25 * x) * np.sin(0.15 * y), np.sin(0.2 * (x - y))])

    left = torch.from_numpy(f(u, v))[None]
    right = torch.from_numpy(f(u + d, v))[None]  # right(x) = left(x + d)
    box = np.array([[30.0, 10.0, 70.0, 40.0]])
    size = (16, 20)
    good = make_rois(box, box - [d, 0.0, d, 0.0], [0], (h, w))
    lc, rc = crop_pair(left, right, good, size)
    err = (lc - rc)[..., 1:-1, 1:-1].abs().max().item()
    near = make_rois(box, box - [5.0, 0.0, 5.0, 0.0], [0], (h, w))  # offset off by 0.3 px
    _, rc_near = crop_pair(left, right, near, size)
    err_near = (lc - rc_near)[..., 1:-1, 1:-1].abs().max().item()
    assert err < 0.02, err
    assert err_near > 2 * err and err_near > 0.04, (err, err_near)


# ---- targets and the way back --------------------------------------------------------------------


def _instance_scene(h_img: int = 48, w_img: int = 80) -> tuple[torch.Tensor, torch.Tensor]:
    """Full-frame disparity (a slanted plane on an ellipse, 3 elsewhere, a few holes) and its mask."""
    v, u = torch.meshgrid(torch.arange(h_img, dtype=torch.float64), torch.arange(w_img, dtype=torch.float64), indexing="ij")
    mask = ((u - 36.0) / 15.0) ** 2 + ((v - 22.0) / 11.0) ** 2 <= 1.0
    disp = torch.where(mask, 10.0 + 0.1 * u + 0.05 * v, torch.full_like(u, 3.0))
    disp[20, 30:34] = 0.0  # no measurement, inside the mask
    disp[25, 40] = float("nan")
    return disp, mask


def test_targets_constant_disparity_on_mask() -> None:
    h_img, w_img = 48, 80
    disp = torch.zeros(h_img, w_img, dtype=torch.float64)
    mask = torch.zeros(h_img, w_img, dtype=torch.bool)
    mask[12:30, 24:40] = True
    disp[mask] = 20.0
    disp[~mask] = 7.0  # valid disparity, but not this instance's
    disp[14, 24:40] = 0.0  # a row without measurement
    rois = make_rois([[20.0, 10.0, 52.0, 34.0]], [[12.0, 10.0, 44.0, 34.0]], [0], (h_img, w_img))
    target, valid = crop_targets(disp[None], mask[None], rois, size=(12, 16))
    # w = 32 -> W = 16: crop column j samples image column 21 + 2j, crop row i samples row 11 + 2i.
    expected = torch.zeros(12, 16, dtype=torch.bool)
    expected[1:10, 2:10] = True  # rows 13..29 (odd) and columns 25..39 (odd) lie in the mask
    assert torch.equal(valid[0], expected)  # row 14 (D_f = 0) is never sampled
    assert torch.all(target[0][valid[0]] == (20.0 - 8.0) * 16 / 32)
    assert torch.all(target[0][~valid[0]] == 0.0)
    # the excluded row is excluded: sample it with H = h (crop row i -> image row 10 + i)
    target_h, valid_h = crop_targets(disp[None], mask[None], rois, size=(24, 16))
    assert not bool(valid_h[0, 4].any()) and bool(valid_h[0, 3].any())  # image row 14 vs 13
    assert target.dtype == torch.float64 and valid.dtype == torch.bool


def test_targets_per_image_masks_and_batches() -> None:
    disp, mask = _instance_scene()
    disp2 = torch.stack([disp * 0.5 + 1.0, disp])
    masks2 = torch.stack([~mask, mask])
    rois = make_rois(
        [[20.0, 10.0, 52.0, 34.0], [10.0, 5.0, 40.0, 40.0], [20.0, 10.0, 52.0, 34.0]],
        [[12.0, 10.0, 44.0, 34.0], [6.0, 5.0, 30.0, 40.0], [12.0, 10.0, 44.0, 34.0]],
        [1, 0, 1],
        (48, 80),
    )
    per_image = crop_targets(disp2, masks2, rois, (10, 14), masks_per="image")
    per_instance = crop_targets(disp2, masks2[rois.batch_index], rois, (10, 14))
    assert torch.equal(per_image[0], per_instance[0]) and torch.equal(per_image[1], per_instance[1])
    only0 = crop_targets(disp2[:1], masks2[:1], make_rois([[10.0, 5.0, 40.0, 40.0]], [[6.0, 5.0, 30.0, 40.0]], [0], (48, 80)), (10, 14))
    assert torch.equal(per_image[0][1], only0[0][0]) and torch.equal(per_image[1][1], only0[1][0])
    assert not torch.equal(per_image[1][0], per_image[1][1])
    with pytest.raises(ValueError, match="needs 3 masks"):
        crop_targets(disp2, masks2, rois, (10, 14))
    with pytest.raises(ValueError, match="instance 0"):
        crop_targets(disp2[:1], masks2[:1], rois, (10, 14), masks_per="image")


@pytest.mark.parametrize("size", [(24, 32), (48, 64)])
def test_round_trip_is_exact_when_the_maps_are_one_to_one(size: tuple[int, int]) -> None:
    disp, mask = _instance_scene()
    rois = make_rois([[20.0, 10.0, 52.0, 34.0]], [[12.0, 10.0, 44.0, 34.0]], [0], (48, 80))
    target, valid = crop_targets(disp[None], mask[None], rois, size)
    if size == (24, 32):  # W == w: crop pixel (i, j) is image pixel (10 + i, 20 + j)
        src = disp[10:34, 20:52]
        src_ok = mask[10:34, 20:52] & (src > 0)
        assert torch.equal(valid[0], src_ok)
        torch.testing.assert_close(target[0][src_ok], src[src_ok] - 8.0, atol=1e-12, rtol=0)
    for mode in ("nearest", "bilinear"):
        full, ok = to_full_frame(target, rois, valid, mode=mode)
        assert full.shape == (1, 48, 80) and ok.shape == (1, 48, 80)
        expect_ok = torch.zeros(48, 80, dtype=torch.bool)
        expect_ok[10:34, 20:52] = (mask & (disp > 0))[10:34, 20:52]
        assert torch.equal(ok[0], expect_ok), mode
        torch.testing.assert_close(full[0][ok[0]], disp[ok[0]], atol=1e-9, rtol=0)
        assert torch.all(full[0][~ok[0]] == 0.0)


def test_round_trip_within_interpolation_error_and_never_across_the_mask_edge() -> None:
    disp, mask = _instance_scene()
    disp = torch.where(mask, disp, torch.full_like(disp, 80.0))  # far from the object's values
    rois = make_rois([[18.25, 8.5, 55.25, 36.5]], [[11.0, 9.0, 44.0, 36.0]], [0], (48, 80))
    assert rois.width.item() == 37.0
    target, valid = crop_targets(disp[None], mask[None], rois, (20, 28))
    region = torch.zeros(48, 80, dtype=torch.bool)
    region[9:36, 19:55] = True  # pixels whose centres are inside the crop
    wanted = region & mask & (disp > 0) & torch.isfinite(disp)
    v, u = torch.meshgrid(torch.arange(48, dtype=torch.float64), torch.arange(80, dtype=torch.float64), indexing="ij")
    plane = 10.0 + 0.1 * u + 0.05 * v  # the object's disparity, also just outside its mask
    near_mask = torch.nn.functional.max_pool2d(mask[None, None].double(), 5, 1, 2)[0, 0] > 0
    for mode in ("nearest", "bilinear"):
        full, ok = to_full_frame(target, rois, valid, mode=mode)
        # the crop mask is coarser than the image: the way back may gain or lose edge pixels only
        assert not bool((ok[0] & ~near_mask).any())
        assert ok[0][wanted].float().mean() > 0.9
        # plane gradient (0.1, 0.05) per pixel; positions are off by at most about one source pixel,
        # and a value blended with the background (80) would be off by tens
        err = (full[0][ok[0]] - plane[ok[0]]).abs().max().item()
        assert err < 0.25, (mode, err)


def test_to_points_back_projects_full_frame_disparity() -> None:
    disp, mask = _instance_scene()
    rois = make_rois([[20.0, 10.0, 52.0, 34.0]], [[12.0, 10.0, 44.0, 34.0]], [0], (48, 80))
    target, valid = crop_targets(disp[None], mask[None], rois, (24, 32))
    full, ok = to_full_frame(target, rois, valid)
    calib = Calibration.from_stereo(fu=700.0, cu=40.0, cv=24.0, baseline=0.5)
    (pts,) = to_points(full, ok, calib)
    rows, cols = np.nonzero(ok[0].numpy())
    assert pts.shape == (len(rows), 3)
    np.testing.assert_allclose(pts[:, 2], 700.0 * 0.5 / disp.numpy()[rows, cols], rtol=1e-12)
    uv, _ = calib.rect_to_img(pts)
    np.testing.assert_allclose(uv, np.stack([cols, rows], axis=1), atol=1e-9)
    # the right camera sees each point shifted by the disparity
    uv_r, _ = calib.rect_to_img(pts, camera=3)
    np.testing.assert_allclose(uv[:, 0] - uv_r[:, 0], disp.numpy()[rows, cols], atol=1e-9)


def test_crop_widened_past_the_image_border() -> None:
    disp = torch.full((1, 30, 60), 30.0, dtype=torch.float64)
    rois = make_rois([[40.0, 5.0, 58.0, 25.0]], [[20.0, 5.0, 44.0, 25.0]], [0], (30, 60))
    assert rois.crop_boxes_left[0].tolist() == [40.0, 5.0, 64.0, 25.0]
    target, valid = crop_targets(disp, None, rois, (20, 24))
    assert bool(valid[0, :, :20].all()) and not bool(valid[0, :, 20:].any())
    assert torch.all(target[0, :, :20] == 10.0)
    images = torch.rand(1, 3, 30, 60)
    lc, rc = crop_pair(images, images, rois, (20, 24))
    assert torch.isfinite(lc).all() and torch.isfinite(rc).all()


def test_unclipped_rois_keep_a_truncated_objects_offset() -> None:
    """An object cut by the left border at constant disparity 12: clipped boxes make the offset 0
    and the instance disparity 12 * W / w; unclipped ones keep b_l - b_r = 12 and a zero instance
    disparity, and the crop's in-image part maps back exactly."""
    h_img, w_img = 20, 40
    disp = torch.zeros((1, h_img, w_img), dtype=torch.float64)
    disp[0, 4:16, 0:10] = 12.0  # visible in the left view: columns 0..9 of an object spanning -6..10
    left, right = [[-6.0, 4.0, 10.0, 16.0]], [[-18.0, 4.0, -2.0, 16.0]]
    with pytest.raises(ValueError, match="wholly outside"):
        make_rois(left, right, [0], (h_img, w_img), clip=False)  # the right box: all beyond the border
    right = [[-14.0, 4.0, 2.0, 16.0]]  # a wider object: its right view ends 2 px into the image
    left = [[-2.0, 4.0, 14.0, 16.0]]
    disp[0, 4:16, 0:14] = 12.0
    clipped = make_rois(left, right, [0], (h_img, w_img))
    assert clipped.offset.tolist() == [0.0]
    rois = make_rois(left, right, [0], (h_img, w_img), clip=False)
    assert rois.offset.tolist() == [12.0] and rois.width.tolist() == [16.0]
    target, valid = crop_targets(disp, None, rois, (12, 16))
    # Crop columns 0..1 lie left of the image (invalid); the rest carry D' = (12 - 12) * 16 / 16 = 0.
    assert not bool(valid[0, :, :2].any()) and bool(valid[0, :, 2:].all())
    assert torch.all(target[0][valid[0]] == 0.0)
    full, ok = to_full_frame(target, rois, valid)
    assert torch.equal(ok[0], disp[0] > 0) and torch.all(full[0][ok[0]] == 12.0)
    # An image linear along the rows: roi_align's symmetric samples average back to pixel values.
    images = torch.arange(w_img, dtype=torch.float64).expand(1, 3, h_img, w_img).contiguous()
    lc, _ = crop_pair(images, images, rois, (12, 16))
    assert torch.all(lc[0, :, :, 0] == 0)  # wholly left of the image: zeros
    assert torch.allclose(lc[0, :, :, 3:], images[0, :, 4:16, 1:14])


# ---- bad inputs and empty sets -------------------------------------------------------------------

GOOD = [0.0, 0.0, 10.0, 10.0]


@pytest.mark.parametrize(
    "left, right, batch, match",
    [
        ([GOOD, [5.0, 5.0, 5.0, 9.0]], [GOOD, GOOD], [0, 0], "left box of instance 1 has zero"),
        ([GOOD, GOOD, GOOD], [GOOD, GOOD, [5.0, 6.0, 9.0, 6.0]], [0, 0, 0], "right box of instance 2 has zero"),
        ([GOOD, [8.0, 5.0, 3.0, 9.0]], [GOOD, GOOD], [0, 0], "instance 1 has zero or negative"),
        ([GOOD, [100.0, 5.0, 120.0, 9.0]], [GOOD, GOOD], [0, 0], "left box of instance 1 lies wholly outside"),
        ([GOOD, GOOD], [GOOD, [-20.0, 5.0, 0.0, 9.0]], [0, 0], "right box of instance 1 lies wholly outside"),
        ([GOOD, [5.0, 40.0, 9.0, 50.0]], [GOOD, GOOD], [0, 0], "instance 1 lies wholly outside"),
        ([GOOD, [float("nan"), 5.0, 9.0, 9.0]], [GOOD, GOOD], [0, 0], "left box of instance 1 has non-finite"),
        ([GOOD, GOOD], [GOOD, [1.0, 5.0, float("inf"), 9.0]], [0, 0], "right box of instance 1 has non-finite"),
        ([GOOD, GOOD, GOOD], [GOOD, GOOD], [0, 0, 0], "instance 2 has no right box"),
        ([GOOD], [GOOD, GOOD], [0, 0], "instance 1 has no left box"),
        ([GOOD, GOOD], [GOOD, GOOD], [0, -1], "batch_index of instance 1 is negative"),
        ([GOOD, GOOD], [GOOD, GOOD], [0.0, 0.5], "batch_index of instance 1 is not an integer"),
        ([GOOD, GOOD], [GOOD, GOOD], [0], r"batch_index must have shape \(2,\)"),
    ],
)
def test_bad_inputs_name_the_instance(left, right, batch, match) -> None:
    with pytest.raises(ValueError, match=match):
        make_rois(left, right, batch, (30, 60))


def test_bad_inputs_to_the_crops() -> None:
    rois = make_rois([GOOD, GOOD], [GOOD, GOOD], [0, 1], (30, 60))
    images = torch.rand(1, 3, 30, 60)
    with pytest.raises(ValueError, match="instance 1"):
        crop_pair(images, images, rois, (8, 8))
    with pytest.raises(ValueError, match="same shape"):
        crop_pair(torch.rand(2, 3, 30, 60), torch.rand(2, 3, 30, 61), rois, (8, 8))
    with pytest.raises(ValueError, match="RoIs were made for"):
        crop_pair(torch.rand(2, 3, 31, 60), torch.rand(2, 3, 31, 60), rois, (8, 8))
    with pytest.raises(ValueError, match="2 RoIs"):
        to_full_frame(torch.zeros(3, 8, 8), rois)
    with pytest.raises(ValueError, match="image_size"):
        make_rois([GOOD], [GOOD], None, (0, 60))


def test_empty_set_of_rois_gives_empty_tensors() -> None:
    rois = make_rois(np.zeros((0, 4)), [], [], (30, 60))
    assert len(rois) == 0 and rois.width.shape == (0,)
    images = torch.rand(2, 3, 30, 60)
    lc, rc = crop_pair(images, images, rois, (8, 12))
    assert lc.shape == rc.shape == (0, 3, 8, 12)
    target, valid = crop_targets(torch.rand(2, 30, 60), torch.ones(0, 30, 60, dtype=torch.bool), rois, (8, 12))
    assert target.shape == valid.shape == (0, 8, 12)
    full, ok = to_full_frame(target, rois, valid)
    assert full.shape == ok.shape == (0, 30, 60)
    assert to_points(full, ok, Calibration.from_stereo(700.0, 30.0, 15.0, 0.5)) == []
    lj, rj = photometric_jitter(lc, rc, torch.Generator().manual_seed(0))
    assert lj.shape == (0, 3, 8, 12)


# ---- photometric augmentation --------------------------------------------------------------------


def test_photometric_jitter() -> None:
    torch.manual_seed(0)
    left = torch.rand(4, 3, 8, 10, dtype=torch.float64)
    right = torch.rand(4, 3, 8, 10, dtype=torch.float64)
    a = photometric_jitter(left, left.clone(), torch.Generator().manual_seed(3), 0.3, 0.3, shared=True)
    assert torch.equal(a[0], a[1])  # the same map on both views
    assert (a[0] - left).abs().max() > 0.01
    b = photometric_jitter(left, right, torch.Generator().manual_seed(3), 0.3, 0.3)
    c = photometric_jitter(left, right, torch.Generator().manual_seed(3), 0.3, 0.3)
    assert torch.equal(b[0], c[0]) and torch.equal(b[1], c[1])
    d = photometric_jitter(left, right, torch.Generator().manual_seed(4), 0.3, 0.3)
    assert not torch.equal(b[0], d[0])
    # a pointwise affine map per instance (no geometric change), and the same one on both views
    for n in range(4):
        x = torch.cat([left[n].flatten(), right[n].flatten()])
        y = torch.cat([b[0][n].flatten(), b[1][n].flatten()])
        A = torch.stack([x, torch.ones_like(x)], dim=1)
        coef = torch.linalg.lstsq(A, y[:, None]).solution
        torch.testing.assert_close(A @ coef, y[:, None], atol=1e-10, rtol=0)
    ind = photometric_jitter(left, left.clone(), torch.Generator().manual_seed(3), 0.3, 0.3, shared=False)
    assert not torch.equal(ind[0], ind[1])
    torch.testing.assert_close(ind[0], a[0], atol=1e-12, rtol=0)  # the left view's draws come first
    same = photometric_jitter(left, right, None, 0.0, 0.0)
    torch.testing.assert_close(same[0], left, atol=1e-12, rtol=0)
    torch.testing.assert_close(same[1], right, atol=1e-12, rtol=0)
    clamped = photometric_jitter(left * 2, right * 2, torch.Generator().manual_seed(1), 0.5, 0.5, value_range=(0.0, 1.0))
    assert clamped[0].max() <= 1.0 and clamped[0].min() >= 0.0
    with pytest.raises(ValueError, match="brightness"):
        photometric_jitter(left, right, None, 1.5, 0.1)
    with pytest.raises(ValueError, match="same shape"):
        photometric_jitter(left, right[:2], None)
