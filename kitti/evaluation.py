"""The official KITTI object evaluation (``evaluate_object.cpp`` of the devkit), 2D / BEV / 3D / AOS.

Rules, as in the devkit:

* Classes Car, Pedestrian, Cyclist; difficulties easy / moderate / hard with a minimum 2D height
  of 40 / 25 / 25 px, a maximum occlusion of 0 / 1 / 2 and a maximum truncation of 0.15 / 0.3 / 0.5.
* ``clean_data`` per class and difficulty. Ground truth: ``valid_class`` is 1 for the class, 0 for
  its neighbour (Van for Car, Person_sitting for Pedestrian, none for Cyclist), -1 otherwise; a box
  is *ignored* when occlusion > max, truncation > max or its height ``y2 - y1`` <= the minimum (a
  box exactly 40 px high is not easy); ``ignored_gt`` is 0 for a valid, not ignored box (these are
  the recall denominator), 1 for a neighbour or an ignored box of the class, -1 for the rest.
  DontCare boxes form a separate list. Detections: the height is ``int(abs(y1 - y2))`` (truncated
  to an integer); ``ignored_det`` is 1 when that height < the minimum (whatever the class), else
  0 for the class, else -1.
* ``computeStatistics``, GT boxes in file order, greedy: the first pass takes, per GT, the highest
  scoring unassigned detection with overlap > the minimum and collects the scores of true
  positives; ``getThresholds`` picks ``N_SAMPLE_PTS`` recall positions from those scores sorted
  descending; the second pass, per threshold, drops detections scoring below it, takes the
  greatest overlap (a too-small detection only when nothing else overlaps enough, replaced by any
  valid one that does), counts a TP only for a valid GT and a valid detection, FN for valid GT
  left alone, FP for unassigned valid detections, minus those lying in a DontCare region
  (``overlap(det, dontcare, criterion=0) > min_overlap``). The devkit computes that overlap with
  the metric's own function: the 2D boxes for 2D (and AOS), the DontCare's 3D box for BEV and 3D,
  which for KITTI's DontCare lines (location -1000, size -1) is 0, so there only 2D discounts
  them. Followed exactly. It also sums the orientation similarity
  ``(1 + cos(gt_alpha - det_alpha)) / 2`` over the TPs (FPs add 0).
* Precision ``tp / (tp + fp)`` and AOS ``similarity / (tp + fp)`` pooled over frames per
  threshold, then ``precision[i] = max(precision[i:])``.
* Two AP definitions over the same 41 recall samples (the devkit's ``N_SAMPLE_PTS = 41``, both
  before and after 2019): R11, the original, averages samples 0, 4, ..., 40 (recall 0, 0.1, ...,
  1); R40, the leaderboard's since 2019, averages samples 1..40 (recall 0 dropped).
  AP in percent.
* Metrics "2d" (``iou_2d``), "bev" (``iou_bev``), "3d" (``iou_3d``) and "aos" (from the 2D pass).
  AOS is computed only when no prediction line at all carries the "no orientation" alpha of -10.
* Overlap settings: Car "0.7" (0.7 / 0.7 / 0.7 for 2d / bev / 3d) and "0.5" (0.5 / 0.5 / 0.5);
  Pedestrian and Cyclist "0.5" (0.5 / 0.5 / 0.5) and "0.25" (0.5 / 0.25 / 0.25).

Decisions where the devkit leaves a choice or has an accident:

* A class without a single ground-truth box of its own type (in any frame, any difficulty) is
  left out of the result. A difficulty without valid GT of a reported class gets AP 0 (the
  devkit's empty thresholds give an all-zero curve).
* The devkit evaluates a metric for a class only when some detection of the class carries it
  (2d: ``x1 >= 0``; bev: x and z != -1000 and w, l > 0; 3d: x, y, z != -1000 and h, w, l > 0).
  That is followed for a class
  that has detections; a class with GT but no detections at all is reported with AP 0 everywhere
  (the devkit would silently leave it out, hiding a total miss).
* A threshold at which ``tp + fp == 0`` (possible when every detection above it lands on ignored
  GT or DontCare) gets precision and AOS 0, where the devkit divides 0 by 0 and gets NaN.

Speed: overlap matrices (all GT x all detections of a frame, per metric, plus detections x
DontCare) are computed once per frame and shared by every class, difficulty, setting and
threshold; the greedy matching and the threshold loop run in numba kernels over all frames.
"""
from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import cv2
import numba
import numpy as np

from kitti.box_iou import bev_overlap, iou_2d, iou_3d, iou_bev
from kitti.formats import (
    KittiFormatError,
    LabelRecord,
    parse_label_line,
    read_split,
    write_image,
)

