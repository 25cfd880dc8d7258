"""``predict-box3d``: the trained 3D detector on predict-idisp's instance clouds of the ``splits``
named -> KITTI 3D detections.

Each instance with at least ``min_points`` points is canonicalised, ``[box3d] num_points`` of its
points are drawn ``draws`` times (generators seeded by the frame, the line and the draw, so reruns
and any chunking give the same bytes), every second draw mirrored about the centroid ray's plane,
and the network's refined boxes are averaged and decoded back to the rect frame. The detection's
score is ``score_2d x predicted 3D IoU`` (the draws' mean); on these oracle RoIs (pseudo-GT boxes
and masks) the 2D score is 1 and the 2D box is the pseudo-GT's left box. An instance with fewer
points gets the status
``too_few_points`` and no box (the car counts as missed: a guessed box would hide the failure).

The same stage on the detected RoIs' clouds (``predict-box3d-detected``, ``-sgbm``, ``-exact``, each
with the train-box3d of its clouds; ``-fullframe`` with ``-sgbm``'s detector, see ``CLOUDS_OF``): the instances are detections, the 2D score and box are
predict-2d's (carried by the cloud stage's instance table), and a frame the cloud stage could not
make (a missing right image, no disparity map) keeps its status in ``frames.parquet`` with an empty
label file, so the devkit counts its cars as missed.

Output: ``label_2/<image_id>.txt`` (KITTI's result format, ``alpha`` from the box, score last; an
empty file for a frame without an instance), ``boxes.parquet`` (per instance: status, points, the
box, the predicted IoU, the score) and ``frames.parquet``.
"""
from __future__ import annotations

import time
import zlib
from collections import Counter
from dataclasses import dataclass
from functools import partial

import numpy as np
import pyarrow as pa

from fileio.arrays import write_table
from fileio.atomic import atomic_write_text
from kitti.formats import LabelRecord, format_label_line
from kitti.geometry import alpha_from_ry
from kitti.instances import box2d_columns
from pipeline.catalog import Artifact, Output
from pipeline.stage import Stage, StageContext
from readers.outputs import (
    BOX_COLUMNS,
    box3d_frame_preview,
    cached_box3d,
    image_ids_of_splits,
    instance_clouds,
    pseudo_gt_instances,
)

CODE_VERSION = 3
BOXES_SCHEMA = pa.schema([("image_id", pa.string()), ("line", pa.int64()), ("points", pa.int64()),
                          ("status", pa.string()), ("score", pa.float64()), ("predicted_iou", pa.float64())]
                         + [(k, pa.float64()) for k in BOX_COLUMNS])


@dataclass(frozen=True)
class PredictBox3DParams:
    splits: tuple[str, ...]
    min_points: int  # an instance with fewer points gets no box (status too_few_points)
    # torch's intra-op threads per worker process (versioned: the boxes' bytes depend on it)
    threads: int
    batch_size: int  # instances per forward pass (not versioned: each instance samples alone)
    # point draws per instance, every second one mirrored, their boxes averaged (networks.cloud_data)
    draws: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "splits", tuple(self.splits))
        if not self.splits or min(self.threads, self.batch_size, self.min_points, self.draws) < 1:
            raise ValueError("splits must be named; threads, batch_size, min_points and draws >= 1")


def _items(ctx: StageContext) -> list[str]:
    return image_ids_of_splits(ctx.inputs["dataset"], ctx.params.splits)


def instance_seed(image_id: str, line: int) -> int:
    """A stable per-instance seed (crc32, not hash(): Python salts str hashes per process)."""
    return zlib.crc32(f"{image_id}:{line}".encode())


def _process(ctx: StageContext, ids: list[str], clouds: str, trained: str, oracle: bool) -> list[dict]:
    from networks.training import fixed_threads

    with fixed_threads(ctx.params.threads):
        return _predict(ctx, ids, clouds, trained, oracle)


