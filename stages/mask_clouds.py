"""Instance clouds of the baselines, on the same detections as ``predict-idisp-detected``: a
full-frame disparity map, kept on each detected mask and back-projected (the frustum style of
Pseudo-LiDAR with F-PointNet, restricted to the instance mask). Three stages, one section
(``[mask_clouds]``), the detections of ``[detected_rois]``:

- ``clouds-sgbm``: init-disparity's maps (OpenCV SGBM with the left-right check), the
  Pseudo-LiDAR (SGBM) row of Table 1;
- ``clouds-fullframe``: predict-fullframe's maps (the full-frame network), the Pseudo-LiDAR
  (full-frame network) row, on the frames that stage predicted (it covers part of val only: a
  whole frame is its slow pass on a CPU);
- ``clouds-exact``: the synthetic world's exact disparity, the ceiling of the disparity part (an
  oracle: it reads evaluation-only ground truth, so it exists only to be scored, never at
  inference; on a root without exact GT its frames get the status ``no_exact_gt``).

Each writes what predict-idisp writes, so the 3D detector's stages read every method alike:
``predictions/<image_id>.npz`` (``points`` (M, 3) rect, ``point_line`` = the detection's mask value,
rank + 1), ``instances.parquet`` (per detection: status, points, mean disparity, median depth, 2D
score, left box) and ``frames.parquet`` (status, reason, instances, points, seconds).
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np

from fileio.arrays import save_npz, write_table
from kitti.formats import KittiFormatError, KittiLayout, read_calib, read_image, write_image
from kitti.geometry import Calibration
from kitti.instances import box2d_columns
from pipeline.catalog import Artifact, ArtifactError, Output
from pipeline.stage import Stage, StageContext
from readers.outputs import (
    DETECTED_INSTANCES_SCHEMA,
    detected_frames,
    detected_masks,
    frame_ids,
    image_ids_of_splits,
    kitti_root,
    load_disparity,
    preview_item,
)
from readers.sections import DetectedRoIParams
from synthetic.exact_gt import has_exact_gt, read_disparity_gt
from viz.previews import colorize

CODE_VERSION = 1


@dataclass(frozen=True)
class MaskCloudsParams:
    splits: tuple[str, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "splits", tuple(self.splits))
        if not self.splits:
            raise ValueError("splits must be named")


def mask_points(disparity: np.ndarray, mask: np.ndarray, calib: Calibration) -> np.ndarray:
    """Rect-frame points (M, 3) of the pixels of ``mask`` whose disparity is finite and > 0
    (pixel centres at integer coordinates, ``Z = f_u B / d``)."""
    d = np.asarray(disparity, np.float64)
    vv, uu = np.nonzero(mask & np.isfinite(d) & (d > 0))
    if not len(vv):
        return np.zeros((0, 3))
    return calib.img_to_rect(uu.astype(np.float64), vv.astype(np.float64), calib.fu * calib.baseline / d[vv, uu])


def frame_clouds(disparity: np.ndarray, masks: np.ndarray, detections: list[dict], calib: Calibration
                 ) -> tuple[list[dict], np.ndarray, np.ndarray]:
    """One frame: (a row per detection, points (M, 3) float32, point_line (M,) int32)."""
    rows, points, point_line = [], [np.zeros((0, 3), np.float32)], [np.zeros(0, np.int32)]
    for det in detections:
        line = det["line"]
        on = masks == line
        pts = mask_points(disparity, on, calib)
        d = np.asarray(disparity, np.float64)[on]
        d = d[np.isfinite(d) & (d > 0)]
        n = len(pts)
        rows.append({"image_id": det["image_id"], "line": line, "status": "ok" if n else "empty_mask",
                     "reason": "" if n else ("the mask has no pixel" if not on.any()
                                             else "no mask pixel has a positive disparity"),
                     "points": n, "mean_disparity": float(d.mean()) if n else 0.0,
                     "median_depth": float(np.median(pts[:, 2])) if n else 0.0, "score_2d": det["score_2d"],
                     **{dst: det[src] for src, dst in zip(box2d_columns("roi_left"), box2d_columns("left"))}})
        points.append(pts.astype(np.float32))
        point_line.append(np.full(n, line, np.int32))
    return rows, np.concatenate(points), np.concatenate(point_line)


def _items(ctx: StageContext) -> list[str]:
    return image_ids_of_splits(ctx.inputs["dataset"], ctx.params.splits)


def _sgbm_map(ctx: StageContext, layout: KittiLayout, image_id: str) -> np.ndarray:
    return load_disparity(ctx.inputs["init-disparity"], image_id)


def _fullframe_items(ctx: StageContext) -> list[str]:
    covered = frame_ids(ctx.inputs["predict-fullframe"])
    return [i for i in _items(ctx) if i in covered]


def _fullframe_map(ctx: StageContext, layout: KittiLayout, image_id: str) -> np.ndarray:
    return load_disparity(ctx.inputs["predict-fullframe"], image_id)


def _exact_map(ctx: StageContext, layout: KittiLayout, image_id: str) -> np.ndarray:
    if not has_exact_gt(layout.root):
        raise LookupError("no_exact_gt", f"{layout.root} carries no exact disparity (not the synthetic world)")
    return read_disparity_gt(layout.root, image_id)


def _process(ctx: StageContext, ids: list[str], disparity_of: Callable) -> list[dict]:
    rois: DetectedRoIParams = ctx.extra["detected_rois"]
    layout = KittiLayout(kitti_root(ctx.inputs["dataset"]))
    detected = ctx.inputs["predict-2d"]
    rows = []
    for image_id, problem, mine in detected_frames(detected, ids, rois.min_score):
        t0 = time.perf_counter()
        row = {"image_id": image_id, "status": "ok", "reason": "", "instances": 0, "points": 0, "seconds": 0.0,
               "instance_rows": []}
        rows.append(row)
        if problem:
            row.update(status=problem[0], reason=problem[1])
            continue
        try:
            disparity = disparity_of(ctx, layout, image_id)
        except LookupError as err:
            row.update(status=err.args[0], reason=err.args[1])
            continue
        except FileNotFoundError as err:
            row.update(status="no_disparity", reason=str(err))
            continue
        except (KittiFormatError, ArtifactError) as err:
            row.update(status="unreadable", reason=str(err))
            continue
        masks = detected_masks(detected, image_id, mine, disparity.shape)
        inst_rows, points, point_line = frame_clouds(disparity, masks, mine, read_calib(layout.calib(image_id)))
        save_npz(ctx.output("predictions", image_id), compress=1, points=points, point_line=point_line)
        row.update(instances=len(inst_rows), points=len(points), seconds=round(time.perf_counter() - t0, 4),
                   instance_rows=inst_rows)
    return rows


def _finalize(ctx: StageContext, rows: list[dict]) -> dict:
    rows = sorted(rows, key=lambda r: r["image_id"])
    instances = [i for r in rows for i in r["instance_rows"]]
    write_table(ctx.output("instances"), instances, schema=DETECTED_INSTANCES_SCHEMA)
    write_table(ctx.output("frames"), [{k: v for k, v in r.items() if k != "instance_rows"} for r in rows])
    return {"frames": dict(sorted(Counter(r["status"] for r in rows).items())),
            "instances": dict(sorted(Counter(i["status"] for i in instances).items())),
            "points": int(sum(r["points"] for r in rows))}


def _preview(clouds: Artifact, png: Path, item: str | None = None, instance: str | None = None) -> None:
    """The left image with each detected instance's points coloured by depth (projected back)."""
    frames = [f for f in clouds.rows("frames") if f["status"] == "ok"]
    item = preview_item(clouds, frames, item, lambda f: (f["points"], f["image_id"]))
    layout = KittiLayout(kitti_root(clouds.input("dataset")))
    image = read_image(layout.image_2(item))
    calib = read_calib(layout.calib(item))
    pts = clouds.npz("predictions", item)["points"].astype(np.float64)
    depth = np.zeros(image.shape[:2], np.float32)
    if len(pts):
        uv, _ = calib.rect_to_img(pts)
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        ok = (u >= 0) & (u < image.shape[1]) & (v >= 0) & (v < image.shape[0])
        depth[v[ok], u[ok]] = pts[ok, 2]
    over = np.where((depth > 0)[..., None], colorize(depth, invalid=depth <= 0), image // 2)
    write_image(png, np.concatenate([image, over], axis=0))



OUTPUTS = (
    Output("predictions", "predictions/{item}.npz", "npz", required=False,
           description="points (N, 3) rect and point_line (the detection's mask value) of every detected instance"),
    Output("instances", "instances.parquet", "table",
           description="per detection: status, points, disparity, depth, 2D score, left box"),
    Output("frames", "frames.parquet", "table", description="per frame: status, instances, points, seconds"),
)


def _stage(name: str, upstream: tuple[str, ...], disparity_of: Callable, description: str,
           items: Callable = _items) -> Stage:
    return Stage(name=name, section="mask_clouds", params_cls=MaskCloudsParams, code_version=CODE_VERSION,
                 upstream=upstream, outputs=OUTPUTS, reads=("detected_rois",), items=items,
                 process=partial(_process, disparity_of=disparity_of), finalize=_finalize, preview=_preview,
                 chunk_size=25, description=description)


SGBM_STAGE = _stage("clouds-sgbm", ("dataset", "predict-2d", "init-disparity"), _sgbm_map,
                    "Pseudo-LiDAR (SGBM) clouds: init-disparity's SGBM map in each detected mask, back-projected.")
FULLFRAME_STAGE = _stage("clouds-fullframe", ("dataset", "predict-2d", "predict-fullframe"), _fullframe_map,
                         "Pseudo-LiDAR (full-frame network) clouds: predict-fullframe's map in each detected "
                         "mask, back-projected, on the frames it predicted.", items=_fullframe_items)
EXACT_STAGE = _stage("clouds-exact", ("dataset", "predict-2d"), _exact_map,
                     "Oracle-disparity clouds: the exact disparity in each detected mask (synthetic GT, for scoring).")
