"""``predict-box3d``: the trained 3D detector on predict-idisp's instance clouds of the ``splits``
named -> KITTI 3D detections.

Each instance with at least ``min_points`` points is canonicalised, ``[box3d] num_points`` of its
points are drawn (a generator seeded by the frame and the line, so reruns and any chunking give the
same bytes) and the network's refined box is decoded back to the rect frame. The detection's score
is ``score_2d x predicted 3D IoU``; on these oracle RoIs (pseudo-GT boxes and masks) the 2D score is
1 and the 2D box is the pseudo-GT's left box. An instance with fewer points gets the status
``too_few_points`` and no box (the car counts as missed: a guessed box would hide the failure).

Output: ``label_2/<image_id>.txt`` (KITTI's result format, ``alpha`` from the box, score last; an
empty file for a frame without an instance), ``boxes.parquet`` (per instance: status, points, the
box, the predicted IoU, the score) and ``frames.parquet``.
"""
from __future__ import annotations

import time
import zlib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fileio.arrays import write_table
from fileio.atomic import atomic_write_text
from kitti.formats import KittiLayout, LabelRecord, format_label_line, read_calib, read_image, read_label
from kitti.geometry import Boxes3D, alpha_from_ry
from networks.cloud_data import predict_boxes
from networks.training import fixed_threads
from pipeline.catalog import Artifact, Output
from pipeline.stage import Stage, StageContext
from readers.outputs import cached_box3d, image_ids_of_splits, instance_clouds, kitti_root, pseudo_gt_instances
from viz.previews import detections_3d_frame

CODE_VERSION = 1
BOX_COLUMNS = ("x", "y", "z", "h", "w", "l", "ry")


@dataclass(frozen=True)
class PredictBox3DParams:
    splits: tuple[str, ...]
    min_points: int  # an instance with fewer points gets no box (status too_few_points)
    # torch's intra-op threads per worker process (versioned: the boxes' bytes depend on it)
    threads: int
    batch_size: int  # instances per forward pass (not versioned: each instance samples alone)

    def __post_init__(self) -> None:
        object.__setattr__(self, "splits", tuple(self.splits))
        if not self.splits or self.threads < 1 or self.batch_size < 1 or self.min_points < 1:
            raise ValueError("splits must be named; threads, batch_size and min_points >= 1")


def _items(ctx: StageContext) -> list[str]:
    return image_ids_of_splits(ctx.inputs["dataset"], ctx.params.splits)


def instance_seed(image_id: str, line: int) -> int:
    """A stable per-instance seed (crc32, not hash(): Python salts str hashes per process)."""
    return zlib.crc32(f"{image_id}:{line}".encode())


def _process(ctx: StageContext, ids: list[str]) -> list[dict]:
    with fixed_threads(ctx.params.threads):
        return _predict(ctx, ids)


def _predict(ctx: StageContext, ids: list[str]) -> list[dict]:
    p: PredictBox3DParams = ctx.params
    _, net = cached_box3d(ctx.inputs["train-box3d"])
    predictions = ctx.inputs["predict-idisp"]
    lines_of: dict[str, set[int]] = {}
    for r in predictions.rows("instances", filters=[("image_id", "in", list(ids))]):
        lines_of.setdefault(r["image_id"], set()).add(int(r["line"]))
    pgt = pseudo_gt_instances(ctx.inputs["render-pseudo-gt"])
    rows = []
    for image_id in ids:
        t0 = time.perf_counter()
        clouds = instance_clouds(predictions, image_id)
        table = pgt.get(image_id)
        left_of = ({int(line): box for line, box in zip(table["line"], table.box2d("left"))}
                   if table is not None else {})
        lines = sorted(lines_of.get(image_id, ()))
        inst_rows, usable = [], []
        for line in lines:
            cloud = clouds.get(line, np.zeros((0, 3)))
            row = {"image_id": image_id, "line": line, "points": len(cloud), "status": "ok", "score": np.nan,
                   "predicted_iou": np.nan, **{k: np.nan for k in BOX_COLUMNS}}
            if not len(cloud):
                row["status"] = "not_predicted"
            elif len(cloud) < p.min_points:
                row["status"] = "too_few_points"
            else:
                usable.append((row, cloud))
            inst_rows.append(row)
        seeds = [instance_seed(image_id, r["line"]) for r, _ in usable]
        boxes, ious = predict_boxes(net, [c for _, c in usable], seeds, p.batch_size)
        records = []
        for (row, _), box, iou in zip(usable, boxes, ious):
            score = 1.0 * float(iou)  # oracle RoIs: a 2D score of 1
            row.update(score=score, predicted_iou=float(iou), **dict(zip(BOX_COLUMNS, map(float, box))))
            bbox = left_of.get(row["line"])
            bbox = tuple(map(float, bbox)) if bbox is not None and np.all(np.isfinite(bbox)) else (-1.0,) * 4
            alpha = float(alpha_from_ry(box[6], box[0], box[2]))
            records.append(LabelRecord("Car", -1.0, -1, alpha, bbox, tuple(map(float, box[3:6])),
                                       tuple(map(float, box[:3])), float(box[6]), score))
        atomic_write_text(ctx.output("label_2", image_id), "".join(format_label_line(r) + "\n" for r in records))
        rows.append({"image_id": image_id, "instances": len(inst_rows), "boxes": len(records),
                     "seconds": round(time.perf_counter() - t0, 4), "instance_rows": inst_rows})
    return rows


