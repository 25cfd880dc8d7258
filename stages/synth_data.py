"""``synth-data``: the synthetic KITTI world, written as a KITTI object layout with exact GT.

Output (the artifact directory, or ``--out DIR`` when run alone)::

    ImageSets/{train,val}.txt
    training/image_2, image_3       PNG, RGB
    training/calib, label_2         KITTI txt
    training/velodyne               float32 x, y, z, reflectance
    training/disparity_gt_2, _3     NPZ, key "disparity", float32 px, 0 where no surface was hit
    training/instance_gt_2, _3      uint16 PNG, 0 = no car, k = the object on line k of label_2
    frames.parquet                  one row per frame (split, counts, generation seconds)
    objects.parquet                 one row per label line: pose, visibility and mesh parameters

The synthetic-only GT (disparity_gt_*, instance_gt_*, objects.parquet) is read only by evaluation.
"""
from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np

from pipeline.arrays import save_npz, write_table
from pipeline.kitti import write_calib, write_image, write_label, write_png_uint16, write_split, write_velodyne
from pipeline.stage import Stage, StageContext
from pipeline.synthetic.spec import WorldSpec

CODE_VERSION = 5


@dataclass(frozen=True)
class SynthDataParams(WorldSpec):
    """The world's settings (camera, scene, sensors: see WorldSpec) plus what this stage adds."""

    seed: int
    n_train: int
    n_val: int
    chunk_size: int

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.n_train < 0 or self.n_val < 0 or self.n_train + self.n_val == 0:
            raise ValueError("n_train and n_val must be >= 0 and not both 0")
        if self.seed < 0:
            raise ValueError("seed must be >= 0")
        if self.chunk_size < 1:
            raise ValueError("chunk_size must be >= 1")

    def world(self) -> WorldSpec:
        names = {f.name for f in dataclasses.fields(WorldSpec)}
        return WorldSpec(**{k: v for k, v in dataclasses.asdict(self).items() if k in names})


def frame_ids(params: SynthDataParams) -> list[str]:
    return [f"{i:06d}" for i in range(params.n_train + params.n_val)]


def split_of(params: SynthDataParams, image_id: str) -> str:
    return "train" if int(image_id) < params.n_train else "val"


def write_frame(root: Path, image_id: str, frame) -> None:
    t = root / "training"
    write_image(t / "image_2" / f"{image_id}.png", frame.image_2)
    write_image(t / "image_3" / f"{image_id}.png", frame.image_3)
    write_calib(t / "calib" / f"{image_id}.txt", frame.calib)
    write_label(t / "label_2" / f"{image_id}.txt", frame.labels)
    write_velodyne(t / "velodyne" / f"{image_id}.bin", frame.velodyne)
    save_npz(t / "disparity_gt_2" / f"{image_id}.npz", disparity=frame.disparity_2)
    save_npz(t / "disparity_gt_3" / f"{image_id}.npz", disparity=frame.disparity_3)
    write_png_uint16(t / "instance_gt_2" / f"{image_id}.png", frame.instance_2)
    write_png_uint16(t / "instance_gt_3" / f"{image_id}.png", frame.instance_3)


def has_exact_gt(root: Path) -> bool:
    """Whether a KITTI root carries the synthetic world's exact GT (read only by evaluation)."""
    return (Path(root) / "training" / "disparity_gt_2").is_dir()


def exact_car_truth(root: Path, image_id: str) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """A synthetic frame's exact image_2 disparity, its instance map kept to the Car label lines
    (others 0), and those lines: what the pseudo-GT and disparity evaluations measure against."""
    from pipeline.kitti import KittiLayout, read_label, read_png_uint16

    t = Path(root) / "training"
    disparity = np.load(t / "disparity_gt_2" / f"{image_id}.npz")["disparity"]
    instance = read_png_uint16(t / "instance_gt_2" / f"{image_id}.png").astype(np.int64)
    cars = [i for i, rec in enumerate(read_label(KittiLayout(root).label_2(image_id)), start=1) if rec.type == "Car"]
    return disparity, np.where(np.isin(instance, cars), instance, 0), cars


def _items(ctx: StageContext) -> list[str]:
    return frame_ids(ctx.params)


def _process(ctx: StageContext, ids: list[str]) -> list[dict]:
    from pipeline.synthetic.world import generate_frame

    spec = ctx.params.world()
    rows = []
    for image_id in ids:
        start = time.perf_counter()
        frame = generate_frame(spec, ctx.params.seed, int(image_id))
        write_frame(ctx.workdir, image_id, frame)
        n_cars = sum(1 for lab in frame.labels if lab.type == "Car")
        rows.append({
            "image_id": image_id, "split": split_of(ctx.params, image_id), "status": "ok",
            "n_cars": n_cars, "n_dontcare": len(frame.labels) - n_cars, "n_lidar_points": len(frame.velodyne),
            "seconds": round(time.perf_counter() - start, 3),
            "objects": [dict(o, image_id=image_id) for o in frame.objects],
        })
    return rows


