"""``train-fullframe``: the full-frame baseline of paper Table 3 ("PSMNet"): iDispNet's architecture,
width and depth, over the whole image with the disparity range ``[0, max_disp)``, trained on sparse
LiDAR disparity (no pseudo-GT, no masks) with the same optimiser and schedule as train-idisp.

Samples: the dataset's ``train`` frames with LiDAR, each a random ``crop`` window per draw (PSMNet
trains on 256 x 512 crops); the target is the LiDAR returns projected into image_2 (nearest return
per pixel, ``kitti.geometry.lidar_disparity``). Validation: the first ``val_frames`` val frames,
whole, against their LiDAR. Frames without LiDAR or a right image are listed in ``frames.parquet``
with their status and left out.

Output: as train-idisp (``checkpoints/``, ``network.json``, ``log.parquet``) plus ``frames.parquet``.
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass

import numpy as np

from fileio.arrays import write_table
from fileio.atomic import atomic_write_text
from kitti.formats import KittiLayout, read_calib, read_image, read_velodyne
from kitti.geometry import lidar_disparity
from pipeline.catalog import Artifact, Output
from pipeline.stage import Stage, StageContext
from readers.outputs import frames_of_split, kitti_root, training_preview
from readers.sections import TRAINING_OUTPUTS, TrainingParams, full_frame_network

CODE_VERSION = 2  # 2: channels-last 3D layers and separable trilinear upsampling (new weights bytes)


@dataclass(frozen=True)
class TrainFullFrameParams:
    """``[train_fullframe]``; the architecture is ``[idispnet]`` with the range [0, max_disp), the
    optimiser ``[training]``."""

    max_disp: int  # the candidate disparities [0, max_disp) at full resolution (PSMNet: 192)
    crop: tuple[int, int]  # training window (height, width), multiples of 16
    steps: int
    batch_size: int  # global: split across training.nproc processes
    val_frames: int
    lidar_min_depth: float  # metres: nearer LiDAR returns are not projected
    val_every: int  # steps between validations (reporting only: not in the version id)

    def __post_init__(self) -> None:
        object.__setattr__(self, "crop", tuple(int(c) for c in self.crop))
        if self.steps < 1 or self.batch_size < 1 or self.val_every < 0 or self.max_disp < 1:
            raise ValueError("steps, batch_size and max_disp must be >= 1, val_every >= 0")
        if len(self.crop) != 2 or any(c < 16 or c % 16 for c in self.crop):
            raise ValueError(f"crop must be (height, width), multiples of 16, got {self.crop}")
        if self.val_frames < 0 or self.lidar_min_depth <= 0:
            raise ValueError("val_frames must be >= 0 and lidar_min_depth > 0")


def lidar_frames(dataset: Artifact, frames: list[dict], min_depth: float, limit: int | None = None):
    """``(FullFrameSet, status rows)`` of frames: images and sparse LiDAR disparity targets."""
    import torch

    from networks.tasks import FullFrameSet

    layout = KittiLayout(kitti_root(dataset))
    lefts, rights, sparse, rows = [], [], [], []
    shape = None
    for f in frames:
        image_id = f["image_id"]
        row = {"image_id": image_id, "split": f["split"], "status": "ok", "reason": "", "lidar_pixels": 0}
        rows.append(row)
        if limit is not None and len(lefts) >= limit:
            row.update(status="unused", reason="beyond the frame limit")
            continue
        if not f["has_velodyne"] or not f["has_image_3"]:
            row.update(status="skipped", reason="no LiDAR scan" if not f["has_velodyne"] else "no right image")
            continue
        if shape is not None and (f["height"], f["width"]) != shape:
            row.update(status="skipped", reason=f"size {f['width']}x{f['height']} differs from the first frame's")
            continue
        shape = (f["height"], f["width"])
        calib = read_calib(layout.calib(image_id))
        pts = calib.velo_to_rect(read_velodyne(layout.velodyne(image_id))[:, :3])
        disp = lidar_disparity(pts, calib, f["height"], f["width"], min_depth)
        v, u = np.nonzero(disp > 0)
        row["lidar_pixels"] = len(v)
        k = len(lefts)
        lefts.append(read_image(layout.image_2(image_id)).transpose(2, 0, 1))
        rights.append(read_image(layout.image_3(image_id)).transpose(2, 0, 1))
        sparse.append((np.full(len(v), k), v, u, disp[v, u]))
    if not lefts:
        empty = torch.zeros((0, 3, 16, 16), dtype=torch.uint8)
        z = torch.zeros(0, dtype=torch.int64)
        return FullFrameSet(empty, empty.clone(), z, z.clone(), z.clone(), torch.zeros(0)), rows
    cat = [np.concatenate([s[i] for s in sparse]) for i in range(4)]
    data = FullFrameSet(torch.from_numpy(np.stack(lefts)), torch.from_numpy(np.stack(rights)),
                        torch.from_numpy(cat[0].astype(np.int64)), torch.from_numpy(cat[1].astype(np.int64)),
                        torch.from_numpy(cat[2].astype(np.int64)), torch.from_numpy(cat[3].astype(np.float32)))
    return data, rows


def _run(ctx: StageContext) -> dict:
    from networks.tasks import FullFrameTask, launch

    t0 = time.perf_counter()
    p: TrainFullFrameParams = ctx.params
    training: TrainingParams = ctx.extra["training"]
    config = full_frame_network(ctx.extra["idispnet"], p.max_disp)
    schedule = training.schedule(p.steps, p.batch_size, p.val_every)
    train_set, train_rows = lidar_frames(ctx.inputs["dataset"], frames_of_split(ctx.inputs["dataset"], "train"),
                                         p.lidar_min_depth)
    val_set, val_rows = lidar_frames(ctx.inputs["dataset"], frames_of_split(ctx.inputs["dataset"], "val"),
                                     p.lidar_min_depth, limit=p.val_frames)
    write_table(ctx.output("frames"), train_rows + val_rows)
    atomic_write_text(ctx.output("network"), json.dumps(dataclasses.asdict(config), indent=1))
    if len(train_set) and any(c > s for c, s in zip(p.crop, train_set.left.shape[-2:])):
        raise ValueError(f"train_fullframe.crop {p.crop} is larger than the frames "
                         f"({train_set.left.shape[-1]}x{train_set.left.shape[-2]})")
    prep = time.perf_counter() - t0
    result = launch(FullFrameTask(config, train_set, val_set, p.crop, training.jitter), schedule, ctx.workdir,
                    training.nproc, description="train-fullframe", threads=training.threads)
    return {"base_channels": config.base_channels, "max_disp": p.max_disp, "train_frames": len(train_set),
            "val_frames": len(val_set), "prepare_seconds": round(prep, 2), **result}


STAGE = Stage(
    name="train-fullframe",
    section="train_fullframe",
    params_cls=TrainFullFrameParams,
    code_version=CODE_VERSION,
    upstream=("dataset",),
    outputs=TRAINING_OUTPUTS + (
        Output("frames", "frames.parquet", "table", description="per frame: status, reason, LiDAR pixels"),
    ),
    reads=("idispnet", "training"),
    run=_run,
    preview=training_preview,
    unversioned=("val_every",),
    description="The full-frame baseline: iDispNet's architecture on whole frames, trained on sparse LiDAR.",
)