__all__ = [
    "CLASSES",
    "DIFFICULTIES",
    "METRICS",
    "AP_DEFINITIONS",
    "OVERLAP_SETTINGS",
    "MIN_HEIGHT",
    "MAX_OCCLUSION",
    "MAX_TRUNCATION",
    "Curve",
    "EvalResult",
    "evaluate",
    "evaluate_with_curves",
    "read_ground_truth",
    "read_predictions",
    "load_folders",
    "format_table",
    "write_plots",
]

PathLike = str | os.PathLike

CLASSES = ("Car", "Pedestrian", "Cyclist")
DIFFICULTIES = ("easy", "moderate", "hard")
METRICS = ("2d", "bev", "3d")
MIN_HEIGHT = (40, 25, 25)
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)
N_SAMPLE_PTS = 41
# AP definition -> the indices of the 41 recall samples it averages.
AP_DEFINITIONS = {"R11": tuple(range(0, 41, 4)), "R40": tuple(range(1, 41))}
NEIGHBOUR = {"Car": "Van", "Pedestrian": "Person_sitting"}
# class -> setting name -> metric -> minimum overlap
OVERLAP_SETTINGS: dict[str, dict[str, dict[str, float]]] = {
    "Car": {"0.7": {"2d": 0.7, "bev": 0.7, "3d": 0.7}, "0.5": {"2d": 0.5, "bev": 0.5, "3d": 0.5}},
    "Pedestrian": {"0.5": {"2d": 0.5, "bev": 0.5, "3d": 0.5}, "0.25": {"2d": 0.5, "bev": 0.25, "3d": 0.25}},
    "Cyclist": {"0.5": {"2d": 0.5, "bev": 0.5, "3d": 0.5}, "0.25": {"2d": 0.5, "bev": 0.25, "3d": 0.25}},
}

_NO_DETECTION = -10000000.0  # the devkit's sentinel score
_NO_ALPHA = -10.0
_NO_LOCATION = -1000.0


# ---- frames as flat arrays ----------------------------------------------------------------------


@dataclass
class _Flat:
    """All frames concatenated: GT (DontCare removed, file order kept), detections, DontCare."""

    n_frames: int
    gt_off: np.ndarray  # (F+1,) int64
    det_off: np.ndarray
    dc_off: np.ndarray
    gt_type: np.ndarray  # object arrays of class names
    gt_trunc: np.ndarray
    gt_occ: np.ndarray
    gt_height: np.ndarray  # y2 - y1 (double)
    gt_alpha: np.ndarray
    det_type: np.ndarray
    det_height: np.ndarray  # int(abs(y1 - y2))
    det_alpha: np.ndarray
    det_score: np.ndarray
    det_x1: np.ndarray
    det_loc: np.ndarray  # (D,3)
    compute_aos: bool
    det_dims: np.ndarray = field(default=None)  # type: ignore[assignment]  # (D,3) h, w, l
    ov_off: np.ndarray = field(default=None)  # type: ignore[assignment]  # offsets of GT x det blocks
    dcov_off: np.ndarray = field(default=None)  # type: ignore[assignment]  # offsets of det x DC blocks
    overlaps: dict[str, np.ndarray] = field(default_factory=dict)  # metric -> flat blocks
    dc_overlap: dict[str, np.ndarray] = field(default_factory=dict)  # metric -> flat det x DC blocks


def _record_rows(records: Sequence[LabelRecord]) -> list[tuple]:
    return [(r.type, r.truncated, r.occluded, r.alpha, *r.bbox, *r.dimensions, *r.location, r.rotation_y,
             -1.0 if r.score is None else r.score) for r in records]


def _columns(rows: list[tuple]) -> tuple[np.ndarray, np.ndarray]:
    """(types, (n,15) float64: trunc, occ, alpha, x1, y1, x2, y2, h, w, l, x, y, z, ry, score)."""
    if not rows:
        return np.empty(0, dtype=object), np.zeros((0, 15))
    types = np.array([r[0] for r in rows], dtype=object)
    values = np.array([r[1:] for r in rows], dtype=np.float64)
    return types, values


def _box3d(v: np.ndarray) -> np.ndarray:
    """(n,7) (x, y, z, h, w, l, ry) from value columns."""
    return np.ascontiguousarray(np.concatenate([v[:, 10:13], v[:, 7:10], v[:, 13:14]], axis=1))


