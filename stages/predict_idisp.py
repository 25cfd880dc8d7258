"""``predict-idisp``: iDispNet's instance disparity -> full-frame disparity on the instance masks ->
instance point clouds, for the frames of the ``splits`` named (train and val: the 3D detector trains
on predicted points, as the paper does).

Per frame, every instance render-pseudo-gt rendered gives a stereo RoI (amodal left box, right
box; the stereo detector of a later issue will supply boxes and masks at inference) and a mask
(its pseudo-GT instance pixels). The network's crop-grid output ``D'_i`` goes back to the image
with ``networks.roi_align.to_full_frame`` (``D_f = D'_i * w / W + b_l - b_r``), kept on the mask,
and back-projected (``Z = f_u B / D_f``, X and Y from camera 2's intrinsics, in the rect frame).

``predict-idisp-detected`` (the same module, the same ``[predict_idisp]`` section) does this on
predict-2d's detections instead, what inference has: each detection scoring at least
``[detected_rois] min_score`` gives the RoI (its predicted left and right boxes) and its predicted
mask selects the pixels; ``line`` is then the detection's value in predict-2d's mask PNG (rank + 1)
and the instance rows carry its 2D score and left box. A frame predict-2d could not detect on (a
missing right image) keeps predict-2d's status and gets no file.

iDispNet corrects a pair's offset ``x1_l - x1_r`` by about +-14 % of the box width at most, and on
the demo a fifth of the detected pairs are off by more (mostly loose boxes on occluded cars). With
``offset_prior = "sgbm"`` a pair whose offset is more than ``offset_switch`` x the width from the
median of init-disparity's SGBM map on its mask has its right box moved to that median
(``networks.instance_data.offsets_from_disparity``); the instance rows record the offset cropped at
(``pair_offset``) and ``offset_moved``. A frame without an SGBM map keeps the detector's pairs, and
its row's reason says so. The paper crops at Stereo R-CNN's pairs (``offset_prior = "detector"``).

Output: ``predictions/<image_id>.npz`` with ``disparity`` (H, W float32, 0 = none), ``instance``
(uint16 label lines), ``points`` (M, 3 float32, rect frame) and ``point_line`` (M int32);
``frames.parquet`` and ``instances.parquet`` (per instance: status, points, mean disparity and depth).
"""
from __future__ import annotations

import dataclasses
import time
from collections import Counter
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa

from fileio.arrays import save_npz, write_table
from kitti.formats import (
    KittiLayout,
    StereoPairError,
    read_calib,
    read_image,
    read_stereo_pair,
    write_image,
)
from kitti.instances import box2d_columns
from pipeline.catalog import Artifact, MissingArtifactError, Output
from pipeline.stage import Stage, StageContext
from readers.outputs import (
    DETECTED_INSTANCES_SCHEMA,
    cached_network,
    detected_frames,
    detected_masks,
    image_ids_of_splits,
    kitti_root,
    load_disparity,
    load_pseudo_gt,
    preview_item,
    pseudo_gt_instances,
)
from readers.sections import DetectedRoIParams
from viz.previews import colorize

CODE_VERSION = 1
# 2: right boxes clipped at the left border rebuilt (unclip_right_boxes); 3: init-disparity an input
# (offset_prior)
DETECTED_CODE_VERSION = 3

# The detected instances with the pair iDispNet cropped at: x1_l - x1_r, and whether the offset
# prior moved the right box there.
PAIRED_INSTANCES_SCHEMA = DETECTED_INSTANCES_SCHEMA.append(pa.field("pair_offset", pa.float64())).append(
    pa.field("offset_moved", pa.bool_()))


@dataclass(frozen=True)
class PredictIDispParams:
    splits: tuple[str, ...]
    # torch's intra-op threads per worker process: the predictions' bytes depend on it (versioned)
    threads: int
    batch_size: int  # RoIs per forward pass
    resample: str  # crop grid -> image: "nearest" or "bilinear" (among valid crop pixels)
    # Detected pairs only (networks.instance_data.offsets_from_disparity): "sgbm" moves a right box to
    # the median of init-disparity's map on its mask where the detector's offset is more than
    # offset_switch x the box width from it and at least offset_min_pixels mask pixels have SGBM
    # values; "detector" keeps the detector's pairs as they are.
    offset_prior: str
    offset_switch: float
    offset_min_pixels: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "splits", tuple(self.splits))
        if not self.splits or self.batch_size < 1 or self.threads < 1:
            raise ValueError("splits must be named, threads and batch_size >= 1")
        if self.offset_prior not in ("sgbm", "detector"):
            raise ValueError(f"offset_prior must be sgbm or detector, got {self.offset_prior!r}")
        if not (self.offset_switch >= 0 and self.offset_min_pixels >= 1):
            raise ValueError(f"offset_switch must be >= 0 and offset_min_pixels >= 1, got "
                             f"{self.offset_switch!r}, {self.offset_min_pixels!r}")
        if self.resample not in ("nearest", "bilinear"):
            raise ValueError(f"resample must be nearest or bilinear, got {self.resample!r}")


