"""``train-box3d``: the 3D detector (``networks.box3d``) trained on the ``train`` split's instance
clouds, with targets from ``label_2``.

The clouds are predict-idisp's: iDispNet's disparity on each pseudo-GT RoI and mask, back-projected
(the oracle-RoI row of the paper's tables; the clouds of detected RoIs come with the detected-RoI
stage). Each instance is a labelled car (its ``label_2`` line), so its target is that line's box.

Every train instance gets a row in ``instances.parquet``: ``ok``, ``too_few_points`` (fewer than
``min_points``: left out, as at inference), ``not_predicted`` (predict-idisp gave it no point) or
``not_a_car`` (the line is no Car in ``label_2``: the label was edited after the pseudo-GT). The val
split's ``ok`` instances give the validation figures (mean 3D IoU, share at >= 0.7).

The same stage, named for its clouds, trains one detector per Table 1 row on the detected RoIs
(``train-box3d-detected`` on predict-idisp-detected, ``train-box3d-sgbm`` on clouds-sgbm,
``train-box3d-exact`` on clouds-exact): the same ``[train_box3d]`` recipe for every method. There an
instance is a detection, and its target is the free ``label_2`` Car its left box overlaps most at
2D IoU >= ``[detected_rois] match_iou`` (best score first); a detection without one is
``unmatched`` and left out (a false positive: its score at inference is its 2D score x the
predicted IoU, and no negative trains the IoU head yet).

Training is the loop the other networks have (``networks.training``): resumable atomic
checkpoints, tqdm, ``log.parquet`` with each loss term, ``torchrun`` for ``training.nproc > 1``.

Output: ``checkpoints/step_*.pt``, ``network.json`` (``[box3d]``), ``log.parquet``, ``instances.parquet``.
"""
from __future__ import annotations

import dataclasses
import json
import time
from collections import Counter
from dataclasses import dataclass
from functools import partial
from typing import TYPE_CHECKING

import numpy as np

from fileio.arrays import write_table
from fileio.atomic import atomic_write_text
from kitti.box_iou import greedy_assign, iou_2d
from kitti.formats import KittiLayout, read_label
from kitti.geometry import Boxes3D
from kitti.instances import box2d_columns
from networks.configs import Box3DConfig
from pipeline.catalog import Artifact, Output
from pipeline.stage import Stage, StageContext
from readers.outputs import frames_of_split, instance_clouds, kitti_root, training_preview
from readers.sections import DetectedRoIParams, TrainingParams

if TYPE_CHECKING:  # torch is imported when the stage runs, not when the registry loads
    from networks.cloud_data import CloudSet

CODE_VERSION = 1


@dataclass(frozen=True)
class TrainBox3DParams:
    """``[train_box3d]``; the architecture is ``[box3d]``; processes, threads, seed and checkpointing
    come from ``[training]``, the optimiser's rates from here."""

    steps: int
    batch_size: int  # instances per step (global: split across training.nproc processes)
    optimizer: str  # "adamw" or "sgd" (momentum 0.9)
    lr: float
    warmup_steps: int
    weight_decay: float
    min_lr_ratio: float
    min_points: int  # instances with fewer points are left out (and get no box at inference)
    flip: bool  # mirror augmentation about the centroid ray's vertical plane
    val_every: int

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.min_points < 1:
            raise ValueError("steps, batch_size and min_points must be >= 1")
        if self.optimizer not in ("adamw", "sgd"):
            raise ValueError(f"optimizer must be 'adamw' or 'sgd', got {self.optimizer!r}")


def labelled_clouds(dataset: Artifact, predictions: Artifact, frames: list[dict], min_points: int,
                    split: str) -> tuple[CloudSet, list[dict]]:
    """The ``ok`` instances of ``frames`` as a CloudSet with their label boxes, and a row per instance."""
    from networks.cloud_data import build_cloud_set

    layout = KittiLayout(kitti_root(dataset))
    lines_of: dict[str, list[int]] = {}
    for r in predictions.rows("instances"):
        lines_of.setdefault(r["image_id"], []).append(int(r["line"]))
    clouds, boxes, rows = [], [], []
    for f in frames:
        image_id = f["image_id"]
        mine = sorted(lines_of.get(image_id, []))
        if not mine:
            continue
        labels = read_label(layout.label_2(image_id))
        points = instance_clouds(predictions, image_id)
        for line in mine:
            cloud = points.get(line, np.zeros((0, 3)))
            row = {"image_id": image_id, "line": line, "split": split, "points": len(cloud), "status": "ok"}
            rows.append(row)
            if not len(cloud):
                row["status"] = "not_predicted"
            elif len(cloud) < min_points:
                row["status"] = "too_few_points"
            elif line > len(labels) or labels[line - 1].type != "Car":
                row["status"] = "not_a_car"
            else:
                clouds.append(cloud)
                boxes.append(Boxes3D.from_labels([labels[line - 1]]).array[0])
    return build_cloud_set(clouds, boxes), rows