def _oracle_detections(ctx: StageContext, clouds: Artifact, ids: list[str]) -> tuple[dict, dict]:
    """(frame -> {line: (2D score, left box)}, frame -> (status, reason)) of the oracle RoIs: a
    2D score of 1 and the pseudo-GT's left box."""
    lines_of: dict[str, dict] = {}
    for r in clouds.rows("instances", filters=[("image_id", "in", list(ids))]):
        lines_of.setdefault(r["image_id"], {})[int(r["line"])] = (1.0, None)
    pgt = pseudo_gt_instances(ctx.inputs["render-pseudo-gt"])
    for image_id, lines in lines_of.items():
        table = pgt.get(image_id)
        if table is not None:
            for line, box in zip(table["line"], table.box2d("left")):
                if int(line) in lines:
                    lines[int(line)] = (1.0, box)
    return lines_of, {}


def _detected(clouds: Artifact, ids: list[str]) -> tuple[dict, dict]:
    """The same from a detected-RoI cloud stage's tables: predict-2d's scores and left boxes."""
    lines_of: dict[str, dict] = {}
    for r in clouds.rows("instances", filters=[("image_id", "in", list(ids))]):
        box = [r[k] for k in box2d_columns("left")]
        lines_of.setdefault(r["image_id"], {})[int(r["line"])] = (float(r["score_2d"]), box)
    status = {r["image_id"]: (r["status"], r["reason"])
              for r in clouds.rows("frames", filters=[("image_id", "in", list(ids))])}
    return lines_of, status


def frame_boxes(net, image_id: str, detections: dict[int, tuple], clouds: dict[int, np.ndarray], min_points: int,
                batch_size: int, draws: int) -> tuple[list[dict], list[LabelRecord]]:
    """One frame's 3D boxes: ``detections`` maps line -> (2D score, left box or None), ``clouds``
    line -> points (M, 3) rect. Returns a row per detection (status, points, box, predicted IoU,
    score = 2D score x predicted IoU) and the KITTI records of those with a box, by line. ``draws``:
    see :func:`networks.cloud_data.predict_boxes`."""
    from networks.cloud_data import predict_boxes

    rows, usable = [], []
    for line in sorted(detections):
        cloud = clouds.get(line, np.zeros((0, 3)))
        row = {"image_id": image_id, "line": line, "points": len(cloud), "status": "ok", "score": np.nan,
               "predicted_iou": np.nan, **{k: np.nan for k in BOX_COLUMNS}}
        if not len(cloud):
            row["status"] = "not_predicted"
        elif len(cloud) < min_points:
            row["status"] = "too_few_points"
        else:
            usable.append((row, cloud))
        rows.append(row)
    seeds = [instance_seed(image_id, r["line"]) for r, _ in usable]
    boxes, ious = predict_boxes(net, [c for _, c in usable], seeds, batch_size, draws)
    records = []
    for (row, _), box, iou in zip(usable, boxes, ious):
        score_2d, bbox = detections[row["line"]]
        score = score_2d * float(iou)
        row.update(score=score, predicted_iou=float(iou), **dict(zip(BOX_COLUMNS, map(float, box))))
        bbox = tuple(map(float, bbox)) if bbox is not None and np.all(np.isfinite(bbox)) else (-1.0,) * 4
        alpha = float(alpha_from_ry(box[6], box[0], box[2]))
        records.append(LabelRecord("Car", -1.0, -1, alpha, bbox, tuple(map(float, box[3:6])),
                                   tuple(map(float, box[:3])), float(box[6]), score))
    return rows, records


def label_text(records: list[LabelRecord]) -> str:
    """KITTI result lines, one per record (empty for none)."""
    return "".join(format_label_line(r) + "\n" for r in records)


def _predict(ctx: StageContext, ids: list[str], clouds: str, trained: str, oracle: bool) -> list[dict]:
    p: PredictBox3DParams = ctx.params
    _, net = cached_box3d(ctx.inputs[trained])
    predictions = ctx.inputs[clouds]
    detections, frame_status = _oracle_detections(ctx, predictions, ids) if oracle else _detected(predictions, ids)
    rows = []
    for image_id in ids:
        t0 = time.perf_counter()
        status, reason = frame_status.get(image_id, ("ok", ""))
        if not oracle and image_id not in frame_status:
            status, reason = "not_predicted", f"{predictions.ref} has no row for this frame"
        if status != "ok":
            atomic_write_text(ctx.output("label_2", image_id), "")
            rows.append({"image_id": image_id, "status": status, "reason": reason, "instances": 0, "boxes": 0,
                         "seconds": round(time.perf_counter() - t0, 4), "instance_rows": []})
            continue
        mine = detections.get(image_id, {})
        clouds_of = instance_clouds(predictions, image_id) if mine else {}
        inst_rows, records = frame_boxes(net, image_id, mine, clouds_of, p.min_points, p.batch_size, p.draws)
        atomic_write_text(ctx.output("label_2", image_id), label_text(records))
        rows.append({"image_id": image_id, "status": "ok", "reason": "", "instances": len(inst_rows),
                     "boxes": len(records),
                     "seconds": round(time.perf_counter() - t0, 4), "instance_rows": inst_rows})
    return rows