def _items(ctx: StageContext) -> list[str]:
    return image_ids_of_splits(ctx.inputs["dataset"], ctx.params.splits)


def predict_frame(model, config, left: np.ndarray, right: np.ndarray, instance_map: np.ndarray,
                  instances: list[dict], calib, batch_size: int, resample: str = "nearest"):
    """One frame: ``(disparity (H, W), rows, points, point_line)`` from its instance rows."""
    import torch

    from networks.instance_data import frame_rois, image_tensor, instance_rois, normalise
    from networks.roi_align import crop_pair, to_full_frame, to_points

    height, width = instance_map.shape
    usable, rows = instance_rois(instances, height, width)
    disparity = np.zeros((height, width), np.float32)
    points, point_line = [np.zeros((0, 3), np.float32)], [np.zeros(0, np.int32)]
    if not usable:
        return disparity, rows, points[0], point_line[0]
    rois = frame_rois(usable, height, width)
    size = (config.roi_size, config.roi_size)
    lt, rt = crop_pair(image_tensor(left), image_tensor(right), rois, size)
    preds = []
    with torch.no_grad():
        for start in range(0, len(usable), batch_size):
            sl = slice(start, start + batch_size)
            preds.append(model(normalise(lt[sl].round()), normalise(rt[sl].round())).disparity)
    pred = torch.cat(preds)
    full, valid = to_full_frame(pred.to(torch.float64), rois, mode=resample)
    lines = torch.tensor([int(r["line"]) for r in usable])
    on_mask = valid & (torch.from_numpy(instance_map.astype(np.int64))[None] == lines[:, None, None])
    pts = to_points(full, on_mask, calib)
    full_np = full.numpy()
    for k, r in enumerate(usable):
        m = on_mask[k].numpy()
        disparity[m] = full_np[k][m]
        n = int(m.sum())
        z = pts[k][:, 2] if n else np.zeros(0)
        rows.append({"image_id": r["image_id"], "line": int(r["line"]),
                     "status": "ok" if n else "empty_mask",
                     "reason": "" if n else "no mask pixel received a positive disparity",
                     "points": n, "mean_disparity": float(full_np[k][m].mean()) if n else 0.0,
                     "median_depth": float(np.median(z)) if n else 0.0})
        points.append(pts[k].astype(np.float32))
        point_line.append(np.full(n, int(r["line"]), np.int32))
    return disparity, rows, np.concatenate(points), np.concatenate(point_line)


def _process(ctx: StageContext, ids: list[str]) -> list[dict]:
    from networks.training import fixed_threads

    with fixed_threads(ctx.params.threads):
        return _predict(ctx, ids)


def _predict(ctx: StageContext, ids: list[str]) -> list[dict]:
    p: PredictIDispParams = ctx.params
    config, model = cached_network(ctx.inputs["train-idisp"])
    layout = KittiLayout(kitti_root(ctx.inputs["dataset"]))
    by_frame = pseudo_gt_instances(ctx.inputs["render-pseudo-gt"])
    rows = []
    for image_id in ids:
        t0 = time.perf_counter()
        _, instance_map = load_pseudo_gt(ctx.inputs["render-pseudo-gt"], image_id)
        disparity, inst_rows, points, point_line = predict_frame(
            model, config, read_image(layout.image_2(image_id)), read_image(layout.image_3(image_id)), instance_map,
            by_frame.get(image_id, []), read_calib(layout.calib(image_id)), p.batch_size, p.resample)
        instance = np.where(disparity > 0, instance_map, 0).astype(np.uint16)
        save_npz(ctx.output("predictions", image_id), compress=1, disparity=disparity, instance=instance,
                 points=points, point_line=point_line)
        rows.append({"image_id": image_id, "status": "ok", "instances": len(inst_rows),
                     "rois": sum(1 for r in inst_rows if r["status"] == "ok"), "points": len(points),
                     "seconds": round(time.perf_counter() - t0, 4), "instance_rows": inst_rows})
    return rows


