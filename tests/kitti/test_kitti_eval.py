"""The KITTI object evaluation: hand-computed cases, a loop-based reference on random data, the CLI."""
from __future__ import annotations

import dataclasses
import json
import math
import random
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from disprcnn.cli import main
from kitti import evaluation as ke
from kitti.box_iou import iou_3d, iou_bev
from kitti.formats import LabelRecord, format_label_line, read_image, write_label, write_split

# ---- helpers ------------------------------------------------------------------------------------


def obj(typ: str = "Car", *, box=(100.0, 100.0, 200.0, 160.0), trunc=0.0, occ=0, alpha=0.0, score=None,
        dims=(1.5, 1.6, 3.9), loc=(0.0, 1.6, 20.0), ry=0.0) -> LabelRecord:
    return LabelRecord(typ, trunc, occ, alpha, tuple(map(float, box)), dims, loc, ry, score)


def dontcare(box) -> LabelRecord:
    return LabelRecord("DontCare", -1, -1, -10, tuple(map(float, box)), (-1, -1, -1), (-1000, -1000, -1000), -10)


def fid(i: int) -> str:
    return f"{i:06d}"


def perfect_frames(n: int = 41, **kw) -> tuple[dict, dict]:
    """n frames, one GT each and its exact copy as a detection, scores all different."""
    gt = {fid(i): [obj(**kw)] for i in range(n)}
    det_kw = {k: v for k, v in kw.items() if k not in ("trunc", "occ")}
    pred = {fid(i): [obj(score=0.5 + i / 1000.0, **det_kw)] for i in range(n)}
    return gt, pred


def ap_of(res: dict, cls="Car", setting="0.7", definition="R40", metric="2d") -> list[float]:
    return res[cls][setting][definition][metric]


# ---- hand-computed cases ------------------------------------------------------------------------


def test_one_gt_one_perfect_detection_gives_the_devkits_single_threshold_values() -> None:
    # With one GT the devkit finds one recall threshold, so only precision[0] is 1: R11 = 1/11
    # and R40 (which skips sample 0) = 0. That is the devkit's arithmetic, not a matching failure.
    gt, pred = perfect_frames(1)
    res = ke.evaluate(gt, pred)
    assert list(res) == ["Car"]  # Pedestrian and Cyclist have no GT: left out
    for setting in ("0.7", "0.5"):
        for metric in ("2d", "bev", "3d", "aos"):
            assert ap_of(res, setting=setting, definition="R11", metric=metric) == pytest.approx([100 / 11] * 3)
            assert ap_of(res, setting=setting, definition="R40", metric=metric) == [0.0, 0.0, 0.0]


def test_enough_perfect_detections_give_100_everywhere() -> None:
    gt, pred = perfect_frames(41)
    res = ke.evaluate(gt, pred)
    for setting in ("0.7", "0.5"):
        for definition in ("R11", "R40"):
            assert set(res["Car"][setting][definition]) == {"2d", "bev", "3d", "aos"}
            for metric, ap in res["Car"][setting][definition].items():
                assert ap == pytest.approx([100.0] * 3, abs=1e-12), (setting, definition, metric)
    gt, pred = perfect_frames(41, typ="Pedestrian", box=(100, 100, 130, 170), dims=(1.7, 0.6, 0.8))
    res = ke.evaluate(gt, pred)
    assert list(res) == ["Pedestrian"] and list(res["Pedestrian"]) == ["0.5", "0.25"]
    assert ap_of(res, "Pedestrian", "0.25", "R11", "3d") == pytest.approx([100.0] * 3)


def test_all_false_positives_give_zero() -> None:
    gt, _ = perfect_frames(41)
    pred = {fid(i): [obj(box=(400, 100, 500, 160), loc=(8.0, 1.6, 20.0), score=0.9)] for i in range(41)}
    res = ke.evaluate(gt, pred)
    for definition in ("R11", "R40"):
        for metric in ("2d", "bev", "3d", "aos"):
            assert ap_of(res, definition=definition, metric=metric) == [0.0, 0.0, 0.0]


def _one_fp_ap(definition: str = "R40") -> float:
    # 41 TPs and one FP scoring above all of them: precision (k+1)/(k+2) at the k-th TP, which
    # rises with k, so the running max from the right sets every sample to the last, 41/42.
    return 41 / 42 * 100