def _flatten(gt_frames: Mapping[str, Sequence[LabelRecord]], pred_frames: Mapping[str, Sequence[LabelRecord]],
             ids: list[str]) -> _Flat:
    gt_counts, det_counts, dc_counts = [], [], []
    gt_rows: list[tuple] = []
    det_rows: list[tuple] = []
    dc_rows: list[tuple] = []
    compute_aos = True
    for fid in ids:
        gts = gt_frames[fid]
        dets = pred_frames.get(fid, ())
        for k, d in enumerate(dets):
            if d.score is None:
                raise ValueError(f"prediction {k} of frame {fid} has no score")
            if d.alpha == _NO_ALPHA:
                compute_aos = False
        cares = [g for g in gts if g.type != "DontCare"]
        dcs = [g for g in gts if g.type == "DontCare"]
        gt_rows += _record_rows(cares)
        dc_rows += _record_rows(dcs)
        det_rows += _record_rows(dets)
        gt_counts.append(len(cares))
        det_counts.append(len(dets))
        dc_counts.append(len(dcs))

    def offsets(counts: list[int]) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]).astype(np.int64)

    gt_t, gt_v = _columns(gt_rows)
    det_t, det_v = _columns(det_rows)
    _, dc_v = _columns(dc_rows)
    flat = _Flat(
        n_frames=len(ids),
        gt_off=offsets(gt_counts), det_off=offsets(det_counts), dc_off=offsets(dc_counts),
        gt_type=gt_t, gt_trunc=gt_v[:, 0], gt_occ=gt_v[:, 1], gt_height=gt_v[:, 6] - gt_v[:, 4],
        gt_alpha=np.ascontiguousarray(gt_v[:, 2]),
        det_type=det_t, det_height=np.trunc(np.abs(det_v[:, 4] - det_v[:, 6])),
        det_alpha=np.ascontiguousarray(det_v[:, 2]), det_score=np.ascontiguousarray(det_v[:, 14]),
        det_x1=det_v[:, 3], det_loc=det_v[:, 10:13], det_dims=det_v[:, 7:10], compute_aos=compute_aos,
    )  # fmt: skip
    _compute_overlaps(flat, gt_v, det_v, dc_v, gt_counts, det_counts, dc_counts)
    return flat


def _compute_overlaps(flat: _Flat, gt_v: np.ndarray, det_v: np.ndarray, dc_v: np.ndarray,
                      gt_counts: list[int], det_counts: list[int], dc_counts: list[int]) -> None:
    """Per frame, once: (G x D) overlaps for each metric and (D x DC) DontCare coverage."""
    g = np.asarray(gt_counts, dtype=np.int64)
    d = np.asarray(det_counts, dtype=np.int64)
    c = np.asarray(dc_counts, dtype=np.int64)
    flat.ov_off = np.concatenate([[0], np.cumsum(g * d)]).astype(np.int64)
    flat.dcov_off = np.concatenate([[0], np.cumsum(d * c)]).astype(np.int64)
    gt_box2, det_box2, dc_box2 = gt_v[:, 3:7], det_v[:, 3:7], dc_v[:, 3:7]
    gt_box3, det_box3 = _box3d(gt_v), _box3d(det_v)
    bufs = {m: np.zeros(int(flat.ov_off[-1])) for m in METRICS}
    dcbufs = {m: np.zeros(int(flat.dcov_off[-1])) for m in METRICS}
    dc_box3 = _box3d(dc_v)
    fns = {"2d": iou_2d, "bev": iou_bev, "3d": iou_3d}
    for f in range(flat.n_frames):
        g0, g1 = flat.gt_off[f], flat.gt_off[f + 1]
        d0, d1 = flat.det_off[f], flat.det_off[f + 1]
        if d1 == d0:
            continue
        if g1 > g0:
            o0, o1 = flat.ov_off[f], flat.ov_off[f + 1]
            bufs["2d"][o0:o1] = fns["2d"](gt_box2[g0:g1], det_box2[d0:d1]).ravel()
            bufs["bev"][o0:o1] = fns["bev"](gt_box3[g0:g1], det_box3[d0:d1]).ravel()
            bufs["3d"][o0:o1] = fns["3d"](gt_box3[g0:g1], det_box3[d0:d1]).ravel()
        c0, c1 = flat.dc_off[f], flat.dc_off[f + 1]
        if c1 > c0:
            q0, q1 = flat.dcov_off[f], flat.dcov_off[f + 1]
            dcbufs["2d"][q0:q1] = iou_2d(det_box2[d0:d1], dc_box2[c0:c1], criterion=0).ravel()
            bev, vol = _dontcare_cover(det_box3[d0:d1], dc_box3[c0:c1])
            dcbufs["bev"][q0:q1], dcbufs["3d"][q0:q1] = bev.ravel(), vol.ravel()
    flat.overlaps = bufs
    flat.dc_overlap = dcbufs


