"""``train-idisp``: iDispNet (paper §3.2) trained on the pseudo-GT's instance disparity.

The samples are the stereo RoIs of every rendered instance of the dataset's ``train`` frames
(``networks.instance_data.build_roi_set``: amodal left box and right box from render-pseudo-gt,
crop-and-align of paper eqs. 2-4, targets on the rendered mask); a fixed subset of the ``val``
frames' RoIs measures the validation EPE in image pixels. Every instance gets a row in
``rois.parquet`` with its status (``ok``, ``empty_mask``, ``bad_box`` with the box, ``out_of_range``).

Training (``networks.training``): AdamW with the paper's weight decay 0.01, linear warm-up then
cosine decay, checkpoints every ``checkpoint_every`` steps (atomic; a killed run resumes from the
newest, and ends with the planned number of steps), a tqdm bar with the loss, ``log.parquet`` with
the losses, learning rates and validation EPE. ``nproc > 1`` runs the same training under
``torchrun`` with DistributedDataParallel (gloo on CPU, NCCL on GPU); the batch is global.

Output: ``checkpoints/step_*.pt`` (the newest ``keep_checkpoints``; the last is the model
predict-idisp loads), ``network.json`` (the architecture), ``log.parquet``, ``rois.parquet``.
"""
from __future__ import annotations

import dataclasses
import json
import time
import zlib
from collections import Counter
from dataclasses import dataclass

import numpy as np

from fileio.arrays import write_table
from fileio.atomic import atomic_write_text
from kitti.formats import KittiLayout, read_image
from networks.configs import IDispNetConfig
from pipeline.catalog import Artifact, Output
from pipeline.stage import Stage, StageContext
from readers.outputs import frames_of_split, kitti_root, load_pseudo_gt, pseudo_gt_instances, training_preview
from readers.sections import TRAINING_OUTPUTS, TrainingParams

CODE_VERSION = 3  # 3: channels-last 3D layers and separable trilinear upsampling (new weights bytes)


@dataclass(frozen=True)
class TrainIDispParams:
    """``[train_idisp]``; the architecture is ``[idispnet]``, the optimiser ``[training]``."""

    steps: int
    batch_size: int  # global: split across training.nproc processes
    val_rois: int  # RoIs of the val split used for the validation EPE (the first ones, in frame order)
    max_out_of_range: float  # an instance with more of its mask outside the disparity range is left out
    val_every: int  # steps between validations (reporting only: not in the version id)
    roi_jitter: float  # std of each box edge's move, as a share of the box's width / height (0 = off)
    jitter_copies: int  # moved copies of each train RoI beside the exact one (0 with roi_jitter 0)

    def __post_init__(self) -> None:
        if not 0 <= self.roi_jitter < 0.5 or self.jitter_copies < 0:
            raise ValueError("roi_jitter must be in [0, 0.5) and jitter_copies >= 0")
        if (self.roi_jitter > 0) != (self.jitter_copies > 0):
            raise ValueError("roi_jitter and jitter_copies must be both 0 or both > 0")
        if self.steps < 1 or self.batch_size < 1 or self.val_every < 0:
            raise ValueError("steps and batch_size must be >= 1, val_every >= 0")
        if self.val_rois < 0 or not 0 <= self.max_out_of_range <= 1:
            raise ValueError("val_rois must be >= 0 and max_out_of_range in [0, 1]")