def test_a_false_positive_hand_computed_and_dontcare_removes_it() -> None:
    gt, pred = perfect_frames(41)
    fp = obj(box=(400, 100, 500, 160), loc=(8.0, 1.6, 20.0), score=0.99)
    pred[fid(0)] = pred[fid(0)] + [fp]
    res = ke.evaluate_with_curves(gt, pred)
    raw = [(k + 1) / (k + 2) for k in range(41)]
    curve = res.curves[("Car", "0.7", "R40", "2d")]
    assert curve.recall[0] == pytest.approx([(k + 1) / 41 for k in range(41)])
    assert curve.precision[0] == pytest.approx([max(raw[k:]) for k in range(41)])
    for definition in ("R11", "R40"):
        assert ap_of(res.ap, definition=definition) == pytest.approx([_one_fp_ap()] * 3, abs=1e-9)
    # the same detection inside a DontCare region (its whole box covered) is not a FP in 2D; in BEV
    # and 3D the devkit measures it against the DontCare's box (location -1000, size -1): still a FP
    gt[fid(0)] = gt[fid(0)] + [dontcare((390, 90, 520, 170))]
    res = ke.evaluate(gt, pred)
    for definition in ("R11", "R40"):
        assert ap_of(res, definition=definition, metric="2d") == pytest.approx([100.0] * 3)
        for metric in ("bev", "3d"):
            assert ap_of(res, definition=definition, metric=metric) == pytest.approx([_one_fp_ap(definition)] * 3, abs=1e-9)
    # a DontCare region covering less than half the detection (min overlap 0.5 for Car 0.5) does not
    gt[fid(0)][-1] = dontcare((400, 100, 440, 160))
    assert ap_of(ke.evaluate(gt, pred), setting="0.5") == pytest.approx([_one_fp_ap("R40")] * 3)


def _valid_gt(gt: dict, cls: str = "Car") -> list[int]:
    flat = ke._flatten(gt, {}, list(gt))
    return [ke._clean_data(flat, cls, k)[2] for k in range(3)]


def test_truncation_levels_follow_the_strict_devkit_comparison() -> None:
    # truncation > max excludes: 0.15 is still easy, 0.3 still moderate, 0.31 only hard, 0.51 none
    for trunc, expected in ((0.15, [1, 1, 1]), (0.16, [0, 1, 1]), (0.3, [0, 1, 1]), (0.31, [0, 0, 1]),
                            (0.5, [0, 0, 1]), (0.51, [0, 0, 0])):
        assert _valid_gt({fid(0): [obj(trunc=trunc)]}) == expected, trunc
    # and at the AP level: a 0.31-truncated car is hard only; easy and moderate have no valid GT
    gt, pred = perfect_frames(41, trunc=0.31)
    assert ap_of(ke.evaluate(gt, pred)) == pytest.approx([0.0, 0.0, 100.0])
    gt, pred = perfect_frames(41, trunc=0.3)
    assert ap_of(ke.evaluate(gt, pred)) == pytest.approx([0.0, 100.0, 100.0])


def test_occlusion_and_height_limits() -> None:
    assert [_valid_gt({fid(0): [obj(occ=o)]}) for o in range(4)] == [[1, 1, 1], [0, 1, 1], [0, 0, 1], [0, 0, 0]]
    # height y2 - y1 <= min is excluded: exactly 40 px is not easy, exactly 25 px is nothing
    assert _valid_gt({fid(0): [obj(box=(0, 100, 50, 140))]}) == [0, 1, 1]
    assert _valid_gt({fid(0): [obj(box=(0, 100, 50, 140.01))]}) == [1, 1, 1]
    assert _valid_gt({fid(0): [obj(box=(0, 100, 50, 125))]}) == [0, 0, 0]
    gt, pred = perfect_frames(41, box=(100, 100, 160, 140))
    assert ap_of(ke.evaluate(gt, pred)) == pytest.approx([0.0, 100.0, 100.0])


def _ignored_det(height: float) -> list[int]:
    flat = ke._flatten({fid(0): []}, {fid(0): [obj(box=(0, 100, 50, 100 + height), score=0.5)]}, [fid(0)])
    return [int(ke._clean_data(flat, "Car", k)[1][0]) for k in range(3)]


def test_detection_height_is_truncated_to_an_integer() -> None:
    assert _ignored_det(24.9) == [1, 1, 1]  # int(24.9) = 24 < 25
    assert _ignored_det(25.0) == [1, 0, 0]
    assert _ignored_det(25.9) == [1, 0, 0]
    assert _ignored_det(39.99) == [1, 0, 0]  # int(39.99) = 39 < 40
    assert _ignored_det(40.0) == [0, 0, 0]
    # a lone 24.9 px detection is ignored (no FP) for moderate; a 25 px one is a FP
    gt, pred = perfect_frames(41, box=(100, 100, 200, 130))  # 30 px: moderate and hard
    small = obj(box=(400, 100, 450, 124.9), loc=(8, 1.6, 20), score=0.99)
    pred[fid(0)] = pred[fid(0)] + [small]
    assert ap_of(ke.evaluate(gt, pred))[1:] == pytest.approx([100.0, 100.0])
    pred[fid(0)][-1] = obj(box=(400, 100, 450, 125.0), loc=(8, 1.6, 20), score=0.99)
    assert ap_of(ke.evaluate(gt, pred))[1:] == pytest.approx([_one_fp_ap("R40")] * 2)