def _finalize(ctx: StageContext, rows: list[dict]) -> dict:
    p: SynthDataParams = ctx.params
    ids = [r["image_id"] for r in rows]
    write_split(ctx.workdir / "ImageSets" / "train.txt", [i for i in ids if split_of(p, i) == "train"])
    write_split(ctx.workdir / "ImageSets" / "val.txt", [i for i in ids if split_of(p, i) == "val"])
    objects = [o for r in rows for o in r["objects"]]
    frames = [{k: v for k, v in r.items() if k not in ("objects", "seconds")} for r in rows]
    write_table(ctx.workdir / "frames.parquet", frames)
    if objects:
        cols = ["image_id"] + [k for k in objects[0] if k != "image_id"]
        write_table(ctx.workdir / "objects.parquet", [{k: o[k] for k in cols} for o in objects])
    seconds = np.array([r["seconds"] for r in rows])
    cars = [o for o in objects if o["label_type"] == "Car"]
    return {
        "frames": len(rows),
        "train_frames": sum(1 for r in rows if r["split"] == "train"),
        "val_frames": sum(1 for r in rows if r["split"] == "val"),
        "cars": len(cars),
        "dontcare": len(objects) - len(cars),
        "cars_per_frame": round(len(cars) / max(len(rows), 1), 3),
        "median_seconds_per_frame": round(float(np.median(seconds)), 3) if len(seconds) else 0.0,
        "occluded_share": round(sum(1 for o in cars if o["occlusion"] > 0) / max(len(cars), 1), 3),
        "truncated_share": round(sum(1 for o in cars if o["truncation"] > 0.05) / max(len(cars), 1), 3),
    }


def _preview(version_dir: Path, png: Path, item: str | None = None, instance: str | None = None) -> None:
    from pipeline.previews import draw_frame_boxes

    draw_frame_boxes(version_dir, item, png)


STAGE = Stage(
    name="synth-data",
    section="synth_data",
    params_cls=SynthDataParams,
    code_version=CODE_VERSION,
    upstream=(),
    items=_items,
    process=_process,
    finalize=_finalize,
    preview=_preview,
    chunk_size=lambda p: p.chunk_size,
    unversioned=("chunk_size",),
    description="Generate the synthetic KITTI stereo world (images, calib, labels, LiDAR, exact GT).",
)


def standalone_command() -> click.Command:
    """``disprcnn synth-data``: a stage run, or ``--out DIR`` to write a dataset anywhere."""
    from pipeline.cli import profile_options, run_options, run_stage_command

    @click.command("synth-data", help=STAGE.description + " With --out, writes to DIR outside the store.")
    @profile_options
    @run_options
    @click.option("--out", type=click.Path(path_type=Path), default=None, help="Write the dataset here.")
    @click.option("--n-frames", type=int, default=None, help="Frames in all (2/3 train, 1/3 val).")
    @click.option("--seed", type=int, default=None)
    def command(profile, overrides, artifacts, workers, shard, merge, no_upstream, out, n_frames, seed):
        overrides = tuple(overrides)
        if n_frames is not None and n_frames < 1:
            raise click.BadParameter("must be at least 1", param_hint="--n-frames")
        if n_frames is not None:
            n_train = max(1, round(n_frames * 2 / 3)) if n_frames > 1 else n_frames
            overrides += (f"synth_data.n_train={n_train}", f"synth_data.n_val={n_frames - n_train}")
        if seed is not None:
            overrides += (f"synth_data.seed={seed}",)
        if out is None:
            run_stage_command("synth-data", profile, overrides, artifacts, workers, shard, merge, no_upstream)
            return
        if shard or merge:
            raise click.UsageError("--shard and --merge apply to stage runs in the artifact store, not to --out")
        from pipeline.cli import make_pipeline
        from pipeline.config import ConfigError
        from pipeline.runner import run_standalone

        try:
            pipe = make_pipeline(profile, overrides, artifacts or Path("artifacts"))
        except ConfigError as err:
            raise click.UsageError(str(err)) from None
        try:
            summary = run_standalone(pipe, "synth-data", out.resolve(), workers)
        except RuntimeError as err:
            raise click.UsageError(str(err)) from None
        click.echo(f"synth-data: wrote {summary['frames']} frames to {out} "
                   f"({summary['cars']} cars, median {summary['median_seconds_per_frame']} s/frame)", err=False)
        sys.stdout.flush()

    return command