def roi_samples(dataset: Artifact, render: Artifact, frames: list[dict], size: int,
                disparity_range: tuple[int, int], max_out_of_range: float, limit: int | None = None,
                jitter: float = 0.0, copies: int = 0, seed: int = 0):
    """The RoI samples and status rows of some frames (``limit``: stop once that many samples).
    A frame without a right image gives its instances the status ``no_right_image``.

    ``copies`` > 0 adds that many samples per instance with the RoI pair moved
    (``jitter_roi_boxes``, std ``jitter``), drawn from a generator seeded by ``seed``, the frame
    and the copy, so that a frame's samples do not depend on which other frames are read. Every
    sample has a status row; ``copy`` is 0 for the exact pair."""
    from networks.instance_data import RoISet, build_roi_set, jitter_roi_boxes

    layout = KittiLayout(kitti_root(dataset))
    by_frame = pseudo_gt_instances(render)
    parts, rows, n = [], [], 0
    for f in frames:
        instances = by_frame.get(f["image_id"], [])
        if not instances:
            continue
        if not f["has_image_3"]:
            rows.extend({"image_id": f["image_id"], "line": int(r["line"]), "split": f["split"],
                         "status": "no_right_image", "reason": f"{layout.image_3(f['image_id'])}: no right image"}
                        for r in instances)
            continue
        disparity, instance_map = load_pseudo_gt(render, f["image_id"])
        left, right = read_image(layout.image_2(f["image_id"])), read_image(layout.image_3(f["image_id"]))
        for copy in range(copies + 1):
            pairs = instances
            if copy:
                rng = np.random.default_rng([seed, zlib.crc32(f["image_id"].encode()), copy])
                pairs = jitter_roi_boxes(instances, jitter, rng)
            samples, status = build_roi_set(left, right, disparity, instance_map, pairs, size, disparity_range,
                                            max_out_of_range)
            parts.append(samples)
            rows.extend({**r, "split": f["split"], "copy": copy} for r in status)
            n += len(samples)
        if limit is not None and n >= limit:
            break
    merged = RoISet.concat(parts, size)
    return (merged.first(limit) if limit is not None else merged), rows


ROI_COLUMNS = ("image_id", "line", "split", "copy", "status", "reason", "offset", "roi_width", "roi_height", "mask_pixels",
               "target_pixels", "out_of_range")


def _run(ctx: StageContext) -> dict:
    from networks.tasks import RoITask, launch

    t0 = time.perf_counter()
    p: TrainIDispParams = ctx.params
    training: TrainingParams = ctx.extra["training"]
    config: IDispNetConfig = ctx.extra["idispnet"]
    schedule = training.schedule(p.steps, p.batch_size, p.val_every)
    rng = (config.min_disp, config.max_disp)
    train_set, train_rows = roi_samples(ctx.inputs["dataset"], ctx.inputs["render-pseudo-gt"],
                                        frames_of_split(ctx.inputs["dataset"], "train"), config.roi_size, rng,
                                        p.max_out_of_range, jitter=p.roi_jitter, copies=p.jitter_copies,
                                        seed=training.seed)
    val_set, val_rows = roi_samples(ctx.inputs["dataset"], ctx.inputs["render-pseudo-gt"],
                                    frames_of_split(ctx.inputs["dataset"], "val"), config.roi_size, rng,
                                    p.max_out_of_range, limit=p.val_rois)
    rows = [{k: r.get(k) for k in ROI_COLUMNS} for r in train_rows + val_rows]
    write_table(ctx.output("rois"), rows)
    atomic_write_text(ctx.output("network"), json.dumps(dataclasses.asdict(config), indent=1))
    prep = time.perf_counter() - t0
    result = launch(RoITask(config, train_set, val_set, training.jitter), schedule, ctx.workdir, training.nproc,
                    description=ctx.stage, threads=training.threads)
    counts = Counter(r["status"] for r in train_rows if not r.get("copy"))
    return {"base_channels": config.base_channels, "roi_size": config.roi_size, "train_rois": len(train_set),
            "jittered_train_rois": sum(1 for r in train_rows if r.get("copy") and r["status"] == "ok"), "val_rois": len(val_set),
            "train_instances": dict(sorted(counts.items())), "prepare_seconds": round(prep, 2), **result}


OUTPUTS = TRAINING_OUTPUTS + (
    Output("rois", "rois.parquet", "table", description="per instance: its RoI's status, offset, size, pixels"),
)


STAGE = Stage(
    name="train-idisp",
    section="train_idisp",
    params_cls=TrainIDispParams,
    code_version=CODE_VERSION,
    upstream=("dataset", "render-pseudo-gt"),
    outputs=OUTPUTS,
    reads=("idispnet", "training"),
    run=_run,
    preview=training_preview,
    unversioned=("val_every",),
    description="iDispNet trained on pseudo-GT instance disparity (checkpoints, resume, torchrun DDP).",
)

VOB_STAGE = dataclasses.replace(
    STAGE, name="train-idisp-vob", upstream=("dataset", "render-pseudo-gt-vob"),
    inputs_as={"render-pseudo-gt-vob": "render-pseudo-gt"},
    description="iDispNet trained on the LiDAR-fitted (vob) pseudo-GT (Table 1's Ours (vob) row).")