def test_a_too_small_detection_on_a_valid_gt_is_neither_tp_nor_fn() -> None:
    # moderate GT (30 px) matched only by a 24.9 px detection: the GT is "assigned", so the other
    # 41 GT give precision 1, but it still counts in the recall denominator (42 valid GT)
    gt, pred = perfect_frames(41, box=(100, 100, 200, 130))
    gt[fid(41)] = [obj(box=(100, 100, 200, 130))]
    pred[fid(41)] = [obj(box=(100, 100, 200, 124.9), score=0.99)]
    curves = ke.evaluate_with_curves(gt, pred).curves[("Car", "0.5", "R40", "2d")]
    n_thr = len(curves.thresholds[1])
    assert 20 < n_thr < 41 and np.all(curves.precision[1][:n_thr] == 1.0)
    assert curves.recall[1][-1] == pytest.approx(41 / 41)  # devkit recall: tp / (tp + fn), fn = 0


def test_equal_scores() -> None:
    # 41 TPs and 41 FPs, all scored 0.5: every threshold sees all of them, precision 0.5
    gt = {fid(i): [obj()] for i in range(41)}
    pred = {fid(i): [obj(score=0.5), obj(box=(400, 100, 500, 160), loc=(8, 1.6, 20), score=0.5)] for i in range(41)}
    res = ke.evaluate_with_curves(gt, pred)
    for definition in ("R11", "R40"):
        assert ap_of(res.ap, definition=definition) == pytest.approx([50.0] * 3)
    assert np.all(res.curves[("Car", "0.7", "R40", "2d")].thresholds[0] == 0.5)


def test_neighbouring_class_is_ignored() -> None:
    gt, pred = perfect_frames(41)
    van = dict(box=(400, 100, 500, 160), loc=(8.0, 1.6, 20.0))
    gt[fid(0)] = gt[fid(0)] + [obj("Van", **van)]
    pred[fid(0)] = pred[fid(0)] + [obj("Car", score=0.99, **van)]
    res = ke.evaluate(gt, pred)  # the Car detection on the Van: neither TP nor FP; the Van no FN
    for metric in ("2d", "bev", "3d"):
        assert ap_of(res, metric=metric) == pytest.approx([100.0] * 3)
    gt[fid(0)][-1] = obj("Truck", **van)  # a Truck is no neighbour: the detection is a FP
    assert ap_of(ke.evaluate(gt, pred)) == pytest.approx([_one_fp_ap("R40")] * 3)
    # a Van detection is not a Car detection: a Car GT found only by a Van detection is missed
    gt, pred = perfect_frames(41)
    pred[fid(0)] = [obj("Van", score=0.7)]
    curve = ke.evaluate_with_curves(gt, pred).curves[("Car", "0.7", "R40", "2d")]
    assert curve.recall[0][-1] == pytest.approx(40 / 41)
    # Person_sitting is Pedestrian's neighbour: not a FN for Pedestrian
    gt, pred = perfect_frames(41, typ="Pedestrian", box=(100, 100, 130, 170), dims=(1.7, 0.6, 0.8))
    gt[fid(0)] = gt[fid(0)] + [obj("Person_sitting", box=(300, 100, 330, 170), loc=(5, 1.6, 20))]
    assert ap_of(ke.evaluate(gt, pred), "Pedestrian", "0.5") == pytest.approx([100.0] * 3)


def test_aos_with_a_90_degree_error_is_half() -> None:
    gt, pred = perfect_frames(41)
    pred = {k: [obj(score=d[0].score, alpha=math.pi / 2)] for k, d in pred.items()}
    res = ke.evaluate(gt, pred)
    for definition in ("R11", "R40"):
        assert ap_of(res, definition=definition, metric="2d") == pytest.approx([100.0] * 3)
        assert ap_of(res, definition=definition, metric="aos") == pytest.approx([50.0] * 3, abs=1e-9)


