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
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fileio.arrays import save_npz, write_table
from kitti.formats import write_calib, write_image, write_label, write_png_uint16, write_split, write_velodyne
from pipeline.catalog import Artifact, Output
from pipeline.stage import Stage, StageContext
from synthetic.exact_gt import DISPARITY_GT, INSTANCE_GT
from synthetic.spec import WorldSpec
from synthetic.world import generate_frame
from viz.previews import draw_frame_boxes

CODE_VERSION = 6  # 6: pedestrians, cyclists, vans and trucks; car paint and glass detail


@dataclass(frozen=True)
class SynthDataParams(WorldSpec):
    """The world's settings (camera, scene, sensors: see WorldSpec) plus what this stage adds."""

    seed: int
    n_train: int
    n_val: int

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.n_train < 0 or self.n_val < 0 or self.n_train + self.n_val == 0:
            raise ValueError("n_train and n_val must be >= 0 and not both 0")
        if self.seed < 0:
            raise ValueError("seed must be >= 0")

    def world(self) -> WorldSpec:
        names = {f.name for f in dataclasses.fields(WorldSpec)}
        return WorldSpec(**{k: v for k, v in dataclasses.asdict(self).items() if k in names})


def frame_ids(params: SynthDataParams) -> list[str]:
    return [f"{i:06d}" for i in range(params.n_train + params.n_val)]


def split_of(params: SynthDataParams, image_id: str) -> str:
    return "train" if int(image_id) < params.n_train else "val"


OUTPUTS = (
    Output("image_2", "training/image_2/{item}.png", "kitti", required=False, description="left RGB image"),
    Output("image_3", "training/image_3/{item}.png", "kitti", required=False, description="right RGB image"),
    Output("calib", "training/calib/{item}.txt", "kitti", required=False),
    Output("label_2", "training/label_2/{item}.txt", "kitti", required=False),
    Output("velodyne", "training/velodyne/{item}.bin", "kitti", required=False, description="float32 x, y, z, r"),
    Output("split", "ImageSets/{item}.txt", "kitti", required=False, description="train.txt, val.txt"),
    Output("disparity_gt_2", DISPARITY_GT.format(camera=2) + "/{item}.npz", "npz", required=False,
           description="exact disparity of image_2 (evaluation only)"),
    Output("disparity_gt_3", DISPARITY_GT.format(camera=3) + "/{item}.npz", "npz", required=False),
    Output("instance_gt_2", INSTANCE_GT.format(camera=2) + "/{item}.png", "png", required=False,
           description="uint16, k = the object on line k of label_2 (evaluation only)"),
    Output("instance_gt_3", INSTANCE_GT.format(camera=3) + "/{item}.png", "png", required=False),
    Output("frames", "frames.parquet", "table"),
    Output("objects", "objects.parquet", "table", required=False, description="per label line: pose, visibility, mesh"),
)


def write_frame(ctx: StageContext, image_id: str, frame) -> None:
    write_image(ctx.output("image_2", image_id), frame.image_2)
    write_image(ctx.output("image_3", image_id), frame.image_3)
    write_calib(ctx.output("calib", image_id), frame.calib)
    write_label(ctx.output("label_2", image_id), frame.labels)
    write_velodyne(ctx.output("velodyne", image_id), frame.velodyne)
    save_npz(ctx.output("disparity_gt_2", image_id), disparity=frame.disparity_2)
    save_npz(ctx.output("disparity_gt_3", image_id), disparity=frame.disparity_3)
    write_png_uint16(ctx.output("instance_gt_2", image_id), frame.instance_2)
    write_png_uint16(ctx.output("instance_gt_3", image_id), frame.instance_3)


def _items(ctx: StageContext) -> list[str]:
    return frame_ids(ctx.params)


def _process(ctx: StageContext, ids: list[str]) -> list[dict]:
    spec = ctx.params.world()
    rows = []
    for image_id in ids:
        start = time.perf_counter()
        frame = generate_frame(spec, ctx.params.seed, int(image_id))
        write_frame(ctx, image_id, frame)
        n_cars = sum(1 for lab in frame.labels if lab.type == "Car")
        n_dontcare = sum(1 for lab in frame.labels if lab.type == "DontCare")
        rows.append({
            "image_id": image_id, "split": split_of(ctx.params, image_id), "status": "ok",
            "n_cars": n_cars, "n_dontcare": n_dontcare, "n_others": len(frame.labels) - n_cars - n_dontcare, "n_lidar_points": len(frame.velodyne),
            "seconds": round(time.perf_counter() - start, 3),
            "objects": [dict(o, image_id=image_id) for o in frame.objects],
        })
    return rows


def _finalize(ctx: StageContext, rows: list[dict]) -> dict:
    p: SynthDataParams = ctx.params
    ids = [r["image_id"] for r in rows]
    write_split(ctx.output("split", "train"), [i for i in ids if split_of(p, i) == "train"])
    write_split(ctx.output("split", "val"), [i for i in ids if split_of(p, i) == "val"])
    objects = [o for r in rows for o in r["objects"]]
    frames = [{k: v for k, v in r.items() if k not in ("objects", "seconds")} for r in rows]
    write_table(ctx.output("frames"), frames)
    if objects:
        cols = ["image_id"] + [k for k in objects[0] if k != "image_id"]
        write_table(ctx.output("objects"), [{k: o[k] for k in cols} for o in objects])
    seconds = np.array([r["seconds"] for r in rows])
    cars = [o for o in objects if o["label_type"] == "Car"]
    by_type: dict[str, int] = {}
    for o in objects:
        by_type[o["label_type"]] = by_type.get(o["label_type"], 0) + 1
    return {
        "frames": len(rows),
        "train_frames": sum(1 for r in rows if r["split"] == "train"),
        "val_frames": sum(1 for r in rows if r["split"] == "val"),
        "cars": len(cars),
        "dontcare": by_type.get("DontCare", 0),
        "labels_by_type": dict(sorted(by_type.items())),
        # cars a pedestrian, cyclist, van or truck hides in part (what the occlusion rules are for)
        "cars_hidden_by_others": sum(1 for o in cars if o["hidden_by_others_2"] > 0),
        "cars_per_frame": round(len(cars) / max(len(rows), 1), 3),
        "median_seconds_per_frame": round(float(np.median(seconds)), 3) if len(seconds) else 0.0,
        "occluded_share": round(sum(1 for o in cars if o["occlusion"] > 0) / max(len(cars), 1), 3),
        "truncated_share": round(sum(1 for o in cars if o["truncation"] > 0.05) / max(len(cars), 1), 3),
    }


def _preview(synth: Artifact, png: Path, item: str | None = None, instance: str | None = None) -> None:
    draw_frame_boxes(synth.kitti_root(), item, png)


STAGE = Stage(
    name="synth-data",
    section="synth_data",
    params_cls=SynthDataParams,
    code_version=CODE_VERSION,
    upstream=(),
    outputs=OUTPUTS,
    items=_items,
    process=_process,
    finalize=_finalize,
    preview=_preview,
    chunk_size=6,
    description="Generate the synthetic KITTI stereo world (images, calib, labels, LiDAR, exact GT).",
)

