"""``evaluate-2d``: predict-2d's stereo detections on a split, scored (``kitti.stereo_detection``).

* **Left boxes:** the official KITTI 2D AP (``kitti.evaluation``: Car, R40 and R11, IoU 0.7 and
  0.5) against ``label_2``, as ``disprcnn evaluate-kitti`` scores predict-2d's ``label_2d`` folder.
* Where the root has the synthetic world's exact GT (``instance_gt_2`` / ``instance_gt_3``):
  **right boxes** by the same protocol against each car's exact right-view box; **stereo AP**, a
  detection counting only if both its boxes reach 0.7 with their GT pair; **masks**, the mean IoU
  of matched detections (left IoU >= ``match_iou``, greedy by score) with the exact instance masks,
  beside the pseudo-GT masks' own IoU with them (the ceiling of what the network learns from); the
  **box-pair disparity** error, median |(u_l - u_r) - (u_l - u_r)_GT| of the box centres over
  matched detections, beside the same figure for the pseudo-GT's training pairs
  (``networks.smrcnn_data.frame_targets``).

A frame predict-2d could not predict counts as a frame without detections (its cars are missed).
Output: ``ap.json`` (every AP table), ``matches.parquet`` (per GT car: its match, IoUs, mask IoU,
disparity errors of the detection and of the pseudo-GT pair), ``frames.parquet``.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import numpy as np

from fileio.arrays import write_table
from fileio.atomic import atomic_write_text
from kitti import evaluation as kitti_eval
from kitti.box_iou import iou_2d
from kitti.formats import KittiLayout, read_label, read_png_uint16
from kitti.instances import Instances
from kitti.stereo_detection import greedy_matches, move_out_of_view, right_view_labels, stereo_misses
from pipeline.catalog import Output
from pipeline.stage import Stage, StageContext
from readers.outputs import frames_of_split, kitti_root, load_pseudo_gt, pseudo_gt_instances
from shape_prior.render import mask_boxes
from synthetic.exact_gt import has_exact_gt, instance_gt_path

CODE_VERSION = 2  # 2: matches carry the label's occlusion level; mask IoU by occlusion level


@dataclass(frozen=True)
class Evaluate2DParams:
    split: str
    # IoU a detection's left box needs with a GT car to be matched for the mask and disparity figures
    match_iou: float

    def __post_init__(self) -> None:
        if not 0 < self.match_iou <= 1:
            raise ValueError(f"match_iou must be in (0, 1], got {self.match_iou}")


def _ap(gt: dict, pred: dict) -> dict:
    """Car's 2D APs: {setting: {R40|R11: [easy, moderate, hard]}}."""
    car = kitti_eval.evaluate(gt, pred, ["Car"]).get("Car", {})
    return {setting: {d: [round(v, 2) for v in per[d]["2d"]] for d in per} for setting, per in car.items()}