def test_an_alpha_of_minus_10_anywhere_disables_aos() -> None:
    gt, pred = perfect_frames(41)
    pred[fid(3)] = pred[fid(3)] + [obj("Pedestrian", box=(600, 100, 630, 170), alpha=-10, score=0.1)]
    res = ke.evaluate_with_curves(gt, pred)
    assert not res.compute_aos
    assert list(res.ap["Car"]["0.7"]["R40"]) == ["2d", "bev", "3d"]
    assert not any(key[3] == "aos" for key in res.curves)


def test_metric_left_out_when_no_detection_of_the_class_carries_it() -> None:
    gt, pred = perfect_frames(41)
    pred = {k: [obj(score=d[0].score, loc=(-1000, -1000, -1000))] for k, d in pred.items()}
    assert list(ke.evaluate(gt, pred)["Car"]["0.7"]["R11"]) == ["2d", "aos"]
    # a class with GT but no detections at all is reported with zeros
    res = ke.evaluate(gt, {})
    assert ap_of(res, metric="3d") == [0.0, 0.0, 0.0]


def test_library_errors() -> None:
    gt, pred = perfect_frames(2)
    with pytest.raises(ValueError, match="unknown class 'Van'"):
        ke.evaluate(gt, pred, classes=("Van",))
    with pytest.raises(ValueError, match="1 prediction frames have no ground truth: 000009"):
        ke.evaluate(gt, {fid(9): []})
    with pytest.raises(ValueError, match="prediction 0 of frame 000000 has no score"):
        ke.evaluate(gt, {fid(0): [obj()]})


# ---- the reference: the devkit's definitions written out with loops ----------------------------


def _pair_iou(a, b, criterion=-1):
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    if iw <= 0 or ih <= 0:
        return 0.0
    inter = iw * ih
    area_a = (a[2] - a[0]) * (a[3] - a[1])
    area_b = (b[2] - b[0]) * (b[3] - b[1])
    return inter / {-1: area_a + area_b - inter, 0: area_a, 1: area_b}[criterion]


def _as7(r: LabelRecord) -> np.ndarray:
    return np.array([[*r.location, *r.dimensions, r.rotation_y]])


def _ref_overlap(metric, det, gt):
    if metric == "2d":
        return _pair_iou(det.bbox, gt.bbox)
    fn = iou_bev if metric == "bev" else iou_3d
    return float(fn(_as7(det), _as7(gt))[0, 0])


def _ref_clean(cls, diff, gts, dets):
    neighbour = {"Car": "Van", "Pedestrian": "Person_sitting"}.get(cls)
    i_gt, n_gt = [], 0
    for g in gts:
        vc = 1 if g.type == cls else (0 if g.type == neighbour else -1)
        small = (g.bbox[3] - g.bbox[1]) <= ke.MIN_HEIGHT[diff]
        ign = g.occluded > ke.MAX_OCCLUSION[diff] or g.truncated > ke.MAX_TRUNCATION[diff] or small
        if vc == 1 and not ign:
            i_gt.append(0)
            n_gt += 1
        elif vc == 0 or (vc == 1 and ign):
            i_gt.append(1)
        else:
            i_gt.append(-1)
    dcs = [g for g in gts if g.type == "DontCare"]
    i_det = []
    for d in dets:
        h = int(abs(d.bbox[1] - d.bbox[3]))
        i_det.append(1 if h < ke.MIN_HEIGHT[diff] else (0 if d.type == cls else -1))
    return i_gt, dcs, i_det, n_gt


def _ref_stats(gts, dets, dcs, i_gt, i_det, ov, min_ov, compute_fp, thresh, aos, metric="2d"):
    NO = -10000000.0
    tp = fp = fn = 0
    scores, deltas = [], []
    taken = [False] * len(dets)
    low = [compute_fp and d.score < thresh for d in dets]
    for i in range(len(gts)):
        if i_gt[i] == -1:
            continue
        best, best_val, best_ov, on_ignored = -1, NO, 0.0, False
        for j, d in enumerate(dets):
            if i_det[j] == -1 or taken[j] or low[j]:
                continue
            o = ov[i][j]
            if o <= min_ov:
                continue
            if not compute_fp:
                if d.score > best_val:
                    best, best_val = j, d.score
            elif i_det[j] == 0 and (o > best_ov or on_ignored):
                best, best_val, best_ov, on_ignored = j, 1.0, o, False
            elif i_det[j] == 1 and best_val == NO:
                best, best_val, on_ignored = j, 1.0, True
        if best_val == NO:
            fn += i_gt[i] == 0
            continue
        taken[best] = True
        if i_gt[i] == 1 or i_det[best] == 1:
            continue
        tp += 1
        scores.append(dets[best].score)
        deltas.append(gts[i].alpha - dets[best].alpha)
    sim = 0.0
    if compute_fp:
        unassigned = [j for j in range(len(dets)) if not taken[j] and i_det[j] == 0 and not low[j]]
        fp = len(unassigned)
        # The devkit's DontCare test uses the metric's overlap; a DontCare line's 3D box sits at
        # -1000 with size -1, so only 2D ever discounts a detection.
        for dc in (dcs if metric == "2d" else []):
            for j in range(len(dets)):
                if taken[j] or i_det[j] != 0 or low[j]:
                    continue
                if _pair_iou(dets[j].bbox, dc.bbox, 0) > min_ov:
                    taken[j] = True
                    fp -= 1
        if aos:
            sim = sum((1.0 + math.cos(x)) / 2.0 for x in deltas)
    return tp, fp, fn, sim, scores


