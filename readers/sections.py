"""The profile sections and declarations several stages share: the point source (fit-shapes and
render-pseudo-gt), the optimiser and outputs of both trainings, and the chunk sizes of every per-item
stage."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar, Literal

from networks.configs import IDispNetConfig, TrainSchedule
from pipeline.catalog import Output
from pipeline.config import ConfigError


@dataclass(frozen=True)
class PseudoGtParams:
    """Shared by fit-shapes and render-pseudo-gt: where the points come from."""

    variant: Literal["pob", "vob"]


# What the vob family (fit-shapes-vob and below, Table 1's "Ours (vob)" row) pins, whatever the
# profile's variant.
LIDAR_POINTS = PseudoGtParams("vob")


def point_source_upstream(config) -> tuple[str, ...]:
    """The stage the points come from, for every stage that reads them: init-disparity for the
    stereo variant (pob), none for LiDAR (vob), which dataset already indexes."""
    return ("init-disparity",) if config["pseudo_gt"].variant == "pob" else ()


@dataclass(frozen=True)
class TrainingParams:
    """``[training]``: what both network trainings share (train-idisp, train-fullframe)."""

    lr: float
    warmup_steps: int
    weight_decay: float
    min_lr_ratio: float
    jitter: float  # photometric augmentation strength (brightness and contrast), 0 = off
    seed: int
    nproc: int  # processes; > 1 runs under torchrun
    # torch's intra-op threads per training process: the weights' bytes depend on it
    threads: int
    checkpoint_every: int
    keep_checkpoints: int
    log_every: int

    # Scheduling and reporting: recorded in the manifest, never part of a version id.
    UNVERSIONED: ClassVar[tuple[str, ...]] = ("checkpoint_every", "keep_checkpoints", "log_every")

    def __post_init__(self) -> None:
        if self.nproc < 1 or self.threads < 1:
            raise ValueError("nproc and threads must be >= 1")
        if not 0 <= self.jitter < 1:
            raise ValueError("jitter must be in [0, 1)")
        self.schedule(steps=self.warmup_steps + 1, batch_size=self.nproc, val_every=0)  # validates the rest

    def schedule(self, steps: int, batch_size: int, val_every: int) -> TrainSchedule:
        """The training loop's schedule for a stage's ``steps``, global ``batch_size`` and ``val_every``
        (a ConfigError when the two sections do not fit together)."""
        if batch_size % self.nproc:
            raise ConfigError(f"batch_size {batch_size} must divide by training.nproc {self.nproc}")
        try:
            return self._schedule(steps, batch_size, val_every)
        except ValueError as err:
            raise ConfigError(f"[training] with steps = {steps}: {err}") from None

    def _schedule(self, steps: int, batch_size: int, val_every: int) -> TrainSchedule:
        return TrainSchedule(steps=steps, batch_size=batch_size, lr=self.lr, warmup_steps=self.warmup_steps,
                             weight_decay=self.weight_decay, min_lr_ratio=self.min_lr_ratio,
                             checkpoint_every=self.checkpoint_every, log_every=self.log_every,
                             val_every=val_every, keep_checkpoints=self.keep_checkpoints, seed=self.seed)


@dataclass(frozen=True)
class DetectedRoIParams:
    """``[detected_rois]``: which of predict-2d's detections every detected-RoI cloud stage lifts to
    points (the same ones for every method, so Table 1's rows differ only in their disparity), and
    how the 3D detector's trainings on those clouds find their label targets."""

    min_score: float  # detections scoring below this get no cloud (and no 3D box)
    match_iou: float  # a train detection's target: the free label_2 Car its left box overlaps most, at >= this 2D IoU

    def __post_init__(self) -> None:
        if not (0 <= self.min_score < 1 and 0 < self.match_iou <= 1):
            raise ValueError(f"min_score must be in [0, 1) and match_iou in (0, 1], "
                             f"got {self.min_score}, {self.match_iou}")


def full_frame_network(idispnet: IDispNetConfig, max_disp: int) -> IDispNetConfig:
    """The full-frame baseline's network: iDispNet's architecture over the range [0, max_disp)."""
    return dataclasses.replace(idispnet, min_disp=0, max_disp=max_disp)


@dataclass(frozen=True)
class ChunkSizes:
    """``[chunk_size]``: items per chunk of each per-item stage (by its section). How the work is
    split across workers and resumed after a kill, never what it produces: no version id holds it."""

    synth_data: int
    dataset: int
    cad: int
    shape_basis: int
    init_disparity: int
    fit_shapes: int
    render_pseudo_gt: int
    predict_2d: int
    predict_idisp: int
    predict_fullframe: int
    predict_box3d: int
    mask_clouds: int = 25

    def __post_init__(self) -> None:
        bad = [f.name for f in dataclasses.fields(self) if getattr(self, f.name) < 1]
        if bad:
            raise ValueError(f"chunk sizes must be >= 1: {', '.join(bad)}")


TRAINING_OUTPUTS = (
    Output("checkpoints", "checkpoints/", "checkpoints",
           description="step_*.pt, the newest keep_checkpoints; the last is the model the predictions load"),
    Output("network", "network.json", "json", description="the architecture (networks.idispnet.IDispNetConfig)"),
    Output("log", "log.parquet", "table", description="losses, learning rates, validation EPE per logged step"),
    Output("torchrun_spec", "spec.json", "json", required=False, description="the torchrun job (nproc > 1)"),
    Output("torchrun_result", "result.json", "json", required=False, description="rank 0's summary (nproc > 1)"),
)
