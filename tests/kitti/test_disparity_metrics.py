"""Disparity and mask metrics on small arrays whose answers are worked out by hand."""
from __future__ import annotations

import math

import numpy as np
import pytest

from kitti.disparity_metrics import (
    DisparityAccumulator,
    disparity_errors,
    instance_bias,
    mask_iou,
    mean_mask_iou,
    own_detection_pixels,
)

# Three cars: 1 (gt 10 px), 2 (gt 80 px, one pixel without GT), 3 (no valid prediction at all).
INSTANCES = np.array([
    [0, 1, 1, 0, 2],
    [0, 1, 1, 0, 2],
    [0, 0, 0, 0, 2],
    [3, 3, 0, 0, 0],
])
GT = np.array([
    [10, 10, 10, 10, 80],
    [10, 10, 10, 10, 80],
    [10, 10, 10, 10, 0],
    [10, 10, 10, 10, 10],
], dtype=np.float32)
# Background and GT-less pixels carry large errors that must not count.
PRED = np.array([
    [50, 11, 10, 50, 84],  # car 1: errors 1, 0;        car 2: 4 = exactly 5 % of 80 (not D1)
    [50, 13, 0, 50, 85],   # car 1: error 3 (exactly 3 px, not D1), one invalid; car 2: 5 (D1)
    [50, 50, 50, 50, 99],  # car 2's pixel without GT
    [0, 0, 50, 50, 50],    # car 3: both invalid
], dtype=np.float32)
FB = 240.0


def test_one_frame_by_hand() -> None:
    out = disparity_errors(PRED, GT, INSTANCES, focal_baseline=FB)
    assert out["pixels"] == 8 and out["valid_pixels"] == 5
    assert out["density"] == 5 / 8
    assert out["pixel_epe"] == pytest.approx((1 + 0 + 3 + 4 + 5) / 5)
    assert out["object_epe"] == pytest.approx(((1 + 0 + 3) / 3 + (4 + 5) / 2) / 2)  # car 3 has no error
    assert out["instances"] == 3 and out["instances_unmatched"] == 1
    assert out["d1"] == pytest.approx(1 / 5)  # only the 5 px error on an 80 px disparity
    dz = [FB / 11 - 24, 0.0, FB / 13 - 24, FB / 84 - 3, FB / 85 - 3]
    assert out["depth_rmse"] == pytest.approx(math.sqrt(np.mean(np.square(dz))))


def test_valid_mask_and_missing_depth() -> None:
    keep = np.ones_like(PRED, bool)
    keep[1, 4] = False  # drop car 2's outlier
    out = disparity_errors(PRED, GT, INSTANCES, valid_pred=keep)
    assert out["valid_pixels"] == 4 and out["d1"] == 0.0
    assert out["object_epe"] == pytest.approx((4 / 3 + 4) / 2)
    assert math.isnan(out["depth_rmse"])  # no f*B given
    empty = disparity_errors(np.zeros_like(PRED), GT, INSTANCES, FB)
    assert empty["density"] == 0 and math.isnan(empty["pixel_epe"]) and math.isnan(empty["object_epe"])
    assert empty["instances_unmatched"] == 3
    with pytest.raises(ValueError, match="must be equal"):
        disparity_errors(PRED[:, :4], GT, INSTANCES)