def _ref_thresholds(scores, n_gt, n_sample):
    scores = sorted(scores, reverse=True)
    out, current = [], 0.0
    for i, s in enumerate(scores):
        last = i == len(scores) - 1
        left = (i + 1) / n_gt
        right = left if last else (i + 2) / n_gt
        if not last and (right - current) < (current - left):
            continue
        out.append(s)
        current += 1.0 / (n_sample - 1.0)
    return out


def _ref_class(frames, cls, diff, metric, min_ov, n_sample, aos):
    cleaned, all_scores, n_gt = [], [], 0
    for gts, dets, ovs in frames:
        i_gt, dcs, i_det, n = _ref_clean(cls, diff, gts, dets)
        n_gt += n
        cleaned.append((i_gt, dcs, i_det))
        all_scores += _ref_stats(gts, dets, dcs, i_gt, i_det, ovs[metric], min_ov, False, 0.0, False, metric)[4]
    thresholds = _ref_thresholds(all_scores, n_gt, n_sample)
    prec, sims = [0.0] * n_sample, [0.0] * n_sample
    for t, thr in enumerate(thresholds):
        TP = FP = 0
        SIM = 0.0
        for (gts, dets, ovs), (i_gt, dcs, i_det) in zip(frames, cleaned):
            tp, fp, _, sim, _ = _ref_stats(gts, dets, dcs, i_gt, i_det, ovs[metric], min_ov, True, thr, aos, metric)
            TP, FP, SIM = TP + tp, FP + fp, SIM + sim
        prec[t] = TP / (TP + FP) if TP + FP else 0.0
        sims[t] = SIM / (TP + FP) if TP + FP else 0.0
    for t in range(len(thresholds)):  # filter from the left, reading the unfiltered tail
        prec[t] = max(prec[t:])
        sims[t] = max(sims[t:])
    return prec, sims


def _ref_ap(prec, definition):
    # Both definitions read one 41-sample curve: R11 at recall 0, 0.1, ..., 1 (every fourth sample).
    return 100.0 * (sum(prec[0::4]) / 11.0 if definition == "R11" else sum(prec[1:]) / 40.0)


def reference_evaluate(gt_frames, pred_frames, classes=ke.CLASSES):
    frames = []
    for k in gt_frames:
        gts, dets = gt_frames[k], pred_frames.get(k, [])
        ovs = {m: [[_ref_overlap(m, d, g) if g.type != "DontCare" else 0.0 for d in dets] for g in gts]
               for m in ke.METRICS}
        frames.append((gts, dets, ovs))
    all_dets = [d for _, dets, _ in frames for d in dets]
    aos = all(d.alpha != -10 for d in all_dets)
    out = {}
    for cls in classes:
        if not any(g.type == cls for gts, _, _ in frames for g in gts):
            continue
        mine = [d for d in all_dets if d.type == cls]
        metrics = [m for m, ok in (("2d", any(d.bbox[0] >= 0 for d in mine)),
                                   ("bev", any(d.location[0] != -1000 for d in mine)),
                                   ("3d", any(d.location[1] != -1000 for d in mine))) if ok or not mine]
        out[cls] = {}
        for setting, mins in ke.OVERLAP_SETTINGS[cls].items():
            out[cls][setting] = {}
            for definition, n_sample in (("R11", 41), ("R40", 41)):
                res = {}
                for metric in metrics:
                    with_aos = aos and metric == "2d"
                    runs = [_ref_class(frames, cls, diff, metric, mins[metric], n_sample, with_aos) for diff in range(3)]
                    res[metric] = [_ref_ap(p, definition) for p, _ in runs]
                    if with_aos:
                        res["aos"] = [_ref_ap(s, definition) for _, s in runs]
                out[cls][setting][definition] = res
    return out


