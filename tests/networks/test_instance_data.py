"""RoI samples from pseudo-GT arrays, against closed forms on hand-made frames."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from networks.instance_data import (
    box_problem,
    build_roi_set,
    frame_rois,
    instance_rois,
    jitter_roi_boxes,
    normalise,
    offsets_from_disparity,
    pad_to_multiple,
    random_crop_origin,
    unclip_right_boxes,
)

H, W = 60, 120


def _row(line: int, left: list[float], right: list[float], pixels: int = 100) -> dict:
    keys_l = ("roi_left_x1", "roi_left_y1", "roi_left_x2", "roi_left_y2")
    keys_r = ("roi_right_x1", "roi_right_y1", "roi_right_x2", "roi_right_y2")
    return {"image_id": "000000", "line": line, "pixels": pixels, **dict(zip(keys_l, left)), **dict(zip(keys_r, right))}


def _frame(disparity: float, box: tuple[int, int, int, int], line: int = 1):
    """An object of constant disparity on the pixels [y1..y2] x [x1..x2] (inclusive)."""
    x1, y1, x2, y2 = box
    disp = np.zeros((H, W), np.float32)
    inst = np.zeros((H, W), np.uint16)
    disp[y1:y2 + 1, x1:x2 + 1] = disparity
    inst[y1:y2 + 1, x1:x2 + 1] = line
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    return disp, inst, left, left.copy()


def test_constant_disparity_object_gives_the_closed_form_target() -> None:
    d = 20.0
    disp, inst, left, right = _frame(d, (40, 10, 79, 49))
    # Boxes in pixel-centre coordinates: the left one on the object, the right one 20 px to the left.
    row = _row(1, [40.0, 10.0, 79.0, 49.0], [24.0, 10.0, 59.0, 49.0], pixels=int((inst > 0).sum()))
    samples, rows = build_roi_set(left, right, disp, inst, [row], 32, (-16, 16))
    assert [r["status"] for r in rows] == ["ok"] and len(samples) == 1
    offset, width = 40.0 - 24.0, max(39.0, 35.0)
    assert rows[0]["offset"] == offset and rows[0]["roi_width"] == width
    expected = (d - offset) * 32 / width
    v = samples.valid[0]
    assert v.sum() > 0.9 * 32 * 32 and torch.allclose(samples.target[0][v], torch.tensor(expected), atol=1e-5)
    assert samples.scale[0] == pytest.approx(width / 32)
    assert samples.left.dtype == torch.uint8 and samples.left.shape == (1, 3, 32, 32)


def test_out_of_range_pixels_are_dropped_and_mostly_out_of_range_instances_rejected() -> None:
    disp, inst, left, right = _frame(40.0, (40, 10, 79, 49))
    row = _row(1, [40.0, 10.0, 79.0, 49.0], [40.0, 10.0, 79.0, 49.0], pixels=int((inst > 0).sum()))
    # Offset 0 and D' = 40 * 32 / 40 = 32: outside [-16, 16).
    samples, rows = build_roi_set(left, right, disp, inst, [row], 32, (-16, 16))
    assert len(samples) == 0 and rows[0]["status"] == "out_of_range" and rows[0]["out_of_range"] == 1.0
    assert "outside the disparity range [-16, 16)" in rows[0]["reason"]


def test_bad_rows_are_rejected_with_reasons() -> None:
    good = [40.0, 10.0, 79.0, 49.0]
    rows = [
        _row(1, good, good, pixels=0),
        _row(2, [float("nan"), 10.0, 79.0, 49.0], good),
        _row(3, [40.0, 10.0, 40.0, 49.0], good),
        _row(4, [200.0, 10.0, 260.0, 49.0], good),
        _row(6, good, good),
    ]
    usable, rejected = instance_rois(rows, H, W)
    assert [r["line"] for r in usable] == [6]
    assert len(rejected) == 4
    got = {r["line"]: r for r in rejected}
    assert got[1]["status"] == "empty_mask"
    assert got[2]["status"] == "bad_box" and "non-finite" in got[2]["reason"]
    assert got[3]["status"] == "bad_box" and "zero or negative width" in got[3]["reason"]
    assert got[4]["status"] == "bad_box" and "outside" in got[4]["reason"]
    assert box_problem([1.0, 1.0, 5.0, 5.0], [1.0, 1.0, 5.0, 5.0], H, W) == ""


def test_a_truncated_cars_right_box_is_not_clipped() -> None:
    # The in-view part of a car at the left border: its right view starts 20 px left of the image.
    rows = [_row(1, [0.0, 10.0, 59.0, 49.0], [-20.0, 10.0, 39.0, 49.0])]
    usable, _ = instance_rois(rows, H, W)
    rois = frame_rois(usable, H, W)
    assert rois.left_boxes[0].tolist() == [0.5, 10.5, 59.5, 49.5]  # edge coordinates
    assert rois.right_boxes[0].tolist() == [-19.5, 10.5, 39.5, 49.5]
    assert rois.offset.tolist() == [20.0] and rois.width.tolist() == [59.0]


def test_normalise_pad_and_crop_helpers() -> None:
    x = torch.full((2, 3, 5, 7), 255, dtype=torch.uint8)
    n = normalise(x)
    assert n.dtype == torch.float32 and torch.allclose(n[:, 0], torch.tensor((1 - 0.36) / 0.28))
    padded, size = pad_to_multiple(torch.ones(1, 3, 375, 1242), 16)
    assert size == (375, 1242) and padded.shape[-2:] == (384, 1248)
    assert padded[..., 375:, :].abs().sum() == 0 and padded[..., :375, :1242].min() == 1
    g = torch.Generator().manual_seed(0)
    corners = {random_crop_origin(10, 12, (4, 5), g) for _ in range(400)}
    assert corners == {(t, l) for t in range(7) for l in range(8)}  # every window, none outside
    with pytest.raises(ValueError, match="larger than"):
        random_crop_origin(10, 12, (11, 5), g)


def test_jittered_pairs_move_each_edge_by_the_stated_share_and_keep_the_rows_shared() -> None:
    """Over many draws: each moved edge's std is share x the box's size, the pair's offset
    x1_l - x1_r moves with std share x sqrt(w_l^2 + w_r^2), the right box keeps the left box's
    rows, and the input rows are left as they were."""
    share, n = 0.03, 20000
    row = _row(1, [40.0, 10.0, 79.0, 49.0], [24.0, 11.0, 59.0, 50.0])
    rows = [dict(row, line=k) for k in range(n)]
    moved = jitter_roi_boxes(rows, share, np.random.default_rng(0))
    assert rows[0] == dict(row, line=0)
    get = lambda key: np.array([m[key] for m in moved])  # noqa: E731
    w_l, h_l, w_r = 39.0, 39.0, 35.0
    for key, base, size in (("roi_left_x1", 40.0, w_l), ("roi_left_y2", 49.0, h_l), ("roi_right_x2", 59.0, w_r)):
        assert abs(get(key).mean() - base) < 4 * share * size / np.sqrt(n)
        assert get(key).std() == pytest.approx(share * size, rel=0.03)
    np.testing.assert_array_equal(get("roi_right_y1"), get("roi_left_y1"))
    np.testing.assert_array_equal(get("roi_right_y2"), get("roi_left_y2"))
    offset_move = (get("roi_left_x1") - get("roi_right_x1")) - 16.0
    assert offset_move.std() == pytest.approx(share * np.hypot(w_l, w_r), rel=0.03)
    assert jitter_roi_boxes(rows[:3], 0.0, np.random.default_rng(0))[1] == dict(rows[1], roi_right_y1=10.0,
                                                                                 roi_right_y2=49.0)


def test_a_jitter_never_leaves_a_box_under_two_pixels() -> None:
    row = _row(1, [40.0, 10.0, 41.0, 11.0], [30.0, 10.0, 31.0, 11.0])
    moved = jitter_roi_boxes([row] * 500, 0.45, np.random.default_rng(1))
    for m in moved:
        assert m["roi_left_x2"] - m["roi_left_x1"] >= 2.0 - 1e-9 and m["roi_left_y2"] - m["roi_left_y1"] >= 2.0 - 1e-9
        assert m["roi_right_x2"] - m["roi_right_x1"] >= 2.0 - 1e-9
        assert not box_problem([m[k] for k in ("roi_left_x1", "roi_left_y1", "roi_left_x2", "roi_left_y2")],
                               [m[k] for k in ("roi_right_x1", "roi_right_y1", "roi_right_x2", "roi_right_y2")],
                               H, W)


def test_a_right_box_clipped_at_the_left_border_is_rebuilt_from_its_right_edge() -> None:
    """A car of constant disparity 20 on the left image's columns 0..39 sits on -20..19 in the right
    image: a detector clips that right box to 0..19, the pair's offset becomes 0 and the crop's
    target 20 x 32 / 40 = 16 leaves the range [-16, 16). Rebuilt, the right box is -20..19 and the
    target is 0 on every mask pixel; a pair away from the border is left as it was."""
    disp, inst, left, right = _frame(20.0, (0, 10, 39, 49))
    pixels = int((inst > 0).sum())
    clipped = _row(1, [0.0, 10.0, 39.0, 49.0], [0.0, 10.0, 19.0, 49.0], pixels=pixels)
    samples, rows = build_roi_set(left, right, disp, inst, [clipped], 32, (-16, 16))
    assert rows[0]["status"] == "out_of_range"
    mended = unclip_right_boxes([clipped])[0]
    assert mended["roi_right_x1"] == -20.0 and mended["roi_right_x2"] == 19.0
    samples, rows = build_roi_set(left, right, disp, inst, [mended], 32, (-16, 16))
    assert rows[0]["status"] == "ok" and rows[0]["offset"] == 20.0
    v = samples.valid[0]
    assert v.sum() > 0.9 * 32 * 32 and torch.allclose(samples.target[0][v], torch.tensor(0.0), atol=1e-5)
    inside = _row(2, [40.0, 10.0, 79.0, 49.0], [24.0, 10.0, 59.0, 49.0])
    assert unclip_right_boxes([inside]) == [inside]


def test_offset_prior_moves_only_far_off_pairs_to_the_maps_median() -> None:
    """Against a per-row computation: the median of the map's valid values on the row's mask, and
    the rule (far off, enough pixels); moved right boxes keep their width."""
    rng = np.random.default_rng(3)
    masks = np.zeros((H, W), np.uint16)
    masks[10:30, 10:50] = 1  # 800 px
    masks[10:30, 60:100] = 2
    masks[40:45, 60:62] = 3  # 10 px: too few for the prior
    sgbm = rng.normal(20.0, 1.0, (H, W)).astype(np.float32)
    sgbm[12, 12:30] = 0.0  # invalid values are no vote
    sgbm[13, 12:20] = np.nan
    rows = [_row(1, [10.0, 10.0, 49.0, 29.0], [-25.0, 10.0, 14.0, 29.0]),  # offset 35 px, 15 from the map
            _row(2, [60.0, 10.0, 99.0, 29.0], [39.5, 10.0, 79.0, 29.0]),  # 20.5: within 0.04 x 40 px
            _row(3, [60.0, 40.0, 61.0, 44.0], [0.0, 40.0, 1.0, 44.0])]
    out, moved = offsets_from_disparity(rows, masks, sgbm, switch=0.04, min_pixels=20)
    values = sgbm[masks == 1]
    target = float(np.median(values[np.isfinite(values) & (values > 0)]))
    assert moved == 1
    assert out[0]["roi_left_x1"] - out[0]["roi_right_x1"] == pytest.approx(target, abs=1e-9)
    assert out[0]["roi_right_x2"] - out[0]["roi_right_x1"] == pytest.approx(39.0)
    assert out[1] == rows[1] and out[2] == rows[2]
    # a switch wider than every error moves nothing; a map with no values moves nothing
    assert offsets_from_disparity(rows, masks, sgbm, switch=1.0, min_pixels=20) == (rows, 0)
    assert offsets_from_disparity(rows, masks, np.zeros_like(sgbm), 0.0, 1) == (rows, 0)


def test_a_pair_beyond_the_crop_range_comes_back_into_it() -> None:
    """An object of constant disparity 20 px, its detected pair off by 30 px (beyond the crop's
    +-16): out of range as detected; after the prior, the target is 0 on the object (closed form)."""
    disp, inst, left, right = _frame(20.0, (40, 10, 79, 49))
    far = _row(1, [40.0, 10.0, 79.0, 49.0], [-6.0, 10.0, 33.0, 49.0], pixels=int((inst > 0).sum()))
    assert build_roi_set(left, right, disp, inst, [far], 32, (-16, 16))[1][0]["status"] == "out_of_range"
    (mended,), moved = offsets_from_disparity([far], inst, disp, switch=0.04, min_pixels=20)
    assert moved == 1
    samples, rows = build_roi_set(left, right, disp, inst, [mended], 32, (-16, 16))
    assert rows[0]["status"] == "ok" and rows[0]["offset"] == pytest.approx(20.0)
    v = samples.valid[0]
    assert v.sum() > 0.9 * 32 * 32 and torch.allclose(samples.target[0][v], torch.tensor(0.0), atol=1e-5)