def _preview(predicted: Artifact, png: Path, item: str | None = None, instance: str | None = None) -> None:
    """The frame's GT and predicted 3D boxes on the left image and in a bird's-eye view with its
    instance points (a preview for a person: it reads the labels, the stage never does)."""
    frames = predicted.rows("frames")
    if item is None:
        if not frames:
            raise ValueError(f"{predicted.ref}: no frame was predicted")
        item = max(frames, key=lambda f: (f["boxes"], f["image_id"]))["image_id"]
    elif item not in {f["image_id"] for f in frames}:
        raise ValueError(f"{predicted.ref}: no frame {item!r}")
    layout = KittiLayout(kitti_root(predicted.input("dataset")))
    labels = read_label(layout.label_2(item)) if layout.label_2(item).exists() else []
    gt = Boxes3D.from_labels([r for r in labels if r.type == "Car"]).array
    rows = [r for r in predicted.rows("boxes", filters=[("image_id", "=", item)]) if r["status"] == "ok"]
    pred = np.array([[r[k] for k in BOX_COLUMNS] for r in rows], float).reshape(-1, 7)
    clouds = instance_clouds(predicted.input("predict-idisp"), item)
    points = np.concatenate(list(clouds.values())) if clouds else np.zeros((0, 3))
    detections_3d_frame(read_image(layout.image_2(item)), read_calib(layout.calib(item)), item, gt,
                        pred, np.array([r["score"] for r in rows], float), points, png)


def _finalize(ctx: StageContext, rows: list[dict]) -> dict:
    rows = sorted(rows, key=lambda r: r["image_id"])
    instances = [i for r in rows for i in r["instance_rows"]]
    write_table(ctx.output("boxes"), instances)
    write_table(ctx.output("frames"), [{k: v for k, v in r.items() if k != "instance_rows"} for r in rows])
    seconds = sum(r["seconds"] for r in rows)
    return {"frames": len(rows), "instances": dict(sorted(Counter(i["status"] for i in instances).items())),
            "seconds_per_frame": round(seconds / len(rows), 4) if rows else None, "threads": ctx.params.threads}


OUTPUTS = (
    Output("label_2", "label_2/{item}.txt", "kitti",
           description="KITTI 3D detections (Car, 2D box, dims, location, ry, score): what evaluate-kitti scores"),
    Output("boxes", "boxes.parquet", "table",
           description="per instance: image_id, line, status, points, box (x y z h w l ry), predicted IoU, score"),
    Output("frames", "frames.parquet", "table", description="per frame: instances, boxes, seconds"),
)


STAGE = Stage(
    name="predict-box3d",
    section="predict_box3d",
    params_cls=PredictBox3DParams,
    code_version=CODE_VERSION,
    upstream=("dataset", "render-pseudo-gt", "predict-idisp", "train-box3d"),
    outputs=OUTPUTS,
    items=_items,
    process=_process,
    finalize=_finalize,
    preview=_preview,
    chunk_size=25,
    unversioned=("batch_size",),
    description="3D boxes from instance clouds: the 3D detector on predict-idisp's clouds, KITTI label files.",
)