def random_frames(seed: int, n_frames: int, n_gt=(0, 7), n_fp=(0, 4), no_alpha=False, good=False):
    """Random KITTI-like GT and detections with many boundary cases: heights at 25 / 40 px,
    truncations at the limits, neighbour classes, DontCare regions, tied scores, small boxes.
    ``good``: nearly every object is found, tightly, by the right class (high recall and AP)."""
    rng = random.Random(seed)
    types = ["Car"] * 5 + ["Van", "Truck", "Pedestrian", "Pedestrian", "Person_sitting", "Cyclist", "DontCare"]
    dims = {"Car": (1.5, 1.6, 3.9), "Van": (2.2, 1.9, 5.0), "Truck": (3.0, 2.5, 10.0), "Pedestrian": (1.7, 0.6, 0.8),
            "Person_sitting": (1.2, 0.6, 0.8), "Cyclist": (1.7, 0.6, 1.8)}
    gt_frames, pred_frames = {}, {}
    for f in range(n_frames):
        gts, dets = [], []
        for _ in range(rng.randint(*n_gt)):
            t = rng.choice(types)
            x1 = rng.uniform(0, 1100)
            h = rng.choice([rng.uniform(15, 150)] * 4 + [rng.uniform(40, 150)] * 4 + [25.0, 40.0, 24.9, 39.9, 40.1])
            w = h * rng.uniform(0.4, 2.0)
            box = (x1, 150.0, x1 + w, 150.0 + h)
            if t == "DontCare":
                gts.append(dontcare(box))
                continue
            d = tuple(v * rng.uniform(0.9, 1.1) for v in dims[t])
            loc = (rng.uniform(-15, 15), rng.uniform(1.0, 2.0), rng.uniform(5, 60))
            ry = rng.uniform(-math.pi, math.pi)
            trunc = rng.choice([0.0] * 6 + [0.1, 0.15, 0.2, 0.3, 0.31, 0.5, 0.6])
            occ = rng.choice([0, 0, 0, 0, 1, 1, 2, 3])
            g = LabelRecord(t, trunc, occ, rng.uniform(-math.pi, math.pi), box, d, loc, ry)
            gts.append(g)
            for _ in range(rng.choice([1, 1, 1, 2] if good else [0, 1, 1, 1, 2])):  # detections near it
                jit = rng.choice([0.003, 0.01, 0.02, 0.05] if good else [0.01, 0.02, 0.04, 0.1, 0.25])
                b = [v + rng.gauss(0, jit * h) for v in box]
                b = (min(b[0], b[2]), min(b[1], b[3]), max(b[0], b[2]), max(b[1], b[3]))
                dt = t if rng.random() < (0.97 if good else 0.8) else rng.choice(["Car", "Pedestrian", "Cyclist", "Van"])
                score = rng.choice([round(rng.random(), 1), rng.random()])
                alpha = -10.0 if no_alpha and rng.random() < 0.1 else g.alpha + rng.gauss(0, 0.5)
                dloc = tuple(v + rng.gauss(0, jit) for v in loc)
                dd = tuple(abs(v + rng.gauss(0, jit * 0.5)) for v in d)
                dets.append(LabelRecord(dt, -1, -1, alpha, b, dd, dloc, ry + rng.gauss(0, 0.2), score))
        for _ in range(rng.randint(*n_fp)):  # detections of nothing
            x1, h = rng.uniform(0, 1100), rng.uniform(20, 100)
            b = (x1, 150.0, x1 + h * rng.uniform(0.4, 2.0), 150.0 + h)
            dt = rng.choice(["Car", "Car", "Pedestrian", "Cyclist"])
            loc = (rng.uniform(-15, 15), 1.6, rng.uniform(5, 60))
            dets.append(LabelRecord(dt, -1, -1, rng.uniform(-3, 3), b, dims[dt], loc, 0.0, rng.random()))
        rng.shuffle(dets)
        gt_frames[fid(f)] = gts
        if dets or rng.random() < 0.5:
            pred_frames[fid(f)] = dets
    return gt_frames, pred_frames


def _compare(a: dict, b: dict) -> None:
    assert json.dumps(a, sort_keys=True).count("[") == json.dumps(b, sort_keys=True).count("[")
    assert a.keys() == b.keys()
    for cls in a:
        assert a[cls].keys() == b[cls].keys()
        for s in a[cls]:
            for d in a[cls][s]:
                assert a[cls][s][d].keys() == b[cls][s][d].keys(), (cls, s, d)
                for m in a[cls][s][d]:
                    assert a[cls][s][d][m] == pytest.approx(b[cls][s][d][m], abs=1e-9, rel=0), (cls, s, d, m)


