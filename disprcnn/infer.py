"""Inference outside the DAG: a stereo pair and its calibration in, KITTI 3D detections out.

The chain is the DAG's own on the detected RoIs, function for function: the stereo Mask R-CNN
(``stages.predict_2d.detect_frame``, its masks as ``instance_png``), crop-and-align and iDispNet on
each detection scoring at least ``[detected_rois] min_score`` (``stages.predict_idisp.predict_frame``;
with ``offset_prior = "sgbm"`` the far-off pairs first move to the SGBM map's offset, the map computed
here as init-disparity computes it),
the instance clouds, and the 3D detector (``stages.predict_box3d.frame_boxes``). With the profile's
threads it writes the bytes predict-box3d-detected writes. It opens the left and right images and the
calibration, and the trained versions in the store; nothing else (no label, LiDAR or GT).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kitti.formats import read_calib, read_image
from kitti.geometry import Calibration
from kitti.instances import box2d_columns
from networks.training import fixed_threads
from readers.outputs import load_box3d, load_detector, load_network

# The trained versions inference loads, by the stage that trained them.
TRAINED_STAGES = ("train-smrcnn", "train-idisp", "train-box3d-detected")
PARTS = ("detection_2d", "offset_prior", "idispnet", "box3d")


class InferenceError(ValueError):
    """A pair that cannot be read (the message names the file)."""


@dataclass
class Models:
    """The three trained networks and the profile's inference settings."""

    versions: dict[str, str]
    smrcnn: tuple
    idisp: tuple
    box3d: tuple
    predict_2d: object
    predict_idisp: object
    init_disparity: object  # the SGBM settings of the offset prior ([predict_idisp] offset_prior)
    predict_box3d: object
    min_score: float
    threads: int = 1
    timings: dict[str, list[float]] = field(default_factory=lambda: {p: [] for p in (*PARTS, "total")})


def load_models(pipe, threads: int | None = None) -> Models:
    """The networks of the profile's trained versions (each must be complete in the store: run
    ``make detect`` first), with the profile's inference params."""
    arts = {}
    for stage in TRAINED_STAGES:
        res = pipe.resolve(stage)
        if not pipe.store.is_complete(stage, res.version):
            raise InferenceError(f"{stage}@{res.version} is not in {pipe.store.root}: "
                                 f"run `make detect` (profile's trained networks) first")
        arts[stage] = pipe.artifact(stage)
    config = pipe.config
    return Models(versions={s: a.version for s, a in arts.items()}, smrcnn=load_detector(arts["train-smrcnn"]),
                  idisp=load_network(arts["train-idisp"]), box3d=load_box3d(arts["train-box3d-detected"]),
                  predict_2d=config["predict_2d"], predict_idisp=config["predict_idisp"],
                  init_disparity=config["init_disparity"],
                  predict_box3d=config["predict_box3d"], min_score=config["detected_rois"].min_score,
                  threads=threads or config["predict_box3d"].threads)


def read_pair(left_path: Path, right_path: Path, calib_path: Path) -> tuple[np.ndarray, np.ndarray, Calibration]:
    """The two images (one size) and the calibration, or InferenceError naming the file."""
    from kitti.formats import KittiFormatError

    for path in (left_path, right_path, calib_path):
        if not Path(path).exists():
            raise InferenceError(f"{path}: no such file")
    try:
        left, right, calib = read_image(left_path), read_image(right_path), read_calib(calib_path)
    except (KittiFormatError, OSError, ValueError) as err:
        raise InferenceError(str(err)) from err
    if left.shape != right.shape:
        raise InferenceError(f"{left_path} is {left.shape[1]}x{left.shape[0]}, "
                             f"{right_path} {right.shape[1]}x{right.shape[0]}")
    return left, right, calib


def infer_frame(models: Models, image_id: str, left: np.ndarray, right: np.ndarray, calib: Calibration
                ) -> tuple[list[dict], str]:
    """One pair -> (a row per detection: 2D score, status, points, box, score; the KITTI label text)."""
    from networks.instance_data import unclip_right_boxes
    from stages.init_disparity import sgbm_map
    from stages.predict_2d import detect_frame, instance_png
    from stages.predict_box3d import frame_boxes, label_text
    from stages.predict_idisp import placed_pairs, predict_frame

    with fixed_threads(models.threads):
        t0 = time.perf_counter()
        scores, boxes_l, boxes_r, probabilities = detect_frame(models.smrcnn[1], models.smrcnn[0], left, right,
                                                                models.predict_2d)
        masks = instance_png(probabilities)
        pixels = np.bincount(masks.ravel(), minlength=len(scores) + 1)[1:]
        rois = []
        for k in np.flatnonzero(scores >= models.min_score):
            row = {"image_id": image_id, "line": int(k) + 1, "score_2d": float(scores[k]), "pixels": int(pixels[k])}
            row.update(zip(box2d_columns("roi_left"), map(float, boxes_l[k])))
            row.update(zip(box2d_columns("roi_right"), map(float, boxes_r[k])))
            rois.append(row)
        t1 = time.perf_counter()
        p = models.predict_idisp
        rois, _ = placed_pairs(unclip_right_boxes(rois), masks, p,
                               lambda: sgbm_map(models.init_disparity, left, right)[0])
        t1b = time.perf_counter()
        _, _, points, point_line = predict_frame(models.idisp[1], models.idisp[0], left, right, masks, rois, calib,
                                                 p.batch_size, p.resample)
        clouds = {line: points[point_line == line].astype(np.float64) for line in np.unique(point_line)}
        t2 = time.perf_counter()
        detections = {r["line"]: (r["score_2d"], [r[k] for k in box2d_columns("roi_left")]) for r in rois}
        rows, records = frame_boxes(models.box3d[1], image_id, detections, {int(k): v for k, v in clouds.items()},
                                    models.predict_box3d.min_points, models.predict_box3d.batch_size,
                                    models.predict_box3d.draws)
        t3 = time.perf_counter()
    for part, seconds in zip((*PARTS, "total"), (t1 - t0, t1b - t1, t2 - t1b, t3 - t2, t3 - t0)):
        models.timings[part].append(seconds)
    for r in rows:
        r["score_2d"] = detections[r["line"]][0]
    return rows, label_text(records)
