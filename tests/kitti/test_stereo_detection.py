"""kitti.stereo_detection: right-view GT, stereo misses and greedy matching, against brute force and
the official evaluation."""
from __future__ import annotations

import itertools

import numpy as np

from kitti import evaluation as kitti_eval
from kitti.box_iou import iou_2d
from kitti.formats import LabelRecord
from kitti.stereo_detection import greedy_matches, move_out_of_view, right_view_labels, stereo_misses


def _gt(bbox, kind="Car") -> LabelRecord:
    if kind == "DontCare":
        return LabelRecord("DontCare", -1.0, -1, -10.0, bbox, (-1.0, -1.0, -1.0), (-1000.0, -1000.0, -1000.0), -10.0,
                           None)
    return LabelRecord(kind, 0.0, 0, 0.0, bbox, (1.5, 1.6, 3.9), (0.0, 1.6, 10.0), 0.0, None)


def _det(bbox, score) -> LabelRecord:
    return LabelRecord("Car", -1.0, -1, -10.0, bbox, (-1.0, -1.0, -1.0), (-1000.0, -1000.0, -1000.0), -10.0, score)


def test_right_view_labels_swap_boxes_and_drop_unseen_cars() -> None:
    labels = [_gt((10.0, 10.0, 60.0, 50.0)), _gt((100.0, 10.0, 160.0, 50.0)), _gt((0.0, 0.0, 5.0, 5.0), "DontCare")]
    out = right_view_labels(labels, {1: (2.0, 10.0, 50.0, 50.0)})
    assert [r.type for r in out] == ["Car", "DontCare"]
    assert out[0].bbox == (2.0, 10.0, 50.0, 50.0) and out[0].dimensions == labels[0].dimensions


def test_stereo_misses_by_brute_force() -> None:
    rng = np.random.default_rng(0)
    gt_l = np.array([[10.0, 10, 60, 50], [100, 10, 160, 50], [200, 20, 260, 70]])
    gt_r = gt_l - [8, 0, 8, 0]
    gt_r[2] = np.nan  # no right box for the third car
    det_l = gt_l[[0, 0, 1, 2]] + rng.normal(0, 1.5, (4, 4))
    det_r = np.stack([gt_r[0] + 1, gt_r[0] + [20, 0, 20, 0], gt_r[1] - 1, gt_l[2]])
    got = stereo_misses(gt_l, gt_r, det_l, det_r, 0.7)
    for d in range(4):
        g = int(np.argmax([iou_2d(det_l[d][None], gt_l[k][None])[0, 0] for k in range(3)]))
        left_ok = iou_2d(det_l[d][None], gt_l[g][None])[0, 0] >= 0.7
        right_ok = np.all(np.isfinite(gt_r[g])) and iou_2d(det_r[d][None], gt_r[g][None])[0, 0] >= 0.7
        assert got[d] == (left_ok and not right_ok), d
    assert got.tolist() == [False, True, False, True]


def test_stereo_ap_drops_by_the_moved_detections() -> None:
    """40 frames of two cars, every car detected exactly: AP 100; the second detection of each frame
    moved out of view (scored below the first): half the cars found, at precision 1 until recall
    0.5 and below 0.5 after, so R40 is about half."""
    gt, dets, moved = {}, {}, {}
    for k in range(40):
        frame = f"{k:06d}"
        gt[frame] = [_gt((10.0, 10.0, 60.0, 60.0)), _gt((100.0, 10.0, 150.0, 60.0))]
        dets[frame] = [_det((10.0, 10.0, 60.0, 60.0), 0.9 - k / 1000), _det((100.0, 10.0, 150.0, 60.0), 0.5 - k / 1000)]
        moved[frame] = move_out_of_view(dets[frame], np.array([False, True]))
    one = moved["000000"]
    assert one[0] == dets["000000"][0] and one[1].bbox[0] > 1e4 and one[1].score == dets["000000"][1].score
    assert one[1].bbox[3] - one[1].bbox[1] == 50.0  # height kept: still a valid detection, a false positive
    full = kitti_eval.evaluate(gt, dets, ["Car"])["Car"]["0.7"]["R40"]["2d"]
    half = kitti_eval.evaluate(gt, moved, ["Car"])["Car"]["0.7"]["R40"]["2d"]
    assert full[0] == 100.0 and 48.0 <= half[0] <= 52.0, half


def test_greedy_matches_by_brute_force() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        corner = rng.uniform(0, 80, (4, 2))
        gt = np.hstack([corner, corner + rng.uniform(5, 30, (4, 2))])
        det = gt[rng.integers(0, 4, 5)] + rng.normal(0, 3, (5, 4))
        scores = rng.uniform(size=5)
        got = greedy_matches(gt, det, scores, 0.5)
        iou = iou_2d(det, gt)
        taken: set[int] = set()
        for d in np.argsort(-scores):
            free = [g for g in range(4) if g not in taken]
            best = max(free, key=lambda g: iou[d, g]) if free else None
            want = best if best is not None and iou[d, best] >= 0.5 else -1
            assert got[d] == want
            if want >= 0:
                taken.add(want)
    assert list(itertools.chain(greedy_matches(np.zeros((0, 4)), np.ones((2, 4)), np.ones(2), 0.5))) == [-1, -1]