def _finalize(ctx: StageContext, rows: list[dict]) -> dict:
    rows = sorted(rows, key=lambda r: r["image_id"])
    instances = [i for r in rows for i in r["instance_rows"]]
    write_table(ctx.output("boxes"), [{k: i[k] for k in BOXES_SCHEMA.names} for i in instances], schema=BOXES_SCHEMA)
    write_table(ctx.output("frames"), [{k: v for k, v in r.items() if k != "instance_rows"} for r in rows])
    seconds = sum(r["seconds"] for r in rows)
    return {"frames": dict(sorted(Counter(r["status"] for r in rows).items())),
            "instances": dict(sorted(Counter(i["status"] for i in instances).items())),
            "seconds_per_frame": round(seconds / len(rows), 4) if rows else None, "threads": ctx.params.threads}


OUTPUTS = (
    Output("label_2", "label_2/{item}.txt", "kitti",
           description="KITTI 3D detections (Car, 2D box, dims, location, ry, score): what evaluate-kitti scores"),
    Output("boxes", "boxes.parquet", "table",
           description="per instance: image_id, line, status, points, box (x y z h w l ry), predicted IoU, score"),
    Output("frames", "frames.parquet", "table", description="per frame: instances, boxes, seconds"),
)


def box3d_prediction(name: str, clouds: str, trained: str, oracle: bool, description: str) -> Stage:
    """The predict-box3d stage on the clouds of stage ``clouds`` with the detector of ``trained``;
    ``oracle``: the clouds come from pseudo-GT RoIs (2D score 1, render-pseudo-gt's left box), not
    from predict-2d's detections (their score and left box are in the clouds' instance table)."""
    return Stage(
        name=name,
        section="predict_box3d",
        params_cls=PredictBox3DParams,
        code_version=CODE_VERSION,
        upstream=("dataset", "render-pseudo-gt", clouds, trained) if oracle else ("dataset", clouds, trained),
        outputs=OUTPUTS,
        items=_items,
        process=partial(_process, clouds=clouds, trained=trained, oracle=oracle),
        finalize=_finalize,
        preview=partial(box3d_frame_preview, clouds=clouds),
        chunk_size=25,
        unversioned=("batch_size",),
        description=description,
    )


# Each prediction stage: (its clouds, its detector). Table 1's rows are these stages. The
# full-frame network's clouds borrow the SGBM row's detector: training one on its own clouds needs
# the network on every train frame (about 12 minutes more on 2 cores), so its row is the
# Pseudo-LiDAR detector fed the network's disparity instead of SGBM's.
CLOUDS_OF = {"predict-box3d": "predict-idisp", "predict-box3d-detected": "predict-idisp-detected",
             "predict-box3d-sgbm": "clouds-sgbm", "predict-box3d-fullframe": "clouds-fullframe",
             "predict-box3d-exact": "clouds-exact", "predict-box3d-vob": "predict-idisp-detected-vob"}
TRAINED_BY = {"predict-box3d": "train-box3d", "predict-box3d-detected": "train-box3d-detected",
              "predict-box3d-sgbm": "train-box3d-sgbm", "predict-box3d-fullframe": "train-box3d-sgbm",
              "predict-box3d-exact": "train-box3d-exact", "predict-box3d-vob": "train-box3d-vob"}
STAGES = tuple(box3d_prediction(name, CLOUDS_OF[name], TRAINED_BY[name], name == "predict-box3d",
                                f"3D boxes from {CLOUDS_OF[name]}'s instance clouds (detector: {TRAINED_BY[name]}).")
               for name in CLOUDS_OF)
STAGE = STAGES[0]