def _random_frame(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    h, w = 12, 17
    inst = rng.integers(0, 4, size=(h, w))
    gt = rng.uniform(1, 90, size=(h, w)).astype(np.float32) * (rng.random((h, w)) > 0.1)
    pred = (gt + rng.normal(0, 3, size=(h, w))).astype(np.float32) * (rng.random((h, w)) > 0.2)
    return pred, gt, inst


def test_accumulator_pools_frames_like_their_concatenation() -> None:
    rng = np.random.default_rng(3)
    frames = [_random_frame(rng) for _ in range(3)]
    acc = DisparityAccumulator()
    for pred, gt, inst in frames:
        acc.add(pred, gt, inst, FB)
    # Side by side in one image, with ids made distinct: the instances of different frames differ.
    pred = np.concatenate([f[0] for f in frames], axis=1)
    gt = np.concatenate([f[1] for f in frames], axis=1)
    inst = np.concatenate([np.where(f[2] > 0, f[2] + 10 * k, 0) for k, f in enumerate(frames)], axis=1)
    whole = disparity_errors(pred, gt, inst, FB)
    pooled = acc.summary()
    assert pooled.keys() == whole.keys()
    for key, value in whole.items():
        assert pooled[key] == pytest.approx(value, rel=1e-12), key
    assert pooled["instances"] == 9
    # Pooling is not averaging the frames' own figures.
    per_frame = [disparity_errors(*f, FB)["pixel_epe"] for f in frames]
    assert pooled["pixel_epe"] != pytest.approx(np.mean(per_frame), rel=1e-9)


def test_mask_iou_by_overlap_and_by_id() -> None:
    gt = np.array([
        [1, 1, 1, 0, 0],
        [1, 1, 1, 0, 2],
        [0, 0, 0, 0, 2],
        [0, 0, 0, 0, 2],
    ])
    pred = np.array([
        [7, 7, 5, 0, 0],
        [7, 7, 5, 0, 9],
        [7, 7, 0, 0, 9],
        [0, 0, 0, 0, 0],
    ])
    ious = mask_iou(pred, gt)
    assert ious == {1: pytest.approx(4 / (6 + 6 - 4)), 2: pytest.approx(2 / 3)}  # 7 beats 5 (4 vs 2 pixels)
    assert mask_iou(pred, gt, match="id") == {1: 0.0, 2: 0.0}  # no predicted id 1 or 2
    same = np.where(pred == 7, 1, np.where(pred == 9, 2, np.where(pred == 5, 2, 0)))
    assert mask_iou(same, gt, match="id") == {1: pytest.approx(4 / 8), 2: pytest.approx(2 / (3 + 4 - 2))}
    tie = np.array([[4, 4, 3, 0, 0], [0, 0, 3, 0, 0]] + [[0] * 5] * 2)  # 2 pixels of car 1 each
    assert mask_iou(tie, gt) == {1: pytest.approx(2 / (6 + 2 - 2)), 2: 0.0}  # tie: the lower id, 3
    assert mask_iou(np.zeros_like(gt), np.zeros_like(gt)) == {}
    pooled = mean_mask_iou([ious, {1: 1.0}])
    assert pooled == {"instances": 3, "mean_iou": pytest.approx((0.5 + 2 / 3 + 1.0) / 3)}
    assert math.isnan(mean_mask_iou([])["mean_iou"])


def test_instance_bias_against_a_loop_over_instances() -> None:
    """Signed mean error, median GT disparity and pixel count per instance, against a per-id loop;
    invalid predictions, invalid GT and pixels outside valid_pred are left out."""
    rng = np.random.default_rng(4)
    gt = rng.uniform(5, 40, (30, 40))
    gt[rng.random(gt.shape) < 0.1] = 0
    inst = rng.integers(0, 5, gt.shape)
    pred = gt + rng.normal(0.3, 1.0, gt.shape)
    pred[rng.random(gt.shape) < 0.2] = 0
    keep = rng.random(gt.shape) < 0.8
    out = instance_bias(pred, gt, inst, keep)
    ids = []
    for i in range(1, 5):
        sel = (inst == i) & (gt > 0) & (pred > 0) & keep
        if not sel.any():
            continue
        ids.append(i)
        k = ids.index(i)
        assert out["bias"][k] == pytest.approx(np.mean(pred[sel] - gt[sel]))
        assert out["gt_median"][k] == pytest.approx(np.median(gt[sel]))
        assert out["pixels"][k] == sel.sum()
    np.testing.assert_array_equal(out["id"], ids)
    empty = instance_bias(np.zeros_like(gt), gt, inst)
    assert all(len(v) == 0 for v in empty.values())


def test_own_detection_pixels_against_a_loop_over_instances() -> None:
    """Each instance keeps the pixels of the detection sharing most pixels with it (ties: the lowest
    id), against a per-instance loop on random maps; instance 0 and detection 0 are nothing."""
    rng = np.random.default_rng(7)
    inst = rng.integers(0, 6, (40, 50))
    det = rng.integers(0, 5, (40, 50))
    det[:8] = np.where(inst[:8] == 5, 4, det[:8])  # instance 5's own detection: 4, by a margin
    own = own_detection_pixels(inst, det)
    expected = np.zeros(inst.shape, bool)
    for i in range(1, 6):
        counts = [((inst == i) & (det == d)).sum() for d in range(1, 5)]
        if max(counts):
            expected |= (inst == i) & (det == 1 + int(np.argmax(counts)))
    np.testing.assert_array_equal(own, expected)
    assert own[inst == 5].sum() == ((inst == 5) & (det == 4)).sum()
    # a tie between detections 2 and 3 goes to 2; no detection, no pixel
    tie_inst = np.array([[1, 1, 1, 1, 0]])
    tie_det = np.array([[3, 2, 2, 3, 2]])
    np.testing.assert_array_equal(own_detection_pixels(tie_inst, tie_det), [[False, True, True, False, False]])
    assert not own_detection_pixels(tie_inst, np.zeros_like(tie_det)).any()
    with pytest.raises(ValueError, match="differ in size"):
        own_detection_pixels(tie_inst, tie_det[:, :3])
