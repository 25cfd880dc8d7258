"""``check-pseudo-gt``: the pseudo-GT's depth against LiDAR, wherever the root has it (a real KITTI
root, or the synthetic world's simulated scans): a quality figure on real data, where no exact GT
exists.

Per car fit-shapes saw (``kitti.instance_points.lidar_depth_check``): the rendered depth at the
pixels LiDAR points project to, against the points' depth, for the points in the car's rendered
mask and box (its own surface) and for every point in the mask. For the stereo variant (pob) the
LiDAR took no part in the pseudo-GT: an independent check. For vob the shapes were fitted to those
same points: a fit residual, not an accuracy, and the summary says which it is.

A frame without a scan gives its cars status ``no_lidar``, one render-pseudo-gt did not draw
``not_rendered``; the stage goes on. Output: ``cars.parquet`` (per car: status, point counts,
median absolute and signed depth errors) and the pooled figures in the summary.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from fileio.arrays import write_table
from kitti.formats import KittiFormatError, KittiLayout, read_calib, read_velodyne
from kitti.instance_points import LIDAR_CHECK_STATUSES, lidar_depth_check
from pipeline.catalog import Output
from pipeline.stage import Stage, StageContext
from readers.outputs import frames, kitti_root, load_instances, load_pseudo_gt

CODE_VERSION = 1
CARS_SCHEMA = pa.schema([
    ("image_id", pa.string()), ("line", pa.int64()), ("status", pa.string()), ("reason", pa.string()),
    ("depth_m", pa.float64()), ("mask_pixels", pa.int64()), ("lidar_in_mask", pa.int64()),
    ("lidar_in_mask_and_box", pa.int64()), ("median_abs_depth_error_m", pa.float64()),
    ("median_depth_error_m", pa.float64()), ("median_abs_depth_error_all_in_mask_m", pa.float64()),
])  # fmt: skip
STATUSES = (*LIDAR_CHECK_STATUSES, "no_lidar", "error")
KIND = {"pob": "independent check (the stereo pseudo-GT never saw the LiDAR)",
        "vob": "fit residual (the shapes were fitted to these LiDAR points)"}


@dataclass(frozen=True)
class CheckPseudoGtParams:
    # Metres: a car counts as "within" when its median absolute depth error is below this.
    within_m: float

    def __post_init__(self) -> None:
        if not self.within_m > 0:
            raise ValueError(f"within_m must be > 0, got {self.within_m}")


def _run(ctx: StageContext) -> dict:
    dataset, fit, render = ctx.inputs["dataset"], ctx.inputs["fit-shapes"], ctx.inputs["render-pseudo-gt"]
    layout = KittiLayout(kitti_root(dataset))
    fit_params = fit.manifest["params"]
    instances = load_instances(fit)
    cars_of: dict[str, list[dict]] = {}
    for row in instances.rows():
        if row["type"] == "Car":
            cars_of.setdefault(row["image_id"], []).append(row)
    rendered = {f["image_id"] for f in render.rows("frames")}
    rows: list[dict] = []
    for frame in frames(dataset, ok_only=True):
        image_id, cars = frame["image_id"], cars_of.get(frame["image_id"], [])
        if not cars:
            continue
        base = [{"image_id": image_id, "line": int(c["line"]), "depth_m": float(c["loc_z"]), "reason": ""}
                for c in cars]
        if not frame["has_velodyne"]:
            rows += [{**b, "status": "no_lidar"} for b in base]
            continue
        try:
            calib = read_calib(layout.calib(image_id))
            lidar = calib.velo_to_rect(read_velodyne(layout.velodyne(image_id))[:, :3])
            if image_id in rendered:
                disparity, instance = load_pseudo_gt(render, image_id)
            else:  # nothing drawn in this frame: every car not rendered
                disparity = np.zeros((frame["height"], frame["width"]), np.float32)
                instance = np.zeros(disparity.shape, np.uint16)
        except (KittiFormatError, FileNotFoundError, OSError, ValueError) as err:
            rows += [{**b, "status": "error", "reason": str(err)} for b in base]
            continue
        checked = lidar_depth_check(calib, lidar, disparity, instance, cars, fit_params["box_enlarge"],
                                    fit_params["ground_clearance"])
        rows += [{**b, **c} for b, c in zip(base, checked)]
    write_table(ctx.output("cars"), [{name: r.get(name) for name in CARS_SCHEMA.names} for r in rows],
                schema=CARS_SCHEMA)
    failed = {r["image_id"]: r["reason"] for r in rows if r["status"] == "error"}  # one line per frame
    for image_id, reason in list(failed.items())[:10]:
        print(f"check-pseudo-gt: frame {image_id}: {reason}", file=sys.stderr)
    return _summary(rows, ctx.params, ctx.extra["pseudo_gt"].variant)


def _summary(rows: list[dict], params: CheckPseudoGtParams, variant: str) -> dict:
    ok = [r for r in rows if r["status"] == "ok"]
    abs_err = np.array([r["median_abs_depth_error_m"] for r in ok], float)
    signed = np.array([r["median_depth_error_m"] for r in ok], float)
    in_mask = np.array([r["median_abs_depth_error_all_in_mask_m"] for r in ok], float)

    def median(v: np.ndarray) -> float | None:
        return round(float(np.median(v)), 4) if len(v) else None

    return {"variant": variant, "kind": KIND[variant], "cars": len(rows),
            "by_status": {s: sum(r["status"] == s for r in rows) for s in STATUSES},
            "cars_checked": len(ok), "median_of_car_medians_m": median(abs_err),
            "median_signed_error_m": median(signed),
            f"share_within_{params.within_m:g}m": round(float(np.mean(abs_err < params.within_m)), 4) if len(ok) else None,
            "all_in_mask_median_of_car_medians_m": median(in_mask)}


OUTPUTS = (
    Output("cars", "cars.parquet", "table",
           description="per car: status, LiDAR points in mask and box, median absolute and signed depth error (m)"),
)


STAGE = Stage(
    name="check-pseudo-gt",
    section="check_pseudo_gt",
    params_cls=CheckPseudoGtParams,
    code_version=CODE_VERSION,
    upstream=("dataset", "fit-shapes", "render-pseudo-gt"),
    outputs=OUTPUTS,
    reads=("pseudo_gt",),
    run=_run,
    description="The pseudo-GT's depth against LiDAR per car: an independent check for pob, a fit residual for vob.",
)