def _centre_disparity(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    return (left[..., 0] + left[..., 2]) / 2 - (right[..., 0] + right[..., 2]) / 2


def _mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    union = int((a | b).sum())
    return float((a & b).sum() / union) if union else 0.0


def _run(ctx: StageContext) -> dict:
    from networks.smrcnn_data import frame_targets

    p: Evaluate2DParams = ctx.params
    dataset, predicted, render = ctx.inputs["dataset"], ctx.inputs["predict-2d"], ctx.inputs["render-pseudo-gt"]
    root = kitti_root(dataset)
    layout = KittiLayout(root)
    exact = has_exact_gt(root)
    frames = frames_of_split(dataset, p.split)
    if not frames:
        raise ValueError(f"split {p.split!r} has no frame")
    predicted_status = {r["image_id"]: r["status"] for r in predicted.rows("frames")}
    detections = Instances.from_table(predicted.table("detections")).by_frame()
    pgt = pseudo_gt_instances(render)
    gt_l, pred_l, gt_r, pred_r, pred_stereo = {}, {}, {}, {}, {}
    matches, frame_rows = [], []
    for f in frames:
        image_id = f["image_id"]
        labels = read_label(layout.label_2(image_id)) if layout.label_2(image_id).exists() else []
        status = predicted_status.get(image_id, "not_predicted")
        dets = predicted.read("label_2d", image_id, kitti_eval.read_predictions) if status == "ok" else []
        frame_rows.append({"image_id": image_id, "prediction_status": status, "detections": len(dets)})
        gt_l[image_id], pred_l[image_id] = labels, dets
        if not exact:
            continue
        table = detections.get(image_id)
        det_left = table.box2d("left") if table is not None else np.zeros((0, 4))
        det_right = table.box2d("right") if table is not None else np.zeros((0, 4))
        scores = np.asarray(table["score"], float) if table is not None else np.zeros(0)
        inst_l = read_png_uint16(instance_gt_path(root, image_id, 2))
        inst_r = read_png_uint16(instance_gt_path(root, image_id, 3))
        right_boxes = mask_boxes(inst_r)
        gt_r[image_id] = right_view_labels(labels, right_boxes)
        pred_r[image_id] = [dataclasses.replace(d, bbox=tuple(b)) for d, b in zip(dets, det_right)]
        cars = [(line, rec) for line, rec in enumerate(labels, start=1) if rec.type == "Car"]
        car_left = np.array([rec.bbox for _, rec in cars], float).reshape(-1, 4)
        car_right = np.array([right_boxes.get(line, (np.nan,) * 4) for line, _ in cars], float).reshape(-1, 4)
        pred_stereo[image_id] = move_out_of_view(dets, stereo_misses(car_left, car_right, det_left, det_right, 0.7))
        # per car: its detection (greedy), the mask IoUs, the disparity errors
        match = greedy_matches(car_left, det_left, scores, p.match_iou)
        masks = predicted.read("masks", image_id, read_png_uint16) if status == "ok" else None
        targets = frame_targets(labels, pgt.get(image_id))
        target_of = {int(line): k for k, line in enumerate(targets.lines)}
        try:
            _, pgt_instance = load_pseudo_gt(render, image_id)
        except FileNotFoundError:
            pgt_instance = np.zeros_like(inst_l)
        for g, (line, rec) in enumerate(cars):
            exact_mask = inst_l == line
            row = {"image_id": image_id, "line": line, "occlusion": int(rec.occluded), "detection": -1,
                   "score": np.nan, "left_iou": np.nan,
                   "right_iou": np.nan, "mask_iou": np.nan, "disparity_error": np.nan,
                   "pseudo_gt_mask_iou": _mask_iou(pgt_instance == line, exact_mask) if exact_mask.any() else np.nan,
                   "pseudo_gt_disparity_error": np.nan, "pseudo_gt_right_iou": np.nan}
            gt_disp = _centre_disparity(car_left[g], car_right[g]) if np.all(np.isfinite(car_right[g])) else np.nan
            k = target_of.get(line)
            if k is not None and targets.right_valid[k] and np.isfinite(gt_disp):
                pair_disp = _centre_disparity(targets.left[k], targets.right[k])
                row["pseudo_gt_disparity_error"] = float(abs(pair_disp - gt_disp))
                row["pseudo_gt_right_iou"] = float(iou_2d(targets.right[k][None].astype(float),
                                                          car_right[g][None])[0, 0])
            hit = np.flatnonzero(match == g)
            if len(hit):
                d = int(hit[0])
                row.update(detection=d, score=float(scores[d]),
                           left_iou=float(iou_2d(det_left[d][None], car_left[g][None])[0, 0]))
                if np.isfinite(gt_disp):
                    row["right_iou"] = float(iou_2d(det_right[d][None], car_right[g][None])[0, 0])
                    row["disparity_error"] = float(abs(_centre_disparity(det_left[d], det_right[d]) - gt_disp))
                if masks is not None and exact_mask.any():
                    row["mask_iou"] = _mask_iou(masks == d + 1, exact_mask)
            matches.append(row)
    ap = {"left": _ap(gt_l, pred_l)}
    if exact:
        ap["right"] = _ap(gt_r, pred_r)
        ap["stereo"] = _ap(gt_l, pred_stereo)
    atomic_write_text(ctx.output("ap"), json.dumps(ap, indent=1) + "\n")
    write_table(ctx.output("frames"), frame_rows)
    summary: dict = {"split": p.split, "frames": len(frames),
                     "frames_not_predicted": sum(1 for r in frame_rows if r["prediction_status"] != "ok"),
                     "detections": sum(r["detections"] for r in frame_rows)}
    for name, table in ap.items():
        for setting in ("0.7", "0.5"):
            for definition in ("R40", "R11"):
                if setting in table:
                    summary[f"{name}_ap_{definition}_{setting}"] = table[setting][definition]
    if exact:
        write_table(ctx.output("matches"), matches)
        col = {k: np.array([m[k] for m in matches], float) for k in matches[0] if k != "image_id"} if matches else {}
        if matches:
            col["mask_iou_tp"] = np.where(col["left_iou"] >= 0.7, col["mask_iou"], np.nan)

        def stat(key: str, fn, where: np.ndarray | None = None) -> float | None:
            v = col.get(key, np.zeros(0))
            v = v[where] if where is not None else v
            v = v[np.isfinite(v)]
            return round(float(fn(v)), 4) if len(v) else None

        summary.update(cars=len(matches), cars_matched=int(sum(m["detection"] >= 0 for m in matches)),
                       mask_iou_mean=stat("mask_iou", np.mean),
                       # the same over the matches that are true positives of the Car AP (IoU >= 0.7)
                       mask_iou_mean_left_iou_0_7=stat("mask_iou_tp", np.mean),
                       pseudo_gt_mask_iou_mean=stat("pseudo_gt_mask_iou", np.mean),
                       disparity_error_median_px=stat("disparity_error", np.median),
                       pseudo_gt_disparity_error_median_px=stat("pseudo_gt_disparity_error", np.median),
                       pseudo_gt_right_iou_mean=stat("pseudo_gt_right_iou", np.mean))
        # Where the mask IoU is lost: KITTI's occlusion levels (0 visible, 1 partly, 2 largely
        # occluded), the detections' masks beside the pseudo-GT's on the same cars.
        occlusion, detection = col.get("occlusion", np.zeros(0)), col.get("detection", np.zeros(0))
        for level in (0, 1, 2):
            on = occlusion == level
            matched = on & (detection >= 0)
            summary[f"occlusion_{level}"] = {
                "cars": int(on.sum()), "cars_matched": int(matched.sum()),
                "mask_iou_mean": stat("mask_iou", np.mean, matched),
                "pseudo_gt_mask_iou_mean": stat("pseudo_gt_mask_iou", np.mean, matched)}
    return summary


OUTPUTS = (
    Output("ap", "ap.json", "json", description="official 2D APs of the left and right boxes and of the pairs"),
    Output("matches", "matches.parquet", "table", required=False,
           description="per GT car (synthetic only): matched detection, IoUs, mask IoU, box-pair disparity errors"),
    Output("frames", "frames.parquet", "table", description="per frame: predict-2d's status, detections"),
)


STAGE = Stage(
    name="evaluate-2d",
    section="evaluate_2d",
    params_cls=Evaluate2DParams,
    code_version=CODE_VERSION,
    upstream=("dataset", "predict-2d", "render-pseudo-gt"),
    outputs=OUTPUTS,
    run=_run,
    description="Stereo detections scored: official 2D APs of left and right boxes and of pairs, masks, "
                "box-pair disparity.",
)