def _process_detected(ctx: StageContext, ids: list[str]) -> list[dict]:
    from networks.training import fixed_threads

    with fixed_threads(ctx.params.threads):
        return _predict_detected(ctx, ids)


def placed_pairs(rows: list[dict], masks: np.ndarray, params: PredictIDispParams,
                 sgbm: Callable[[], np.ndarray]) -> tuple[list[dict], int]:
    """A frame's detected RoI rows (right boxes already unclipped, ``unclip_right_boxes``) as iDispNet
    gets them: with ``offset_prior = "sgbm"`` the far-off pairs moved to ``sgbm()``'s offset (called
    only then): ``(rows, pairs moved)``."""
    from networks.instance_data import offsets_from_disparity

    if params.offset_prior != "sgbm" or not rows:
        return rows, 0
    return offsets_from_disparity(rows, masks, sgbm(), params.offset_switch, params.offset_min_pixels)


def _predict_detected(ctx: StageContext, ids: list[str]) -> list[dict]:
    from networks.instance_data import unclip_right_boxes

    p: PredictIDispParams = ctx.params
    rois: DetectedRoIParams = ctx.extra["detected_rois"]
    config, model = cached_network(ctx.inputs["train-idisp"])
    layout = KittiLayout(kitti_root(ctx.inputs["dataset"]))
    detected = ctx.inputs["predict-2d"]
    rows = []

    def sgbm_or_none(row: dict, shape: tuple[int, int]) -> np.ndarray:
        try:
            return load_disparity(ctx.inputs["init-disparity"], row["image_id"])
        except MissingArtifactError as err:  # init-disparity's frames table says why
            row["reason"] = f"no SGBM map for the offset prior, the detector's pairs kept: {err}"
            return np.zeros(shape, np.float32)  # no value: no pair moves

    for image_id, problem, mine in detected_frames(detected, ids, rois.min_score):
        t0 = time.perf_counter()
        row = {"image_id": image_id, "status": "ok", "reason": "", "instances": 0, "rois": 0, "points": 0,
               "offsets_moved": 0, "seconds": 0.0, "instance_rows": []}
        rows.append(row)
        if problem:
            row.update(status=problem[0], reason=problem[1])
            continue
        try:
            left, right = read_stereo_pair(layout, image_id)
        except StereoPairError as err:
            row.update(status=err.status, reason=str(err))
            continue
        masks = detected_masks(detected, image_id, mine, left.shape[:2])
        as_detected = unclip_right_boxes(mine)
        mine, moved = placed_pairs(as_detected, masks, p, partial(sgbm_or_none, row, masks.shape))
        disparity, inst_rows, points, point_line = predict_frame(
            model, config, left, right, masks, mine, read_calib(layout.calib(image_id)), p.batch_size, p.resample)
        with_detection(inst_rows, mine, as_detected)
        instance = np.where(disparity > 0, masks, 0).astype(np.uint16)
        save_npz(ctx.output("predictions", image_id), compress=1, disparity=disparity, instance=instance,
                 points=points, point_line=point_line)
        row.update(instances=len(inst_rows), rois=sum(1 for r in inst_rows if r["status"] == "ok"),
                   points=len(points), offsets_moved=moved, seconds=round(time.perf_counter() - t0, 4),
                   instance_rows=inst_rows)
    return rows


def with_detection(instance_rows: list[dict], detections: list[dict], as_detected: list[dict]) -> None:
    """Give each instance row its detection's 2D score and left box (what predict-box3d reports),
    and the pair offset it was cropped at (``detections``), moved or not from ``as_detected`` (the
    rows before the offset prior)."""
    by_line = {d["line"]: d for d in detections}
    before = {d["line"]: d for d in as_detected}
    for r in instance_rows:
        for key in ("points", "mean_disparity", "median_depth"):  # a rejected RoI (bad_box, empty_mask)
            r.setdefault(key, 0)
        d = by_line[r["line"]]
        r["score_2d"] = d["score_2d"]
        for src, dst in zip(box2d_columns("roi_left"), box2d_columns("left")):
            r[dst] = d[src]
        r["pair_offset"] = float(d["roi_left_x1"]) - float(d["roi_right_x1"])
        r["offset_moved"] = float(d["roi_right_x1"]) != float(before[r["line"]]["roi_right_x1"])


