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
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from pipeline.arrays import write_table
from pipeline.stage import Stage, StageContext

CODE_VERSION = 2
NETWORK_JSON = "network.json"


@dataclass(frozen=True)
class TrainingParams:
    """The fields both network-training stages share."""

    network: str  # IDispNetConfig preset: tiny | demo | paper
    steps: int
    batch_size: int  # global: split across nproc processes
    lr: float
    warmup_steps: int
    weight_decay: float
    min_lr_ratio: float
    jitter: float  # photometric augmentation strength (brightness and contrast), 0 = off
    nproc: int  # processes; > 1 runs under torchrun
    seed: int
    checkpoint_every: int
    keep_checkpoints: int
    log_every: int
    val_every: int

    def __post_init__(self) -> None:
        from networks.tasks import network_config

        network_config(self.network)
        if self.nproc < 1:
            raise ValueError("nproc must be >= 1")
        if not 0 <= self.jitter < 1:
            raise ValueError("jitter must be in [0, 1)")
        if self.batch_size % self.nproc:
            raise ValueError(f"batch_size {self.batch_size} must divide by nproc {self.nproc}")
        self.schedule()  # validates the rest

    def schedule(self):
        from networks.training import TrainSchedule

        return TrainSchedule(steps=self.steps, batch_size=self.batch_size, lr=self.lr, warmup_steps=self.warmup_steps,
                             weight_decay=self.weight_decay, min_lr_ratio=self.min_lr_ratio,
                             checkpoint_every=self.checkpoint_every, log_every=self.log_every,
                             val_every=self.val_every, keep_checkpoints=self.keep_checkpoints, seed=self.seed)


# Scheduling and reporting only: the weights do not depend on them.
TRAINING_UNVERSIONED = ("checkpoint_every", "keep_checkpoints", "log_every", "val_every")


@dataclass(frozen=True)
class TrainIDispParams(TrainingParams):
    val_rois: int  # RoIs of the val split used for the validation EPE (the first ones, in frame order)
    max_out_of_range: float  # an instance with more of its mask outside the disparity range is left out

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.val_rois < 0 or not 0 <= self.max_out_of_range <= 1:
            raise ValueError("val_rois must be >= 0 and max_out_of_range in [0, 1]")


def frames_of_split(dataset_dir: Path, split: str) -> list[dict]:
    """The dataset's ``ok`` frames in ``split`` (a frame may belong to several, comma-separated;
    ``"all"``: every frame)."""
    from stages.dataset import load_frames

    frames = load_frames(dataset_dir, ok_only=True)
    return frames if split == "all" else [f for f in frames if split in (f["split"] or "").split(",")]


def pseudo_gt_instances(render_dir: Path) -> dict[str, list[dict]]:
    """render-pseudo-gt's instance rows, grouped by frame."""
    import pyarrow.parquet as pq

    by_frame: dict[str, list[dict]] = {}
    for r in pq.read_table(render_dir / "instances.parquet").to_pylist():
        by_frame.setdefault(r["image_id"], []).append(r)
    return by_frame


def roi_samples(dataset_dir: Path, render_dir: Path, frames: list[dict], size: int,
                disparity_range: tuple[int, int], max_out_of_range: float, limit: int | None = None):
    """The RoI samples and status rows of some frames (``limit``: stop once that many samples)."""
    from networks.instance_data import RoISet, build_roi_set, load_pseudo_gt
    from pipeline.kitti import KittiLayout, read_image
    from stages.dataset import dataset_root

    layout = KittiLayout(dataset_root(dataset_dir))
    by_frame = pseudo_gt_instances(render_dir)
    parts, rows, n = [], [], 0
    for f in frames:
        instances = by_frame.get(f["image_id"], [])
        if not instances:
            continue
        disparity, instance_map = load_pseudo_gt(render_dir, f["image_id"])
        samples, status = build_roi_set(read_image(layout.image_2(f["image_id"])),
                                        read_image(layout.image_3(f["image_id"])), disparity, instance_map,
                                        instances, size, disparity_range, max_out_of_range)
        parts.append(samples)
        rows.extend({**r, "split": f["split"]} for r in status)
        n += len(samples)
        if limit is not None and n >= limit:
            break
    merged = RoISet.concat(parts, size)
    return (merged.first(limit) if limit is not None else merged), rows


ROI_COLUMNS = ("image_id", "line", "split", "status", "reason", "offset", "roi_width", "roi_height", "mask_pixels",
               "target_pixels", "out_of_range")


def _run(ctx: StageContext) -> dict:
    from networks.tasks import RoITask, launch, network_config

    t0 = time.perf_counter()
    p: TrainIDispParams = ctx.params
    config = network_config(p.network)
    rng = (config.min_disp, config.max_disp)
    train_set, train_rows = roi_samples(ctx.inputs["dataset"], ctx.inputs["render-pseudo-gt"],
                                        frames_of_split(ctx.inputs["dataset"], "train"), config.roi_size, rng,
                                        p.max_out_of_range)
    val_set, val_rows = roi_samples(ctx.inputs["dataset"], ctx.inputs["render-pseudo-gt"],
                                    frames_of_split(ctx.inputs["dataset"], "val"), config.roi_size, rng,
                                    p.max_out_of_range, limit=p.val_rois)
    rows = [{k: r.get(k) for k in ROI_COLUMNS} for r in train_rows + val_rows]
    write_table(ctx.workdir / "rois.parquet", rows)
    (ctx.workdir / NETWORK_JSON).write_text(json.dumps(dataclasses.asdict(config), indent=1))
    prep = time.perf_counter() - t0
    result = launch(RoITask(config, train_set, val_set, p.jitter), p.schedule(), ctx.workdir, p.nproc,
                    description="train-idisp")
    counts = Counter(r["status"] for r in train_rows)
    return {"network": p.network, "train_rois": len(train_set), "val_rois": len(val_set),
            "train_instances": dict(sorted(counts.items())), "prepare_seconds": round(prep, 2), **result}


def load_network(version_dir: Path, device: str = "cpu"):
    """The trained network of a published train-idisp (or train-fullframe) version, in eval mode."""
    from networks.idispnet import IDispNet, IDispNetConfig
    from networks.training import latest_checkpoint, load_model_weights

    raw = json.loads((version_dir / NETWORK_JSON).read_text())
    config = IDispNetConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})
    model = IDispNet.from_config(config)
    checkpoint = latest_checkpoint(version_dir)
    if checkpoint is None:
        raise FileNotFoundError(f"{version_dir}: no checkpoint")
    load_model_weights(model, checkpoint)
    return config, model.to(device).eval()


_LOADED: dict[str, tuple] = {}


def cached_network(version_dir: Path):
    """:func:`load_network`, once per process (per-item stages call it for every chunk)."""
    key = str(version_dir)
    if key not in _LOADED:
        _LOADED.clear()
        _LOADED[key] = load_network(version_dir)
    return _LOADED[key]


def training_preview(version_dir: Path, png: Path, item: str | None = None, instance: str | None = None) -> None:
    """The training log's curves (both training stages)."""
    from pipeline.previews import loss_curves

    loss_curves(version_dir / "log.parquet", png)


STAGE = Stage(
    name="train-idisp",
    section="train_idisp",
    params_cls=TrainIDispParams,
    code_version=CODE_VERSION,
    upstream=("dataset", "render-pseudo-gt"),
    reads=("pseudo_gt",),
    run=_run,
    preview=training_preview,
    unversioned=TRAINING_UNVERSIONED,
    description="iDispNet trained on pseudo-GT instance disparity (checkpoints, resume, torchrun DDP).",
)