@pytest.mark.parametrize("seed, good", [(0, False), (1, False), (2, False), (3, True)])
def test_random_data_matches_the_loop_reference(seed: int, good: bool) -> None:
    gt, pred = random_frames(seed, 60, no_alpha=seed == 2, good=good)
    ours = ke.evaluate(gt, pred)
    ref = reference_evaluate(gt, pred)
    _compare(ours, ref)
    flat = [x for c in ours.values() for s in c.values() for d in s.values() for v in d.values() for x in v]
    assert any(0 < x < 100 for x in flat)  # not a trivial all-0 / all-100 case


def test_random_many_objects_per_class_matches_the_reference() -> None:
    # enough GT per class for all 41 thresholds, one class only to keep the reference quick
    gt, pred = random_frames(7, 150, n_gt=(2, 8), n_fp=(0, 2), good=True)
    ours = ke.evaluate(gt, pred, classes=("Car",))
    _compare(ours, reference_evaluate(gt, pred, classes=("Car",)))


# ---- CLI ----------------------------------------------------------------------------------------


def invoke(*args: str):
    return CliRunner().invoke(main, list(args))


def _folders(tmp_path: Path, n: int = 41) -> tuple[Path, Path]:
    gt_dir, pred_dir = tmp_path / "label_2", tmp_path / "pred"
    gt, pred = perfect_frames(n)
    for k in gt:
        write_label(gt_dir / f"{k}.txt", gt[k])
        write_label(pred_dir / f"{k}.txt", pred[k], precision=4)
    return gt_dir, pred_dir


def test_cli_evaluates_and_writes_json_and_plots(tmp_path: Path) -> None:
    gt_dir, pred_dir = _folders(tmp_path)
    (pred_dir / f"{fid(5)}.txt").unlink()  # missing prediction file: no detections in that frame
    out, plots = tmp_path / "ap.json", tmp_path / "plots"
    res = invoke("evaluate-kitti", "--gt", str(gt_dir), "--pred", str(pred_dir), "--out", str(out),
                 "--plots", str(plots))
    assert res.exit_code == 0, res.output
    assert "Car" in res.output and "R40 easy" in res.output and "41 frames" in res.output
    ap = json.loads(out.read_text())
    assert list(ap) == ["Car"] and list(ap["Car"]) == ["0.7", "0.5"]
    assert list(ap["Car"]["0.7"]["R40"]) == ["2d", "bev", "3d", "aos"]
    assert 90 < ap["Car"]["0.7"]["R40"]["2d"][0] < 100  # 40 of 41 found
    img = read_image(plots / "Car_0.7_2d_R40.png")
    assert img.shape == (460, 640, 3) and img.std() > 0
    assert len(list(plots.glob("*.png"))) == 2 * 2 * 4
    curves = json.loads((plots / "curves.json").read_text())
    assert len(curves["Car"]["0.7"]["R40"]["2d"]["precision"][0]) == 41


def test_cli_split_and_extra_prediction_files(tmp_path: Path) -> None:
    gt_dir, pred_dir = _folders(tmp_path)
    split = tmp_path / "val.txt"
    write_split(split, [fid(i) for i in range(30)])
    res = invoke("evaluate-kitti", "--gt", str(gt_dir), "--pred", str(pred_dir), "--split", str(split),
                 "--classes", "car")
    assert res.exit_code == 0, res.output
    assert "warning: 11 prediction files are for ids not in the split val.txt and were not evaluated: " \
           "000030.txt, 000031.txt" in res.output
    assert "30 frames" in res.output
    # no split: prediction files without a GT file are reported the same way
    write_label(pred_dir / "000099.txt", [obj(score=0.3)])
    res = invoke("evaluate-kitti", "--gt", str(gt_dir), "--pred", str(pred_dir))
    assert res.exit_code == 0 and "warning: 1 prediction files are for ids not in the ground-truth folder" in res.output
    # a split id without ground truth is an error
    write_split(split, [fid(0), fid(77)])
    res = invoke("evaluate-kitti", "--gt", str(gt_dir), "--pred", str(pred_dir), "--split", str(split))
    assert res.exit_code == 2 and "000077.txt: missing: no ground truth for split id 000077" in res.output


