"""``train-smrcnn``: the stereo Mask R-CNN (paper §3.1, ``networks.smrcnn``) trained from scratch on
the ``train`` frames, with the targets a LiDAR-free user has (``networks.smrcnn_data``): left boxes
from ``label_2``, right boxes and masks from render-pseudo-gt.

Every train frame gets a row in ``frames.parquet``: ``ok`` (with its cars and how many of them lack
a right box or a mask: the pseudo-GT could not render them, so they take part in the left-box
losses only), ``no_right_image``, ``size_mismatch`` (left and right images of different sizes) or
``unreadable`` (the reason names the file); the stage trains on the ``ok`` ones. Frames of other
sizes than the first are resized to its network size (real KITTI's widths differ by a few pixels).

Training is the loop iDispNet has (``networks.training``): AdamW with a linear warm-up and cosine
decay, atomic checkpoints every ``training.checkpoint_every`` steps (a killed run resumes from the
newest), a tqdm bar, ``log.parquet`` with the total and each of the five losses, the same code path
under ``torchrun`` for ``training.nproc > 1``, bf16 autocast where ``bf16``.

Output: ``checkpoints/step_*.pt``, ``network.json`` (``[smrcnn]``), ``log.parquet``, ``frames.parquet``.
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections import Counter
from dataclasses import dataclass
from typing import Literal

import numpy as np

from fileio.arrays import write_table
from fileio.atomic import atomic_write_text
from kitti.formats import KittiFormatError, KittiLayout, StereoPairError, read_label, read_stereo_pair
from networks.configs import StereoMaskRCNNConfig
from pipeline.catalog import Artifact, ArtifactError, Output
from pipeline.stage import Stage, StageContext
from readers.outputs import frames_of_split, kitti_root, load_pseudo_gt, pseudo_gt_instances, training_preview
from readers.sections import TrainingParams

CODE_VERSION = 1


@dataclass(frozen=True)
class TrainSMRCNNParams:
    """``[train_smrcnn]``; the architecture is ``[smrcnn]``; processes, threads, seed, jitter and
    checkpointing come from ``[training]``, the optimiser's rates from here (a detector trained from
    scratch wants other ones than iDispNet)."""

    steps: int
    batch_size: int  # frames per step (global: split across training.nproc processes)
    optimizer: str  # "adamw" or "sgd" (momentum 0.9)
    lr: float
    warmup_steps: int
    weight_decay: float
    min_lr_ratio: float
    # bf16 autocast (weights stay fp32): fast with matrix units (AMX, AVX512-BF16, recent GPUs),
    # emulated and ~15x slower elsewhere; "auto" picks it where the hardware has it
    bf16: bool | Literal["auto"]

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError("steps and batch_size must be >= 1")
        if self.optimizer not in ("adamw", "sgd"):
            raise ValueError(f"optimizer must be 'adamw' or 'sgd', got {self.optimizer!r}")


def resolve_bf16(setting: bool | str) -> bool:
    """The ``bf16`` setting as used: ``"auto"`` is bf16 where a GPU or the CPU computes it natively.
    (The version hashes the setting, not this outcome: a model's bytes already differ between
    machines, as float results do.)"""
    import torch

    from networks.training import cpu_has_native_bf16

    if setting != "auto":
        return bool(setting)
    if torch.cuda.is_available():
        return torch.cuda.is_bf16_supported()
    return cpu_has_native_bf16() is True


def training_frames(dataset: Artifact, render: Artifact, frames: list[dict], scale: float):
    """The ``StereoFrameSet`` of the ``ok`` frames among ``frames`` and a status row per frame."""
    from networks.smrcnn_data import StereoFrameSet, frame_targets

    layout = KittiLayout(kitti_root(dataset))
    by_frame = pseudo_gt_instances(render)
    usable, rows = [], []
    for f in frames:
        image_id = f["image_id"]
        row = {"image_id": image_id, "status": "ok", "reason": "", "cars": 0, "no_right_box": 0, "no_mask": 0}
        rows.append(row)
        try:
            left, right = read_stereo_pair(layout, image_id)
            labels = read_label(layout.label_2(image_id)) if layout.label_2(image_id).exists() else []
            try:
                _, instance = load_pseudo_gt(render, image_id)
            except FileNotFoundError:  # a frame render-pseudo-gt did not draw: no masks
                instance = np.zeros(left.shape[:2], np.uint16)
        except StereoPairError as err:
            row.update(status=err.status, reason=str(err))
            continue
        except (KittiFormatError, ArtifactError, OSError, ValueError) as err:
            row.update(status="unreadable", reason=str(err))
            continue
        targets = frame_targets(labels, by_frame.get(image_id))
        row.update(cars=len(targets.lines), no_right_box=int((~targets.right_valid).sum()),
                   no_mask=int((~targets.mask_valid).sum()))
        usable.append((left, right, instance, targets))
    return (StereoFrameSet.build(usable, scale) if usable else None), rows


def _run(ctx: StageContext) -> dict:
    import torch

    from networks.tasks import StereoDetectionTask, launch
    from networks.training import cpu_has_native_bf16

    t0 = time.perf_counter()
    p: TrainSMRCNNParams = ctx.params
    training: TrainingParams = ctx.extra["training"]
    config: StereoMaskRCNNConfig = ctx.extra["smrcnn"]
    optimiser = dataclasses.replace(training, lr=p.lr, warmup_steps=p.warmup_steps, weight_decay=p.weight_decay,
                                    min_lr_ratio=p.min_lr_ratio)
    schedule = dataclasses.replace(optimiser.schedule(p.steps, p.batch_size, val_every=0), optimizer=p.optimizer)
    train_set, rows = training_frames(ctx.inputs["dataset"], ctx.inputs["render-pseudo-gt"],
                                      frames_of_split(ctx.inputs["dataset"], "train"), config.image_scale)
    write_table(ctx.output("frames"), rows)
    if train_set is None:
        raise ValueError(f"no usable train frame ({len(rows)} in the split; see {ctx.output('frames')})")
    atomic_write_text(ctx.output("network"), json.dumps(config.to_dict(), indent=1))
    prep = time.perf_counter() - t0
    bf16 = resolve_bf16(p.bf16)
    if bf16 and cpu_has_native_bf16() is False and not torch.cuda.is_available():
        print("train-smrcnn: bf16 is on but this CPU has neither AMX nor AVX512-BF16, so torch emulates it "
              "(measured 15x slower than with AMX); --set train_smrcnn.bf16=auto picks float32 here",
              file=sys.stderr)
    result = launch(StereoDetectionTask(config, train_set, training.jitter, bf16), schedule, ctx.workdir,
                    training.nproc, description="train-smrcnn", threads=training.threads)
    ok = [r for r in rows if r["status"] == "ok"]
    return {"frames": dict(sorted(Counter(r["status"] for r in rows).items())), "cars": sum(r["cars"] for r in ok),
            "cars_without_right_box": sum(r["no_right_box"] for r in ok),
            "cars_without_mask": sum(r["no_mask"] for r in ok),
            "input_size": list(train_set.left.shape[-2:]), "bf16": bf16, "prepare_seconds": round(prep, 2),
            "iterations_per_second": round(result["steps"] / max(result["seconds"], 1e-9), 4)
            if not result.get("resumed_from") else None, **result}


OUTPUTS = (
    Output("checkpoints", "checkpoints/", "checkpoints",
           description="step_*.pt, the newest keep_checkpoints; the last is the model predict-2d loads"),
    Output("network", "network.json", "json", description="the architecture ([smrcnn], networks.smrcnn)"),
    Output("log", "log.parquet", "table", description="total and per-term losses, learning rate per logged step"),
    Output("frames", "frames.parquet", "table",
           description="per train frame: status, cars, cars without right box / mask"),
    Output("torchrun_spec", "spec.json", "json", required=False, description="the torchrun job (nproc > 1)"),
    Output("torchrun_result", "result.json", "json", required=False, description="rank 0's summary (nproc > 1)"),
)


STAGE = Stage(
    name="train-smrcnn",
    section="train_smrcnn",
    params_cls=TrainSMRCNNParams,
    code_version=CODE_VERSION,
    upstream=("dataset", "render-pseudo-gt"),
    outputs=OUTPUTS,
    reads=("smrcnn", "training"),
    run=_run,
    preview=training_preview,
    description="Stereo Mask R-CNN trained from scratch on label_2 boxes and pseudo-GT right boxes and masks.",
)