def _dontcare_cover(det: np.ndarray, dc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The devkit's ``overlap(det, dontcare, criterion=0)`` for BEV and 3D: the share of each
    detection's footprint (volume) inside each DontCare's 3D box. KITTI's DontCare lines carry
    size -1 at location -1000, so this is 0 for them; a DontCare with a real box counts."""
    out_bev = np.zeros((len(det), len(dc)))
    out_3d = np.zeros((len(det), len(dc)))
    real = np.all(dc[:, 3:6] > 0, axis=1)
    ok = np.all(det[:, 3:6] > 0, axis=1)
    if not real.any() or not ok.any():
        return out_bev, out_3d
    di, ci = np.flatnonzero(ok), np.flatnonzero(real)
    inter = bev_overlap(det[di], dc[ci])
    area = (det[di, 4] * det[di, 5])[:, None]
    dy = np.clip(np.minimum(det[di, 1][:, None], dc[ci, 1][None]) -
                 np.maximum((det[di, 1] - det[di, 3])[:, None], (dc[ci, 1] - dc[ci, 3])[None]), 0, None)
    out_bev[np.ix_(di, ci)] = inter / area
    out_3d[np.ix_(di, ci)] = inter * dy / (area * det[di, 3][:, None])
    return out_bev, out_3d


def _clean_data(flat: _Flat, cls: str, diff: int) -> tuple[np.ndarray, np.ndarray, int]:
    """The devkit's ``cleanData`` for every box at once: (ignored_gt, ignored_det, n_gt)."""
    neighbour = NEIGHBOUR.get(cls)
    valid = np.where(flat.gt_type == cls, 1, np.where(flat.gt_type == neighbour, 0, -1)) if neighbour else \
        np.where(flat.gt_type == cls, 1, -1)
    ignore = (flat.gt_occ > MAX_OCCLUSION[diff]) | (flat.gt_trunc > MAX_TRUNCATION[diff]) | \
        (flat.gt_height <= MIN_HEIGHT[diff])
    ignored_gt = np.full(valid.shape, -1, dtype=np.int8)
    ignored_gt[(valid == 0) | ((valid == 1) & ignore)] = 1
    ignored_gt[(valid == 1) & ~ignore] = 0
    ignored_det = np.where(flat.det_height < MIN_HEIGHT[diff], 1, np.where(flat.det_type == cls, 0, -1))
    return ignored_gt, ignored_det.astype(np.int8), int(np.count_nonzero(ignored_gt == 0))


# ---- numba kernels ------------------------------------------------------------------------------


@numba.njit(cache=True)
def _tp_scores_kernel(gt_off, det_off, ov_off, ov, ignored_gt, ignored_det, score, min_overlap):  # pragma: no cover
    """First pass (compute_fp false): the scores of the true positives of all frames."""
    out = np.empty(ignored_gt.shape[0])
    n = 0
    for f in range(gt_off.shape[0] - 1):
        g0, d0 = gt_off[f], det_off[f]
        ng, nd = gt_off[f + 1] - g0, det_off[f + 1] - d0
        if ng == 0:
            continue
        base = ov_off[f]
        assigned = np.zeros(nd, dtype=np.bool_)
        for i in range(ng):
            ig = ignored_gt[g0 + i]
            if ig == -1:
                continue
            det_idx = -1
            valid = _NO_DETECTION
            for j in range(nd):
                if ignored_det[d0 + j] == -1 or assigned[j]:
                    continue
                o = ov[base + i * nd + j]
                if o > min_overlap and score[d0 + j] > valid:
                    det_idx = j
                    valid = score[d0 + j]
            if valid == _NO_DETECTION:
                continue
            assigned[det_idx] = True
            if ig == 0 and ignored_det[d0 + det_idx] != 1:
                out[n] = score[d0 + det_idx]
                n += 1
    return out[:n]


@numba.njit(cache=True)
def _thresholds_kernel(v_desc, n_gt, n_sample):  # pragma: no cover
    """The devkit's ``getThresholds`` on scores already sorted descending."""
    out = np.empty(v_desc.shape[0])
    k = 0
    current = 0.0
    n = v_desc.shape[0]
    for i in range(n):
        l_recall = (i + 1) / n_gt
        if i < n - 1:
            r_recall = (i + 2) / n_gt
        else:
            r_recall = l_recall
        if (r_recall - current) < (current - l_recall) and i < n - 1:
            continue
        out[k] = v_desc[i]
        k += 1
        current += 1.0 / (n_sample - 1.0)
    return out[:k]


@numba.njit(cache=True)
def _pr_kernel(gt_off, det_off, dc_off, ov_off, ov, dcov_off, dcov, ignored_gt, ignored_det, score,
               gt_alpha, det_alpha, min_overlap, thresholds, compute_aos):  # pragma: no cover
    """Second pass (compute_fp true) for every threshold: pooled tp, fp, fn, similarity."""
    nt = thresholds.shape[0]
    tp = np.zeros(nt, dtype=np.int64)
    fp = np.zeros(nt, dtype=np.int64)
    fn = np.zeros(nt, dtype=np.int64)
    sim = np.zeros(nt)
    for f in range(gt_off.shape[0] - 1):
        g0, d0, c0 = gt_off[f], det_off[f], dc_off[f]
        ng, nd, nc = gt_off[f + 1] - g0, det_off[f + 1] - d0, dc_off[f + 1] - c0
        base, dbase = ov_off[f], dcov_off[f]
        n_valid_gt = 0
        for i in range(ng):
            if ignored_gt[g0 + i] == 0:
                n_valid_gt += 1
        n_class_det = 0
        for j in range(nd):
            if ignored_det[d0 + j] != -1:
                n_class_det += 1
        if n_class_det == 0:  # nothing to match: every valid GT is a FN at every threshold
            for t in range(nt):
                fn[t] += n_valid_gt
            continue
        assigned = np.zeros(nd, dtype=np.bool_)
        for t in range(nt):
            thr = thresholds[t]
            assigned[:] = False
            f_tp = 0
            f_fp = 0
            f_sim = 0.0
            for i in range(ng):
                ig = ignored_gt[g0 + i]
                if ig == -1:
                    continue
                det_idx = -1
                valid = _NO_DETECTION
                max_overlap = 0.0
                assigned_ignored = False
                for j in range(nd):
                    idet = ignored_det[d0 + j]
                    if idet == -1 or assigned[j] or score[d0 + j] < thr:
                        continue
                    o = ov[base + i * nd + j]
                    if o > min_overlap and (o > max_overlap or assigned_ignored) and idet == 0:
                        max_overlap = o
                        det_idx = j
                        valid = 1.0
                        assigned_ignored = False
                    elif o > min_overlap and valid == _NO_DETECTION and idet == 1:
                        det_idx = j
                        valid = 1.0
                        assigned_ignored = True
                if valid == _NO_DETECTION:
                    if ig == 0:
                        fn[t] += 1
                elif ig == 1 or ignored_det[d0 + det_idx] == 1:
                    assigned[det_idx] = True
                else:
                    f_tp += 1
                    if compute_aos:
                        f_sim += (1.0 + math.cos(gt_alpha[g0 + i] - det_alpha[d0 + det_idx])) / 2.0
                    assigned[det_idx] = True
            for j in range(nd):
                if not (assigned[j] or ignored_det[d0 + j] != 0 or score[d0 + j] < thr):
                    f_fp += 1
            n_stuff = 0
            for c in range(nc):
                for j in range(nd):
                    if assigned[j] or ignored_det[d0 + j] != 0 or score[d0 + j] < thr:
                        continue
                    if dcov[dbase + j * nc + c] > min_overlap:
                        assigned[j] = True
                        n_stuff += 1
            tp[t] += f_tp
            fp[t] += f_fp - n_stuff
            sim[t] += f_sim
    return tp, fp, fn, sim


# ---- evaluation ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Curve:
    """One precision-recall curve set of a class / setting / AP definition / metric.

    ``precision`` is (3, N_SAMPLE_PTS) (easy, moderate, hard), after the running max, zero past
    the last threshold, exactly what the devkit writes to its stats files; the devkit plots it
    against the nominal recall ``i / (N_SAMPLE_PTS - 1)`` (``recall_positions``). ``recall`` and
    ``thresholds`` hold, per difficulty, the actual recall ``tp / (tp + fn)`` and the score at each
    evaluated threshold. For metric "aos" the values are orientation similarities.
    """

    cls: str
    setting: str
    definition: str
    metric: str
    precision: np.ndarray
    recall: tuple[np.ndarray, np.ndarray, np.ndarray]
    thresholds: tuple[np.ndarray, np.ndarray, np.ndarray]

    @property
    def recall_positions(self) -> np.ndarray:
        n = self.precision.shape[1]
        return np.arange(n) / (n - 1.0)

    @property
    def ap(self) -> list[float]:
        return [_ap(self.precision[k], self.definition) for k in range(3)]


@dataclass
class EvalResult:
    """``ap``: the JSON-ready nested dict; ``curves``: (class, setting, definition, metric) -> Curve."""

    ap: dict
    curves: dict[tuple[str, str, str, str], Curve]
    compute_aos: bool
    n_frames: int


def _ap(precision: np.ndarray, definition: str) -> float:
    samples = AP_DEFINITIONS[definition]
    return float(np.sum(precision[list(samples)]) / len(samples) * 100.0)


def _running_max(values: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros(n)
    out[: values.shape[0]] = values
    if values.shape[0]:
        out[: values.shape[0]] = np.maximum.accumulate(values[::-1])[::-1]
    return out


def _check_frames(gt_frames: Mapping[str, Sequence[LabelRecord]], pred_frames: Mapping[str, Sequence[LabelRecord]],
                  classes: Iterable[str]) -> list[str]:
    classes = list(classes)
    unknown = [c for c in classes if c not in OVERLAP_SETTINGS]
    if unknown:
        raise ValueError(f"unknown class {unknown[0]!r}; the KITTI evaluation knows {', '.join(CLASSES)}")
    extra = [k for k in pred_frames if k not in gt_frames]
    if extra:
        shown = ", ".join(sorted(extra)[:5]) + (", ..." if len(extra) > 5 else "")
        raise ValueError(f"{len(extra)} prediction frames have no ground truth: {shown}")
    return classes


def evaluate_with_curves(gt_frames: Mapping[str, Sequence[LabelRecord]],
                         pred_frames: Mapping[str, Sequence[LabelRecord]],
                         classes: Iterable[str] = CLASSES) -> EvalResult:
    """Evaluate ``pred_frames`` (id -> detections, each with a score; a missing id has none)
    against ``gt_frames`` (id -> ground truth, DontCare included). Returns APs and curves."""
    classes = _check_frames(gt_frames, pred_frames, classes)
    ids = list(gt_frames)
    flat = _flatten(gt_frames, pred_frames, ids)
    ap: dict = {}
    curves: dict[tuple[str, str, str, str], Curve] = {}
    cache: dict[tuple, tuple] = {}  # (class, difficulty, metric, min_overlap) -> per-definition stats
    for cls in classes:
        if not np.any(flat.gt_type == cls):
            continue  # no ground truth of this class: left out, as the devkit does
        cleaned = [_clean_data(flat, cls, k) for k in range(3)]
        metrics = _class_metrics(flat, cls)
        ap[cls] = {}
        for setting, minimum in OVERLAP_SETTINGS[cls].items():
            ap[cls][setting] = {name: {} for name in AP_DEFINITIONS}
            for metric in metrics:
                with_aos = metric == "2d" and flat.compute_aos
                per_diff = []
                for k in range(3):
                    key = (cls, k, metric, minimum[metric])
                    if key not in cache:
                        cache[key] = _eval_one(flat, cleaned[k], metric, minimum[metric], with_aos)
                    per_diff.append(cache[key])
                names = [metric, "aos"] if with_aos else [metric]
                for definition in AP_DEFINITIONS:
                    for name in names:
                        idx = 1 if name == "aos" else 0
                        curve = Curve(
                            cls, setting, definition, name,
                            precision=np.stack([pd[definition][idx] for pd in per_diff]),
                            recall=tuple(pd[definition][2] for pd in per_diff),  # type: ignore[arg-type]
                            thresholds=tuple(pd[definition][3] for pd in per_diff),  # type: ignore[arg-type]
                        )  # fmt: skip
                        curves[(cls, setting, definition, name)] = curve
                        ap[cls][setting][definition][name] = curve.ap
            # keep the documented key order: 2d, bev, 3d, aos
            for definition in AP_DEFINITIONS:
                d = ap[cls][setting][definition]
                ap[cls][setting][definition] = {m: d[m] for m in (*METRICS, "aos") if m in d}
    return EvalResult(ap=ap, curves=curves, compute_aos=flat.compute_aos, n_frames=flat.n_frames)


def evaluate(gt_frames: Mapping[str, Sequence[LabelRecord]], pred_frames: Mapping[str, Sequence[LabelRecord]],
             classes: Iterable[str] = CLASSES) -> dict:
    """APs in percent: ``{class: {setting: {"R11"|"R40": {"2d"|"bev"|"3d"|"aos": [e, m, h]}}}}``."""
    return evaluate_with_curves(gt_frames, pred_frames, classes).ap


def _class_metrics(flat: _Flat, cls: str) -> list[str]:
    """The devkit's eval_image / eval_ground / eval_3d flags (see the module docstring)."""
    mine = flat.det_type == cls
    if not np.any(mine):
        return list(METRICS)
    loc, dims = flat.det_loc[mine], flat.det_dims[mine]
    flags = {
        "2d": np.any(flat.det_x1[mine] >= 0),
        # eval_ground: x and z known, w and l positive; eval_3d: x, y, z known, h, w, l positive
        "bev": np.any((loc[:, 0] != _NO_LOCATION) & (loc[:, 2] != _NO_LOCATION) & (dims[:, 1] > 0) & (dims[:, 2] > 0)),
        "3d": np.any(np.all(loc != _NO_LOCATION, axis=1) & np.all(dims > 0, axis=1)),
    }
    return [m for m in METRICS if flags[m]]


def _eval_one(flat: _Flat, cleaned: tuple[np.ndarray, np.ndarray, int], metric: str, min_overlap: float,
              with_aos: bool) -> dict[str, tuple]:
    """Both AP definitions of one class / difficulty / metric / minimum overlap:
    definition -> (precision (N,), aos (N,), recall (T,), thresholds (T,))."""
    ignored_gt, ignored_det, n_gt = cleaned
    ov = flat.overlaps[metric]
    v = _tp_scores_kernel(flat.gt_off, flat.det_off, flat.ov_off, ov, ignored_gt, ignored_det, flat.det_score,
                          float(min_overlap))
    v_desc = np.sort(v)[::-1].copy()
    # One set of thresholds serves both definitions (they sample the same 41-point curve).
    per_def = {name: _thresholds_kernel(v_desc, float(n_gt), float(N_SAMPLE_PTS)) for name in AP_DEFINITIONS}
    all_thr = np.concatenate(list(per_def.values())) if per_def else np.zeros(0)
    # Each metric measures DontCare coverage with its own overlap, as the devkit does.
    dcov = flat.dc_overlap[metric]
    tp, fp, fn, sim = _pr_kernel(flat.gt_off, flat.det_off, flat.dc_off, flat.ov_off, ov, flat.dcov_off,
                                 dcov, ignored_gt, ignored_det, flat.det_score, flat.gt_alpha,
                                 flat.det_alpha, float(min_overlap), all_thr, bool(with_aos))
    out = {}
    start = 0
    n = N_SAMPLE_PTS
    for name in AP_DEFINITIONS:
        thr = per_def[name]
        sl = slice(start, start + thr.shape[0])
        start += thr.shape[0]
        t_tp, t_fp, t_fn, t_sim = tp[sl].astype(np.float64), fp[sl].astype(np.float64), fn[sl], sim[sl]
        denom = t_tp + t_fp
        with np.errstate(divide="ignore", invalid="ignore"):
            prec = np.where(denom > 0, t_tp / denom, 0.0)
            aos = np.where(denom > 0, t_sim / denom, 0.0)
            rec_den = t_tp + t_fn
            recall = np.where(rec_den > 0, t_tp / rec_den, 0.0)
        aos_curve = _running_max(aos, n) if with_aos else np.zeros(n)
        out[name] = (_running_max(prec, n), aos_curve, recall, thr)
    return out


# ---- reading folders ----------------------------------------------------------------------------

_ID = re.compile(r"^\d{6}$")


def _lines(path: Path) -> list[tuple[int, str]]:
    data = path.read_bytes()  # FileNotFoundError names the path
    out = []
    for i, raw in enumerate(data.split(b"\n"), start=1):
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise KittiFormatError(path, "not UTF-8 text", line=i) from None
        if text.strip():
            out.append((i, text))
    return out


def read_predictions(path: PathLike) -> list[LabelRecord]:
    """A detection file: every line 16 fields (score last), parsed and validated by
    ``parse_label_line``; errors name the file, line and field."""
    path = Path(path)
    records = []
    for i, text in _lines(path):
        if len(text.split()) == 15:  # before parsing: a 15-field line fails on -1 occlusion otherwise
            raise KittiFormatError(path, "missing: a prediction line has 16 fields, the score last (got 15)",
                                   line=i, field="score")
        records.append(parse_label_line(text, path, i))
    return records


def read_ground_truth(path: PathLike) -> list[LabelRecord]:
    """A ground-truth label file: every line 15 fields (a 16th, a score, is refused: the folders
    were probably given the wrong way round)."""
    path = Path(path)
    records = []
    for i, text in _lines(path):
        rec = parse_label_line(text, path, i)
        if rec.score is not None:
            raise KittiFormatError(path, "ground-truth lines have 15 fields, this one has a 16th (a score); "
                                   "are --gt and --pred swapped?", line=i, field="score")
        records.append(rec)
    return records


def _txt_files(folder: Path, what: str) -> dict[str, Path]:
    if not folder.is_dir():
        raise KittiFormatError(folder, f"{what} folder not found (or not a folder)")
    return {p.stem: p for p in sorted(folder.glob("*.txt")) if p.is_file()}


def load_folders(gt_dir: PathLike, pred_dir: PathLike, split: PathLike | None = None
                 ) -> tuple[dict[str, list[LabelRecord]], dict[str, list[LabelRecord]], list[str]]:
    """Read a KITTI label folder and a prediction folder: ``(gt_frames, pred_frames, warnings)``.

    Frames are the split file's ids, or every six-digit ``<id>.txt`` of the GT folder. A split id
    without a GT file is an error; one without a prediction file has no detections. Prediction
    files for ids outside the frames are not evaluated and reported in one warning line.
    """
    gt_dir, pred_dir = Path(gt_dir), Path(pred_dir)
    gt_files = _txt_files(gt_dir, "ground-truth")
    pred_files = _txt_files(pred_dir, "prediction")
    if split is not None:
        ids = read_split(split)
        if not ids:
            raise KittiFormatError(split, "the split file lists no ids")
        for fid in ids:
            if fid not in gt_files:
                raise KittiFormatError(gt_dir / f"{fid}.txt", f"missing: no ground truth for split id {fid}")
        scope = f"in the split {Path(split).name}"
    else:
        ids = sorted(k for k in gt_files if _ID.match(k))
        if not ids:
            raise KittiFormatError(gt_dir, "no label files <6-digit id>.txt in the ground-truth folder")
        scope = "in the ground-truth folder"
    wanted = set(ids)
    warnings = []
    if not pred_files:
        warnings.append(f"no prediction files (*.txt) in {pred_dir}: every frame has no detections")
    extra = sorted(k for k in pred_files if k not in wanted)
    if extra:
        shown = ", ".join(f"{k}.txt" for k in extra[:5]) + (", ..." if len(extra) > 5 else "")
        warnings.append(f"{len(extra)} prediction files are for ids not {scope} and were not evaluated: {shown}")
    gt_frames = {fid: read_ground_truth(gt_files[fid]) for fid in ids}
    pred_frames = {fid: read_predictions(pred_files[fid]) for fid in ids if fid in pred_files}
    return gt_frames, pred_frames, warnings


# ---- reporting ----------------------------------------------------------------------------------


def format_table(ap: Mapping) -> str:
    """One row per class / setting / metric: R11 and R40 APs for easy, moderate, hard."""
    head = f"{'class':<11} {'setting':<7} {'metric':<6} | {'R11 easy':>9} {'moderate':>9} {'hard':>9} | " \
           f"{'R40 easy':>9} {'moderate':>9} {'hard':>9}"
    lines = [head, "-" * len(head)]
    for cls, settings in ap.items():
        for setting, defs in settings.items():
            metrics = list(next(iter(defs.values())).keys())
            for metric in metrics:
                cells = []
                for definition in AP_DEFINITIONS:
                    cells.append(" ".join(f"{x:9.2f}" for x in defs[definition][metric]))
                lines.append(f"{cls:<11} {setting:<7} {metric:<6} | {cells[0]} | {cells[1]}")
    if len(lines) == 2:
        lines.append("(no class with ground truth)")
    return "\n".join(lines)


_COLOURS = {"easy": (0, 160, 0), "moderate": (0, 90, 230), "hard": (220, 30, 30)}  # RGB


def _plot(curve: Curve, path: Path) -> None:

    w, h = 640, 460
    left, right, top, bottom = 70, 20, 40, 60
    img = np.full((h, w, 3), 255, dtype=np.uint8)
    pw, ph = w - left - right, h - top - bottom

    def px(x: float, y: float) -> tuple[int, int]:
        return int(round(left + x * pw)), int(round(top + (1.0 - y) * ph))

    font = cv2.FONT_HERSHEY_SIMPLEX
    for k in range(11):
        t = k / 10.0
        cv2.line(img, px(t, 0), px(t, 1), (225, 225, 225), 1)
        cv2.line(img, px(0, t), px(1, t), (225, 225, 225), 1)
        cv2.putText(img, f"{t:.1f}", (px(t, 0)[0] - 12, h - bottom + 18), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, f"{t:.1f}", (left - 32, px(0, t)[1] + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, px(0, 1), px(1, 0), (0, 0, 0), 1)
    ylabel = "orientation similarity" if curve.metric == "aos" else "precision"
    cv2.putText(img, f"recall (sample positions)      y: {ylabel}", (left, h - 15), font, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
    title = f"{curve.cls}  overlap {curve.setting}  {curve.metric}  {curve.definition}"
    cv2.putText(img, title, (left, 26), font, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    xs = curve.recall_positions
    for k, name in enumerate(DIFFICULTIES):
        pts = np.array([px(x, y) for x, y in zip(xs, curve.precision[k])], dtype=np.int32)
        cv2.polylines(img, [pts], False, _COLOURS[name], 2, cv2.LINE_AA)
        label = f"{name} {curve.ap[k]:.2f}"
        y0 = top + 18 + 18 * k
        cv2.line(img, (w - right - 170, y0 - 4), (w - right - 145, y0 - 4), _COLOURS[name], 2)
        cv2.putText(img, label, (w - right - 140, y0), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    write_image(path, img)


def write_plots(result: EvalResult, folder: PathLike) -> list[Path]:
    """One PNG per class / setting / metric / definition (easy, moderate, hard curves), plus
    ``curves.json`` with the arrays. Returns the written paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    dump: dict = {}
    for (cls, setting, definition, metric), curve in result.curves.items():
        path = folder / f"{cls}_{setting}_{metric}_{definition}.png"
        _plot(curve, path)
        written.append(path)
        dump.setdefault(cls, {}).setdefault(setting, {}).setdefault(definition, {})[metric] = {
            "recall_positions": curve.recall_positions.tolist(),
            "precision": curve.precision.tolist(),
            "recall": [r.tolist() for r in curve.recall],
            "thresholds": [t.tolist() for t in curve.thresholds],
        }
    path = folder / "curves.json"
    path.write_text(json.dumps(dump) + "\n")
    written.append(path)
    return written