@pytest.mark.parametrize("line, message", [
    ("Car -1 -1 0.1 100 100 200 160 1.5 1.6 3.9 0 1.6 20 0", ":1: field 'score': missing"),
    ("Car -1 -1 0.1 100 100 200 160 1.5 1.6 3.9 0 1.6 20 0 0.9 7", ":1: field '<extra>': line has 17 fields"),
    ("Car -1 -1 0.1 100 100 200 160 1.5 1.6", ":1: field 'dimensions.l': missing"),
    ("Car -1 -1 0.1 100 nan 200 160 1.5 1.6 3.9 0 1.6 20 0 0.9", ":1: field 'bbox.y1': expected a finite number"),
    ("Car -1 -1 0.1 100 100 200 160 -1.5 1.6 3.9 0 1.6 20 0 0.9", ":1: field 'dimensions.h': expected a non-negative"),
    ("Truck2 -1 -1 0.1 100 100 200 160 1.5 1.6 3.9 0 1.6 20 0 0.9", ":1: field 'type': unknown class 'Truck2'"),
    ("Car -1 -1 0.1 100 100 200 160 1.5 1.6 3.9 0 1.6 20 0 nan", ":1: field 'score': expected a finite number"),
])  # fmt: skip
def test_cli_bad_prediction_lines_name_file_line_and_field(tmp_path: Path, line: str, message: str) -> None:
    gt_dir, pred_dir = _folders(tmp_path, 3)
    bad = pred_dir / f"{fid(1)}.txt"
    bad.write_text(line + "\n" + format_label_line(obj(score=0.5)) + "\n")
    res = invoke("evaluate-kitti", "--gt", str(gt_dir), "--pred", str(pred_dir))
    assert res.exit_code == 2
    assert res.output.startswith(f"error: {bad}{message}"), res.output
    assert len(res.output.strip().splitlines()) == 1


def test_cli_other_bad_input(tmp_path: Path) -> None:
    gt_dir, pred_dir = _folders(tmp_path, 3)
    res = invoke("evaluate-kitti", "--gt", str(gt_dir), "--pred", str(pred_dir), "--classes", "Car,Van")
    assert res.exit_code == 2 and "unknown class 'Van'" in res.output
    res = invoke("evaluate-kitti", "--gt", str(gt_dir), "--pred", str(tmp_path / "nope"))
    assert res.exit_code == 2 and "prediction folder not found" in res.output
    # ground truth with a score: probably --gt and --pred swapped
    res = invoke("evaluate-kitti", "--gt", str(pred_dir), "--pred", str(gt_dir))
    assert res.exit_code == 2 and "are --gt and --pred swapped?" in res.output
    (gt_dir / f"{fid(2)}.txt").write_text("Car 0 0 0 1 2 3\n")
    res = invoke("evaluate-kitti", "--gt", str(gt_dir), "--pred", str(pred_dir))
    assert res.exit_code == 2 and f"{fid(2)}.txt:1: field 'bbox.y2': missing" in res.output


def test_devkit_edge_cases_found_against_the_compiled_devkit() -> None:
    """Rules the cross-check against the official devkit binary turned up (values from that run)."""
    car = LabelRecord("Car", 0.0, 0, 0.1, (100, 100, 200, 180), (1.5, 1.6, 3.9), (0.0, 1.6, 10.0), 0.1)
    # A DontCare line with a real 3D box discounts BEV and 3D false positives inside it (the devkit
    # measures the cover with the metric's own overlap): devkit R11 9.09 for BEV and 3D.
    dc = LabelRecord("DontCare", -1, -1, -10, (600, 100, 800, 200), (1.5, 1.6, 3.9), (5.0, 1.6, 20.0), 0.0)
    tp = dataclasses.replace(car, truncated=-1, occluded=-1, score=0.5)
    fp = LabelRecord("Car", -1, -1, 0.1, (900, 100, 990, 180), (1.5, 1.6, 3.9), (5.0, 1.6, 20.0), 0.0, score=0.9)
    ap = ke.evaluate({"000000": [car, dc]}, {"000000": [tp, fp]})
    for metric in ("bev", "3d"):
        assert ap["Car"]["0.7"]["R11"][metric] == pytest.approx([100 / 11] * 3, abs=1e-6)
    # A 2D-only detection (size -1, location -1000) is read, and only 2D and AOS are evaluated.
    two_d = LabelRecord("Car", -1, -1, 0.1, (100, 100, 200, 180), (-1, -1, -1), (-1000, -1000, -1000), -10, score=0.5)
    assert set(ke.evaluate({"000000": [car]}, {"000000": [two_d]})["Car"]["0.7"]["R11"]) == {"2d", "aos"}
    # Sizes of 0 do not carry a 3D box either (eval_ground / eval_3d need w, l (and h) > 0).
    flat = dataclasses.replace(tp, dimensions=(0.0, 0.0, 0.0), location=(0.0, 0.0, 0.0), rotation_y=0.0)
    assert set(ke.evaluate({"000000": [car]}, {"000000": [flat]})["Car"]["0.7"]["R11"]) == {"2d", "aos"}