def matched_clouds(dataset: Artifact, clouds: Artifact, frames: list[dict], min_points: int, split: str,
                   match_iou: float) -> tuple[CloudSet, list[dict]]:
    """The ``ok`` detected instances of ``frames`` matched to a ``label_2`` Car (2D IoU of the left
    boxes >= ``match_iou``, greedy by 2D score) as a CloudSet with those cars' boxes, and a row per
    detection (``unmatched``: no car left to match)."""
    from networks.cloud_data import build_cloud_set

    layout = KittiLayout(kitti_root(dataset))
    dets_of: dict[str, list[dict]] = {}
    for r in clouds.rows("instances"):
        dets_of.setdefault(r["image_id"], []).append(r)
    cloud_list, boxes, rows = [], [], []
    for f in frames:
        image_id = f["image_id"]
        dets = sorted(dets_of.get(image_id, []), key=lambda r: r["line"])
        if not dets:
            continue
        cars = [rec for rec in read_label(layout.label_2(image_id)) if rec.type == "Car"]
        left = np.array([[d[k] for k in box2d_columns("left")] for d in dets], float)
        target = greedy_assign(iou_2d(left, np.array([c.bbox for c in cars], float).reshape(-1, 4)),
                               np.array([d["score_2d"] for d in dets], float), match_iou)
        points = instance_clouds(clouds, image_id)
        for d, t in zip(dets, target):
            cloud = points.get(int(d["line"]), np.zeros((0, 3)))
            row = {"image_id": image_id, "line": int(d["line"]), "split": split, "points": len(cloud), "status": "ok"}
            rows.append(row)
            if not len(cloud):
                row["status"] = "not_predicted"
            elif len(cloud) < min_points:
                row["status"] = "too_few_points"
            elif t < 0:
                row["status"] = "unmatched"
            else:
                cloud_list.append(cloud)
                boxes.append(Boxes3D.from_labels([cars[t]]).array[0])
    return build_cloud_set(cloud_list, boxes), rows


def _run(ctx: StageContext, clouds: str, targets: str) -> dict:
    from networks.tasks import Box3DTask, launch

    t0 = time.perf_counter()
    p: TrainBox3DParams = ctx.params
    training: TrainingParams = ctx.extra["training"]
    config: Box3DConfig = ctx.extra["box3d"]
    optimiser = dataclasses.replace(training, lr=p.lr, warmup_steps=p.warmup_steps, weight_decay=p.weight_decay,
                                    min_lr_ratio=p.min_lr_ratio)
    schedule = dataclasses.replace(optimiser.schedule(p.steps, p.batch_size, val_every=p.val_every),
                                   optimizer=p.optimizer)
    dataset, predictions = ctx.inputs["dataset"], ctx.inputs[clouds]
    if targets == "label_line":
        collect = labelled_clouds
    else:
        rois: DetectedRoIParams = ctx.extra["detected_rois"]
        collect = partial(matched_clouds, match_iou=rois.match_iou)
    train_set, train_rows = collect(dataset, predictions, frames_of_split(dataset, "train"), p.min_points, "train")
    val_set, val_rows = collect(dataset, predictions, frames_of_split(dataset, "val"), p.min_points, "val")
    rows = train_rows + val_rows
    write_table(ctx.output("instances"), rows)
    if not len(train_set):
        raise ValueError(f"no usable train instance ({len(train_rows)} in the split; see {ctx.output('instances')})")
    atomic_write_text(ctx.output("network"), json.dumps(dataclasses.asdict(config), indent=1))
    prep = time.perf_counter() - t0
    result = launch(Box3DTask(config, train_set, val_set, p.flip), schedule, ctx.workdir, training.nproc,
                    description=ctx.stage, threads=training.threads)
    return {"instances": {split: dict(sorted(Counter(r["status"] for r in rows if r["split"] == split).items()))
                          for split in ("train", "val")},
            "prepare_seconds": round(prep, 2),
            "iterations_per_second": round(result["steps"] / max(result["seconds"], 1e-9), 4)
            if not result.get("resumed_from") else None, **result}


OUTPUTS = (
    Output("checkpoints", "checkpoints/", "checkpoints",
           description="step_*.pt, the newest keep_checkpoints; the last is the model predict-box3d loads"),
    Output("network", "network.json", "json", description="the architecture ([box3d], networks.box3d)"),
    Output("log", "log.parquet", "table", description="total and per-term losses, val 3D IoU per logged step"),
    Output("instances", "instances.parquet", "table",
           description="per train and val instance: image_id, line, split, points, status"),
    Output("torchrun_spec", "spec.json", "json", required=False, description="the torchrun job (nproc > 1)"),
    Output("torchrun_result", "result.json", "json", required=False, description="rank 0's summary (nproc > 1)"),
)


def box3d_training(name: str, clouds: str, targets: str, description: str) -> Stage:
    """The train-box3d stage on the clouds of stage ``clouds``; ``targets``: "label_line" (each
    instance is a label line, the oracle RoIs) or "matched" (detections matched by 2D IoU)."""
    if targets not in ("label_line", "matched"):
        raise ValueError(f"targets must be label_line or matched, got {targets!r}")
    return Stage(
        name=name,
        section="train_box3d",
        params_cls=TrainBox3DParams,
        code_version=CODE_VERSION,
        upstream=("dataset", clouds),
        outputs=OUTPUTS,
        reads=("box3d", "training") + (("detected_rois",) if targets == "matched" else ()),
        run=partial(_run, clouds=clouds, targets=targets),
        preview=training_preview,
        unversioned=("val_every",),
        description=description,
    )


STAGE = box3d_training("train-box3d", "predict-idisp", "label_line",
                       "3D detector (F-PointNet-like estimator + canonical refinement) on the oracle-RoI clouds.")
DETECTED_STAGE = box3d_training("train-box3d-detected", "predict-idisp-detected", "matched",
                                "The 3D detector on iDispNet's clouds of the detected RoIs (targets by 2D IoU).")
SGBM_STAGE = box3d_training("train-box3d-sgbm", "clouds-sgbm", "matched",
                            "The 3D detector on the SGBM (Pseudo-LiDAR) clouds of the detected masks.")
VOB_STAGE = box3d_training("train-box3d-vob", "predict-idisp-detected-vob", "matched",
                           "The 3D detector on the vob iDispNet's clouds of the detected RoIs (Table 1's Ours (vob)).")
EXACT_STAGE = box3d_training("train-box3d-exact", "clouds-exact", "matched",
                             "The 3D detector on the exact-disparity (oracle) clouds of the detected masks.")