def _finalize(ctx: StageContext, rows: list[dict], detected: bool = False) -> dict:
    """``detected``: the instances are predict-2d's detections (their scores and boxes kept)."""
    rows = sorted(rows, key=lambda r: r["image_id"])
    instances = [dict(i, reason=i.get("reason", "")) for r in rows for i in r["instance_rows"]]
    if detected:
        cols = PAIRED_INSTANCES_SCHEMA.names
        write_table(ctx.output("instances"), [{k: i.get(k) for k in cols} for i in instances],
                    schema=PAIRED_INSTANCES_SCHEMA)
    else:
        cols = ("image_id", "line", "status", "reason", "points", "mean_disparity", "median_depth")
        write_table(ctx.output("instances"), [{k: i.get(k) for k in cols} for i in instances])
    write_table(ctx.output("frames"), [{k: v for k, v in r.items() if k != "instance_rows"} for r in rows])
    seconds = sum(r["seconds"] for r in rows)
    rois = sum(r["rois"] for r in rows)
    frames = dict(sorted(Counter(r["status"] for r in rows).items())) if detected else len(rows)
    moved = {"offsets_moved": int(sum(r["offsets_moved"] for r in rows))} if detected else {}
    return {"frames": frames, "instances": dict(sorted(Counter(i["status"] for i in instances).items())),
            "points": int(sum(r["points"] for r in rows)), **moved,
            "seconds_per_frame": round(seconds / len(rows), 4) if rows else 0.0,
            "rois_per_second": round(rois / seconds, 2) if seconds else 0.0}


def _preview(predictions: Artifact, png: Path, item: str | None = None, instance: str | None = None) -> None:
    frames = [f for f in predictions.rows("frames") if f.get("status", "ok") == "ok"]
    item = preview_item(predictions, frames, item, lambda f: f["rois"])
    image = read_image(KittiLayout(kitti_root(predictions.input("dataset"))).image_2(item))
    disp = predictions.npz("predictions", item)["disparity"]
    over = np.where((disp > 0)[..., None], colorize(disp, invalid=disp <= 0), image // 2)
    write_image(png, np.concatenate([image, over], axis=0))


OUTPUTS = (
    Output("predictions", "predictions/{item}.npz", "npz", required=False,
           description="disparity (H, W) float32 on the masks, instance uint16, points (N, 3) rect, point_line"),
    Output("instances", "instances.parquet", "table", description="per instance: status, points, disparity, depth"),
    Output("frames", "frames.parquet", "table", description="per frame: instances, RoIs, points, seconds"),
)


STAGE = Stage(
    name="predict-idisp",
    section="predict_idisp",
    params_cls=PredictIDispParams,
    code_version=CODE_VERSION,
    upstream=("dataset", "render-pseudo-gt", "train-idisp"),
    outputs=OUTPUTS,
    items=_items,
    process=_process,
    finalize=_finalize,
    preview=_preview,
    chunk_size=25,
    # the pseudo-GT's pairs are its own geometry: no offset prior moves them
    unversioned=("batch_size", "offset_prior", "offset_switch", "offset_min_pixels"),
    description="iDispNet instance disparity -> full-frame disparity on masks -> instance point clouds.",
)

DETECTED_STAGE_NAME = "predict-idisp-detected"

DETECTED_STAGE = Stage(
    name=DETECTED_STAGE_NAME,
    section="predict_idisp",
    params_cls=PredictIDispParams,
    code_version=DETECTED_CODE_VERSION,
    upstream=("dataset", "predict-2d", "train-idisp", "init-disparity"),
    outputs=OUTPUTS,
    reads=("detected_rois",),
    items=_items,
    process=_process_detected,
    finalize=partial(_finalize, detected=True),
    preview=_preview,
    chunk_size=25,
    unversioned=("batch_size",),
    description="iDispNet on predict-2d's detected RoIs and masks -> instance point clouds (what inference has).",
)

# Table 1's Ours (vob) row: the same detections, through the iDispNet trained on the LiDAR-fitted pseudo-GT.
DETECTED_VOB_STAGE = dataclasses.replace(
    DETECTED_STAGE, name="predict-idisp-detected-vob", upstream=("dataset", "predict-2d", "train-idisp-vob", "init-disparity"),
    inputs_as={"train-idisp-vob": "train-idisp"},
    description="predict-idisp-detected with train-idisp-vob's iDispNet (Table 1's Ours (vob) row).")
