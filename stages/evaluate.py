"""``evaluate``: the numbers the project claims, in one artifact with a report.

- **Disparity** on object pixels (paper Table 3 definitions, ``kitti.disparity_metrics``) of every
  disparity the pipeline made -- the init-disparity SGBM maps, the pseudo-GT, iDispNet's
  (predict-idisp) and the full-frame network's (predict-fullframe) -- against every reference the
  dataset has: the synthetic world's exact disparity, LiDAR projected into image_2 (nearest return
  per pixel), and the pseudo-GT itself for the other methods. The object pixels are the GT car
  masks on the synthetic world, the pseudo-GT masks elsewhere (real KITTI ships no masks). Three
  readings: ``full_frame`` (a method's map, whatever instance it shows, on every reference car
  pixel), ``instance`` (for the instance methods: car k's map where its mask and the reference mask
  of k agree) and ``idisp_pixels`` (every method on the pixels where iDispNet predicted the
  reference car: the same pixels for all, paper Table 3). The frames are the split's frames that
  predict-fullframe covers.
- **Table 1, 3D detection** (``kitti.evaluation``, the devkit's rules): Car AP_bev and AP_3d at IoU
  0.7 and 0.5, R11 (the paper's val table) and R40, of every row that writes 3D detections
  (``detection_rows``: ours, Pseudo-LiDAR (SGBM) and the exact disparity, each on predict-2d's
  detected masks with a detector trained on its own clouds; Pseudo-LiDAR with the full-frame
  network's disparity in the same masks, through the SGBM row's detector; the oracle-2D row on
  the pseudo-GT RoIs; and, with ``vob_row``, Ours (vob): the same detections through an iDispNet
  trained on the LiDAR-fitted pseudo-GT, the -vob stages);
  beside each, the share of GT cars a detection matches at 3D IoU >= 0.7 (``kitti.detection3d``,
  greedy by score; the devkit barely charges the last missed cars), and the median centre (along
  the viewing ray and across it), heading and size errors of the detections matched at >= 0.25.
- **Runtime**: each upstream stage's wall time per frame (or per model), from the manifests.

Output: ``disparity.parquet``, ``detection.parquet``, ``runtime.parquet``, ``report.md`` and a self-contained
``report.html`` (tables and the PNG previews inlined). ``disprcnn inspect evaluate`` prints them.
"""
from __future__ import annotations

import base64
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import markdown
import numpy as np
import pyarrow as pa

from fileio.arrays import write_table
from fileio.atomic import atomic_write_text
from kitti import evaluation as kitti_eval
from kitti.detection3d import box_errors, match_3d
from kitti.disparity_metrics import DisparityAccumulator, instance_bias, own_detection_pixels
from kitti.formats import KittiLayout, read_calib, read_label, read_velodyne
from kitti.geometry import Boxes3D, lidar_disparity
from pipeline.catalog import Artifact, Output
from pipeline.stage import Stage, StageContext
from readers.outputs import (
    box3d_frame_preview,
    frame_ids,
    kitti_root,
    load_disparity,
    load_pseudo_gt,
    pseudo_gt_preview,
)
from readers.outputs import frames as frames_of
from synthetic.exact_gt import exact_car_truth, has_exact_gt
from viz.previews import bias_vs_depth, precision_recall, stack_pngs

# 6: the precision-recall legend moved under the axes (it hid the curves).
# 7: the Pseudo-LiDAR (full-frame network) row and its claim.
# 8: the Ours (vob) row (evaluate.vob_row) and its claim.
# 12: the detected pairs' placement (offset prior) under Table 1, the SGBM prior's row in Table 4;
# 11: detected RoIs' per-car bias on each car's own detection; 10: the per-car bias table's spread
# and share off by > 1 px; 9: a colour of its own for each of up to seven precision-recall curves
CODE_VERSION = 12


@dataclass(frozen=True)
class EvaluateParams:
    split: str  # the frames evaluated: a split of the dataset (val), or "all"
    lidar_min_depth: float  # metres: LiDAR returns closer than this are not projected
    # Table 1's Ours (vob) row beside a pob profile: the -vob family (fit-shapes-vob to
    # predict-box3d-vob), about 20 minutes more of the demo on 2 cores.
    vob_row: bool

    def __post_init__(self) -> None:
        if not self.split or self.lidar_min_depth <= 0:
            raise ValueError("split must be named and lidar_min_depth > 0")


def _upstream(config) -> tuple[str, ...]:
    # init-disparity is Table 3's SGBM row, whichever point source the pseudo-GT used.
    return ("dataset", "render-pseudo-gt", "init-disparity", "predict-idisp", "predict-idisp-detected",
            "predict-fullframe", *(stage for stage, _ in detection_rows(config["pseudo_gt"].variant,
                                                                        config["evaluate"].vob_row)))


VOB_ROW = "predict-box3d-vob"


def detection_rows(variant: str, vob_row: bool = False) -> tuple[tuple[str, str], ...]:
    """Table 1's rows: (the stage whose label_2 files are scored, the row's name). Every row but
    the oracle-2D one uses predict-2d's detections and masks; each has a 3D detector trained on its
    own clouds, but the full-frame network's, which takes the SGBM row's (see predict_box3d).
    ``vob_row`` adds Ours (vob), the iDispNet trained on LiDAR-fitted pseudo-GT, beside a pob
    profile (a vob profile's own row is that already)."""
    vob = ((VOB_ROW, "Ours (vob): iDispNet trained on the LiDAR-fitted pseudo-GT, detected RoIs"),) \
        if vob_row and variant == "pob" else ()
    return (("predict-box3d-detected", f"Ours ({variant}): iDispNet on detected RoIs"), *vob,
            ("predict-box3d-sgbm", "Pseudo-LiDAR (SGBM) in the detected masks"),
            ("predict-box3d-fullframe", "Pseudo-LiDAR (full-frame network) in the detected masks, SGBM row's detector"),
            ("predict-box3d-exact", "Oracle disparity (exact, in the detected masks)"),
            ("predict-box3d", "Oracle 2D: iDispNet on pseudo-GT boxes and masks"))
MATCH_IOU_SHARE = 0.7  # a GT car counts as found at this 3D IoU
MATCH_IOU_ERRORS = 0.25  # the box errors are measured over the matches at this 3D IoU


def _frames(ctx: StageContext) -> list[dict]:
    frames = frames_of(ctx.inputs["dataset"], ok_only=True)
    if ctx.params.split != "all":
        frames = [f for f in frames if ctx.params.split in f["split"].split(",")]
    # Every method on the same frames: those the (slow) full-frame network predicted.
    covered = frame_ids(ctx.inputs["predict-fullframe"])
    frames = [f for f in frames if f["image_id"] in covered]
    if not frames:
        raise ValueError(f"evaluate: no usable frame in split {ctx.params.split!r}")
    return frames


#: The disparities whose per-car signed bias evaluate reports, against the best reference there is.
BIAS_METHODS = ("idispnet", "idispnet_detected", "sgbm", "fullframe_net")


def _disparity_table(ctx: StageContext, frames: list[dict]) -> tuple[list[dict], list[dict]]:
    """(the pooled disparity rows, one row per reference car and ``BIAS_METHODS`` method with its
    signed bias and depth)."""
    root = kitti_root(ctx.inputs["dataset"])
    layout = KittiLayout(root)
    synthetic = has_exact_gt(root)
    acc: dict[tuple[str, str, str], DisparityAccumulator] = {}
    cars: list[dict] = []

    def add(method: str, reference: str, region: str, pred, ref, masks, fb, valid=None) -> None:
        acc.setdefault((method, reference, region), DisparityAccumulator()).add(pred, ref, masks, fb, valid)

    for f in frames:
        image_id = f["image_id"]
        calib = read_calib(layout.calib(image_id))
        fb = calib.fu * calib.baseline
        pgt, pinst = load_pseudo_gt(ctx.inputs["render-pseudo-gt"], image_id)
        pgt, pinst = pgt.astype(np.float64), pinst.astype(np.int64)
        refs: dict[str, np.ndarray] = {}
        if synthetic:
            refs["exact"], masks, _ = exact_car_truth(root, image_id)
        else:
            masks = pinst
        if layout.velodyne(image_id).exists():
            pts = calib.velo_to_rect(read_velodyne(layout.velodyne(image_id))[:, :3])
            refs["lidar"] = lidar_disparity(pts, calib, f["height"], f["width"], ctx.params.lidar_min_depth)
        idisp = ctx.inputs["predict-idisp"].npz("predictions", image_id)
        idisp_inst = idisp["instance"].astype(np.int64)
        methods = {"pseudo_gt": pgt, "sgbm": load_disparity(ctx.inputs["init-disparity"], image_id),
                   "idispnet": idisp["disparity"].astype(np.float64),
                   "fullframe_net": load_disparity(ctx.inputs["predict-fullframe"], image_id)}
        detected = ctx.inputs["predict-idisp-detected"]
        if detected.path("predictions", image_id).exists():
            detected_npz = detected.npz("predictions", image_id)
            detected_map = detected_npz["disparity"].astype(np.float64)
            detected_inst = detected_npz["instance"].astype(np.int64)
        else:
            detected_map, detected_inst = np.zeros_like(pgt), np.zeros(pgt.shape, np.int64)
        bias_ref = "exact" if "exact" in refs else "lidar" if "lidar" in refs else None
        if bias_ref:
            bias_masks = masks if bias_ref == "exact" else pinst
            for name in BIAS_METHODS:
                if name == "idispnet_detected":  # each car on its own detection's pixels
                    b = instance_bias(detected_map, refs[bias_ref], bias_masks,
                                      valid_pred=own_detection_pixels(bias_masks, detected_inst))
                else:
                    b = instance_bias(methods[name], refs[bias_ref], bias_masks)
                cars.extend({"image_id": image_id, "car": int(i), "method": name, "reference": bias_ref,
                             "bias": float(v), "disparity": float(g), "depth": float(fb / g), "pixels": int(n)}
                            for i, v, g, n in zip(b["id"], b["bias"], b["gt_median"], b["pixels"]))
        refs["pseudo_gt"] = pgt
        for ref_name, ref in refs.items():
            ref_masks = pinst if ref_name == "pseudo_gt" else masks
            for name, pred in methods.items():
                if name == "pseudo_gt" and ref_name == "pseudo_gt":
                    continue
                add(name, ref_name, "full_frame", pred, ref, ref_masks, fb)
                if name in ("pseudo_gt", "idispnet"):
                    inst = pinst if name == "pseudo_gt" else idisp_inst
                    add(name, ref_name, "instance", pred, ref, ref_masks, fb, valid=(inst == ref_masks))
                # Table 3: every method on the same pixels, those of each reference car where
                # iDispNet predicted that car.
                add(name, ref_name, "idisp_pixels", pred, ref, ref_masks, fb, valid=(idisp_inst == ref_masks))
            # iDispNet on predict-2d's RoIs and masks: its map on every reference car pixel it covers
            # (its ids are detections, not label lines, so there is no instance reading).
            add("idispnet_detected", ref_name, "full_frame", detected_map, ref, ref_masks, fb)
    rows = []
    for (method, reference, region), a in sorted(acc.items()):
        rows.append({"method": method, "reference": reference, "region": region, **a.summary()})
    return rows, cars


DEPTH_BINS = (0.0, 10.0, 20.0, 30.0, 40.0, float("inf"))


def bias_by_depth(cars: list[dict]) -> list[dict]:
    """Per method and depth bin: the cars, their median signed bias and median |bias| (px), the
    bias's spread (median |b - median b|, px: the part of it a 3D detector trained on these clouds
    cannot learn away, as it can a shared offset), the share of cars off by more than 1 px, and the
    median depth error the bias alone makes (m: |Z - f*B / (d + b)| at the car's disparity d)."""
    rows = []
    for method in dict.fromkeys(c["method"] for c in cars):
        mine = [c for c in cars if c["method"] == method]
        for lo, hi in zip(DEPTH_BINS[:-1], DEPTH_BINS[1:]):
            sel = [c for c in mine if lo <= c["depth"] < hi]
            if not sel:
                continue
            bias = np.array([c["bias"] for c in sel])
            depth = np.array([c["depth"] for c in sel])
            d = np.array([c["disparity"] for c in sel])
            shifted = np.maximum(d + bias, 1e-6)
            rows.append({"method": method, "reference": sel[0]["reference"],
                         "depth": f"{lo:g}-{hi:g} m" if np.isfinite(hi) else f">= {lo:g} m", "cars": len(sel),
                         "median_bias": float(np.median(bias)), "median_abs_bias": float(np.median(np.abs(bias))),
                         "bias_spread": float(np.median(np.abs(bias - np.median(bias)))),
                         "share_over_1px": float(np.mean(np.abs(bias) > 1.0)),
                         "median_depth_error": float(np.median(np.abs(depth - depth * d / shifted)))})
    return rows


def _car_boxes(records) -> np.ndarray:
    return Boxes3D.from_labels([r for r in records if r.type == "Car"]).array


def _detection_table(ctx: StageContext, frames: list[dict]) -> tuple[list[dict], list[tuple]]:
    """Per Table 1 row: the devkit's Car APs (long format, one row per definition / metric /
    setting) and, in each row, the share of GT cars found and the median box errors; and per row
    its moderate AP_3d @0.7 precision-recall curve (R40 samples) as ``(name, recall, precision)``."""
    layout = KittiLayout(kitti_root(ctx.inputs["dataset"]))
    ids = [f["image_id"] for f in frames]
    gt = {i: read_label(layout.label_2(i)) if layout.label_2(i).exists() else [] for i in ids}
    rows, curves = [], []
    for stage, name in detection_rows(ctx.extra["pseudo_gt"].variant, ctx.params.vob_row):
        art = ctx.inputs[stage]
        pred = {i: art.read("label_2", i, kitti_eval.read_predictions) if art.path("label_2", i).exists() else []
                for i in ids}
        cars, found, errors = 0, 0, []
        for i in ids:
            g, d = _car_boxes(gt[i]), _car_boxes(pred[i])
            scores = np.array([r.score for r in pred[i] if r.type == "Car"], float)
            cars += len(g)
            found += int((match_3d(g, d, scores, MATCH_IOU_SHARE) >= 0).sum())
            m = match_3d(g, d, scores, MATCH_IOU_ERRORS)
            if (m >= 0).any():
                errors.append(box_errors(g[m[m >= 0]], d[m >= 0]))
        err = {k: np.concatenate([e[k] for e in errors]) if errors else np.zeros(0)
               for k in ("depth", "lateral", "heading", "size")}
        extra = {"cars": cars, "found_share_0_7": found / cars if cars else float("nan"),
                 "matched_0_25": int(len(err["depth"])),
                 **{f"median_{k}_error": float(np.median(v)) if len(v) else float("nan") for k, v in err.items()}}
        extra["median_heading_error"] = float(np.degrees(extra["median_heading_error"]))
        result = kitti_eval.evaluate_with_curves(gt, pred, ["Car"])
        ap = result.ap.get("Car", {})
        curve = result.curves.get(("Car", "0.7", "R40", "3d"))
        if curve is not None:
            curves.append((name, curve.recall_positions, curve.precision[1]))
        for setting, per in ap.items():
            for definition, metrics in per.items():
                for metric in ("bev", "3d"):
                    if metric in metrics:
                        e, m_, h = metrics[metric]
                        rows.append({"method": name, "stage": stage, "definition": definition, "metric": metric,
                                     "iou": float(setting), "easy": e, "moderate": m_, "hard": h, **extra})
    return rows, curves


PREVIEW_FRAMES = 3


def _frame_previews(ctx: StageContext, frames: list[dict], png: Path) -> list[str]:
    """The ``PREVIEW_FRAMES`` frames with the most labelled cars (ties: lowest id), each as
    predict-box3d-detected's preview (left image with GT and predicted 3D boxes, bird's-eye view
    with the clouds), one under another; returns their ids."""
    layout = KittiLayout(kitti_root(ctx.inputs["dataset"]))
    count = {f["image_id"]: sum(r.type == "Car" for r in read_label(layout.label_2(f["image_id"])))
             if layout.label_2(f["image_id"]).exists() else 0 for f in frames}
    predicted = ctx.inputs["predict-box3d-detected"]
    done = {r["image_id"] for r in predicted.rows("frames") if r["status"] == "ok"}
    ids = sorted((i for i in count if i in done), key=lambda i: (-count[i], i))[:PREVIEW_FRAMES]
    parts = []
    for image_id in ids:
        part = png.with_name(f".{image_id}.{png.name}")
        box3d_frame_preview(predicted, part, image_id, clouds="predict-idisp-detected")
        parts.append(part)
    if parts:
        stack_pngs(parts, png)
    else:
        precision_recall([], png, "no frame with 3D detections")
    for part in parts:
        part.unlink()
    return ids


def _table1_markdown(rows: list[dict], definition: str) -> str:
    methods = list(dict.fromkeys(r["method"] for r in rows))
    head = ["method"] + [f"AP_{m} @{iou} {d}" for iou in (0.7, 0.5) for m in ("bev", "3d") for d in ("E", "M", "H")]
    head += ["found @0.7"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for method in methods:
        cells = [method]
        mine = {(r["metric"], r["iou"]): r for r in rows if r["method"] == method and r["definition"] == definition}
        for iou in (0.7, 0.5):
            for metric in ("bev", "3d"):
                r = mine.get((metric, iou))
                cells += [f"{r[k]:.2f}" if r else "" for k in ("easy", "moderate", "hard")]
        any_row = next(iter(mine.values()), None)
        cells.append(f"{any_row['found_share_0_7']:.1%}" if any_row else "")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def claims(rows: list[dict]) -> list[dict]:
    """The paper's claims on Table 1 (AP_3d at 0.7, moderate, R11), each with the figures compared
    and whether it holds here: ours >= Pseudo-LiDAR (SGBM) + 15, ours >= Pseudo-LiDAR (full-frame
    network), ours (pob) >= 95 % of ours (vob) where that row was built, and ours >= 70 % of the
    exact-disparity ceiling on the same detections."""
    ap = {r["stage"]: r["moderate"] for r in rows
          if r["definition"] == "R11" and r["metric"] == "3d" and r["iou"] == 0.7}
    out = []
    ours, sgbm, exact = (ap.get(s) for s in ("predict-box3d-detected", "predict-box3d-sgbm", "predict-box3d-exact"))
    if ours is not None and sgbm is not None:
        out.append({"claim": "ours >= Pseudo-LiDAR (SGBM) + 15 (paper: 47.15 vs 27.4 on KITTI val)",
                    "ours": ours, "reference": sgbm, "goal": sgbm + 15.0, "holds": bool(ours >= sgbm + 15.0)})
    network = ap.get("predict-box3d-fullframe")
    if ours is not None and network is not None:
        out.append({"claim": "ours >= Pseudo-LiDAR (full-frame network)", "ours": ours, "reference": network,
                    "goal": network, "holds": bool(ours >= network)})
    vob = ap.get(VOB_ROW)
    if ours is not None and vob is not None:
        out.append({"claim": "ours (pob) >= 95 % of ours (vob) (paper: 47.15 vs 47.73)", "ours": ours,
                    "reference": vob, "goal": 0.95 * vob, "holds": bool(ours >= 0.95 * vob)})
    if ours is not None and exact is not None:
        out.append({"claim": "ours >= 70 % of the oracle disparity", "ours": ours, "reference": exact,
                    "goal": 0.7 * exact, "holds": bool(ours >= 0.7 * exact)})
    return out


CLAIM_COLUMNS = [("claim", "claim (AP_3d @0.7, moderate, R11)", ""), ("ours", "ours", ".2f"),
                 ("reference", "reference", ".2f"), ("goal", "goal", ".2f"), ("holds", "holds", "")]


BOX_ERROR_COLUMNS = [("method", "method", ""), ("matched_0_25", "matched (3D IoU >= 0.25)", "d"),
                     ("median_depth_error", "depth error (m)", ".3f"),
                     ("median_lateral_error", "lateral error (m)", ".3f"),
                     ("median_heading_error", "heading error (deg)", ".2f"),
                     ("median_size_error", "size error (m)", ".3f")]


def _runtime_table(ctx: StageContext) -> list[dict]:
    """Wall seconds per item of every stage this evaluation depends on, from their manifests, in
    the order the stages first ran."""
    rows, seen = [], set()
    todo = list(ctx.inputs.values())
    while todo:
        art = todo.pop()
        if art.stage in seen:
            continue
        seen.add(art.stage)
        manifest = art.manifest
        items = (manifest.get("items") or {}).get("total") or 0
        wall = float(manifest.get("wall_seconds", 0.0))
        rows.append({"stage": art.stage, "version": manifest["version"], "items": int(items), "wall_seconds": wall,
                     "seconds_per_item": wall / items if items else None, "_created": manifest.get("created", "")})
        todo += [art.input(up) for up in manifest.get("inputs", {})]
    rows.sort(key=lambda r: (r["_created"], r["stage"]))
    return [{k: v for k, v in r.items() if k != "_created"} for r in rows]


def pair_placement(clouds: Artifact) -> str:
    """How the Ours rows' detected RoI pairs were placed (predict-idisp-detected's offset prior)."""
    params = clouds.manifest.get("params") or {}
    if params.get("offset_prior") != "sgbm":
        return "The Ours rows crop each detection at the detector's own left/right box pair, as the paper does."
    moved = clouds.summary.get("offsets_moved")
    rois = sum((clouds.summary.get("instances") or {}).values())
    return (f"The Ours rows crop each detection at the detector's left/right box pair, but a pair whose offset is "
            f"more than {params['offset_switch']:g} x the box width from the median SGBM disparity on its mask "
            f"(init-disparity, at least {params['offset_min_pixels']} pixels) is moved to that offset "
            f"(`[predict_idisp] offset_prior = \"sgbm\"`: {moved} of {rois} pairs on train and val): iDispNet "
            f"corrects +-14 % of the width at most. The paper crops at Stereo R-CNN's pairs.")


def inference_runtime(box3d: Artifact) -> list[dict]:
    """Seconds per frame of the inference chain behind ``box3d`` (predict-box3d-detected), from its
    stages' manifests: 2D detection (and its parts), iDispNet on the detected RoIs, 3D detection,
    and their sum (None, with the stages named, where a stage recorded no figure); each stage's
    torch threads beside it."""
    clouds = box3d.input("predict-idisp-detected")
    detect = clouds.input("predict-2d")
    rows = []
    parts = detect.summary.get("seconds_per_frame_parts") or {}
    rows.append({"part": "2D detection (stereo Mask R-CNN)", "stage": detect.stage,
                 "seconds_per_frame": detect.summary.get("seconds_per_frame"),
                 "threads": (detect.manifest.get("params") or {}).get("threads"),
                 "detail": ", ".join(f"{k} {v:.3f}" for k, v in parts.items() if v is not None)})
    if (clouds.manifest.get("params") or {}).get("offset_prior") == "sgbm":
        sgbm = clouds.input("init-disparity")
        rows.append({"part": "SGBM offset prior (the pairs' placement)", "stage": sgbm.stage,
                     "seconds_per_frame": sgbm.summary.get("seconds_per_frame"), "threads": 1,
                     "detail": "OpenCV SGBM and its left-right check on the pair"})
    for art, name in ((clouds, "iDispNet on the detected RoIs (crop, network, back-projection)"),
                      (box3d, "3D detection")):
        rows.append({"part": name, "stage": art.stage, "seconds_per_frame": art.summary.get("seconds_per_frame"),
                     "threads": (art.manifest.get("params") or {}).get("threads"), "detail": ""})
    missing = [r["stage"] for r in rows if r["seconds_per_frame"] is None]
    whole = None if missing else float(sum(r["seconds_per_frame"] for r in rows))
    rows.append({"part": "the whole chain", "stage": "", "seconds_per_frame": whole, "threads": None,
                 "detail": f"unknown: {', '.join(missing)} recorded no seconds_per_frame" if missing else ""})
    return rows


INFERENCE_COLUMNS = [("part", "part", ""), ("stage", "stage", ""), ("seconds_per_frame", "s per frame", ".3f"),
                     ("threads", "threads", "d"), ("detail", "parts (s)", "")]


def _markdown_table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    head = "| " + " | ".join(title for _, title, _ in columns) + " |"
    rule = "|" + "|".join("---" for _ in columns) + "|"
    body = []
    for r in rows:
        cells = []
        for key, _, fmt in columns:
            v = r.get(key)
            cells.append("" if v is None or (isinstance(v, float) and np.isnan(v)) else format(v, fmt))
        body.append("| " + " | ".join(cells) + " |")
    return "\n".join([head, rule, *body])


DISPARITY_COLUMNS = [("method", "method", ""), ("reference", "reference", ""), ("region", "pixels", ""),
                     ("object_epe", "object EPE (px)", ".3f"), ("pixel_epe", "pixel EPE (px)", ".3f"),
                     ("depth_rmse", "depth RMSE (m)", ".3f"), ("d1", "D1", ".2%"), ("density", "density", ".3f"),
                     ("instances", "instances", "d")]
TABLE3_COLUMNS = [DISPARITY_COLUMNS[1], DISPARITY_COLUMNS[0], *DISPARITY_COLUMNS[3:]]
BIAS_COLUMNS = [("method", "method", ""), ("reference", "reference", ""), ("depth", "depth", ""),
                ("cars", "cars", "d"), ("median_bias", "median bias (px)", "+.3f"),
                ("median_abs_bias", "median abs bias (px)", ".3f"), ("bias_spread", "spread (px)", ".3f"),
                ("share_over_1px", "off > 1 px", ".1%"), ("median_depth_error", "depth error (m)", ".3f")]
CAR_BIAS_SCHEMA = pa.schema([("image_id", pa.string()), ("car", pa.int64()), ("method", pa.string()),
                             ("reference", pa.string()), ("bias", pa.float64()), ("disparity", pa.float64()),
                             ("depth", pa.float64()), ("pixels", pa.int64())])
RUNTIME_COLUMNS = [("stage", "stage", ""), ("version", "version", ""), ("items", "items", "d"),
                   ("wall_seconds", "wall (s)", ".1f"), ("seconds_per_item", "s per item", ".3f")]


def _run(ctx: StageContext) -> dict:
    t0 = time.perf_counter()
    frames = _frames(ctx)
    disparity, cars = _disparity_table(ctx, frames)
    detection, curves = _detection_table(ctx, frames)
    precision_recall(curves, ctx.output("pr_png"), "Car AP_3d @0.7, moderate: precision against recall (R40 samples)")
    preview_ids = _frame_previews(ctx, frames, ctx.output("frames_png"))
    summary_extra = {"preview_frames": preview_ids}
    runtime = _runtime_table(ctx)
    write_table(ctx.output("disparity"), disparity)
    write_table(ctx.output("car_bias"), cars, schema=CAR_BIAS_SCHEMA)
    bias_vs_depth(cars, ctx.output("bias_png"))
    write_table(ctx.output("detection"), detection)
    write_table(ctx.output("runtime"), runtime)
    table3 = table3_rows(disparity)
    errors = list({r["method"]: r for r in detection}.values())
    md = [f"# Evaluation ({ctx.params.split}: {len(frames)} frames)", "",
          "## Table 1: 3D detection, Car (R11, the paper's val table)", "",
          "The devkit's AP_bev and AP_3d (easy / moderate / hard) at IoU 0.7 and 0.5; `found @0.7`: the "
          "share of GT cars a detection matches at 3D IoU >= 0.7.", "",
          _table1_markdown(detection, "R11"), "", "The same with 40 recall positions (R40):", "",
          _table1_markdown(detection, "R40"), "",
          pair_placement(ctx.inputs["predict-idisp-detected"]), "",
          "The paper's claims on these rows:", "", _markdown_table(claims(detection), CLAIM_COLUMNS), "",
          *(() if VOB_ROW in dict(detection_rows(ctx.extra["pseudo_gt"].variant, ctx.params.vob_row)) else (
              "Ours (vob) and its claim (pob >= 95 % of vob) are not in this evaluation: `make vob-row` "
              "builds them (evaluate.vob_row = true, the -vob stages).", "")),
          "Box errors: medians over the detections matched at 3D IoU >= 0.25 (depth: along the car's "
          "viewing ray in the ground plane; lateral: across it).", "",
          _markdown_table(errors, BOX_ERROR_COLUMNS), "",
          "## Table 3: disparity on the same object pixels", "",
          "(The paper's numbering; reports before evaluate version 5 called it Table 2.)", "",
          "Every method on the pixels of each reference car where iDispNet predicted that car "
          "(`idisp_pixels`). References: the synthetic world's exact disparity, the pseudo-GT, LiDAR.", "",
          _markdown_table(table3, TABLE3_COLUMNS), "",
          "## Disparity on object pixels, every reading", "",
          "Object EPE: mean error per car, then over cars; pixel EPE: over all pixels; D1: error > 3 px "
          "and > 5 %. `instance`: a car's pseudo-GT where its mask agrees with the reference mask; "
          "`full_frame`: the map whatever instance it shows.", "",
          _markdown_table(disparity, DISPARITY_COLUMNS), "",
          "## Per-car disparity bias against depth", "",
          "Each reference car's signed mean error (method - reference) over its pixels the method covers; "
          "at AP_3d 0.7 a car's bias, not its per-pixel noise, decides the box (0.1 px is about 0.1 m at "
          "20 m). `idispnet`: on the pseudo-GT RoIs; `idispnet_detected`: on predict-2d's RoIs and masks, "
          "each car on the pixels of its own detection (the one whose mask covers most of it: a car's "
          "pixels in a neighbour's mask measure that mask); the full-frame maps on every car pixel they "
          "cover. Spread: the median distance of a car's bias from its bin's median, what a 3D detector "
          "trained on the method's clouds cannot learn away (a bias shared by every car it can); off > 1 "
          "px: the share of cars whose |bias| exceeds 1 px. Depth error: what the bias alone does to a car "
          "at its disparity.", "",
          _markdown_table(bias_by_depth(cars), BIAS_COLUMNS), "",
          "## Table 4: inference runtime per frame", "",
          "The chain `disprcnn infer` runs, as the DAG's stages timed it on this machine (CPU, the stages' "
          "torch threads; the paper's figures are for a GPU and KITTI's frames).", "",
          _markdown_table(inference_runtime(ctx.inputs["predict-box3d-detected"]), INFERENCE_COLUMNS), "",
          "## Runtime of every stage", "", _markdown_table(runtime, RUNTIME_COLUMNS), ""]
    atomic_write_text(ctx.output("report_md"), "\n".join(md))
    _write_html(ctx, "\n".join(md))
    best = {(r["method"], r["reference"], r["region"]): r for r in disparity}
    summary: dict = {"split": ctx.params.split, "frames": len(frames), "seconds": round(time.perf_counter() - t0, 2),
                     **summary_extra}
    for key in (("pseudo_gt", "exact", "instance"), ("sgbm", "exact", "full_frame"),
                ("pseudo_gt", "lidar", "instance"), ("sgbm", "lidar", "full_frame")):
        if key in best:
            summary["_".join(key) + "_object_epe"] = round(best[key]["object_epe"], 4)
    for r in table3:
        summary[f"table3_{r['method']}_{r['reference']}_object_epe"] = round(r["object_epe"], 4)
    for r in detection:
        if r["iou"] == 0.7:
            key = f"table1_{r['stage']}_ap_{r['metric']}_{r['definition']}_0.7"
            summary[key] = [r["easy"], r["moderate"], r["hard"]]
    for r in errors:
        summary[f"table1_{r['stage']}_found_share_0_7"] = round(r["found_share_0_7"], 4)
    for method in BIAS_METHODS:
        bias = [c["bias"] for c in cars if c["method"] == method]
        if bias:
            summary[f"car_bias_{method}_median_abs"] = round(float(np.median(np.abs(bias))), 4)
    for c in claims(detection):
        summary.setdefault("table1_claims", {})[c["claim"]] = c["holds"]
    for reference in ("exact", "pseudo_gt", "lidar"):
        gain = idisp_gain(table3, reference)
        if gain is not None:
            summary[f"table3_idispnet_gain_vs_best_full_frame_{reference}"] = round(gain, 4)
    return summary


FULL_FRAME_METHODS = ("sgbm", "fullframe_net")


def table3_rows(disparity: list[dict]) -> list[dict]:
    """The ``idisp_pixels`` rows, ordered by reference then method (paper Table 3's layout)."""
    order = {m: i for i, m in enumerate(("idispnet", *FULL_FRAME_METHODS, "pseudo_gt"))}
    refs = {r: i for i, r in enumerate(("exact", "pseudo_gt", "lidar"))}
    rows = [r for r in disparity if r["region"] == "idisp_pixels"]
    return sorted(rows, key=lambda r: (refs.get(r["reference"], 9), order.get(r["method"], 9)))


def idisp_gain(table3: list[dict], reference: str) -> float | None:
    """1 - iDispNet's object EPE / the best full-frame method's, against one reference."""
    by = {r["method"]: r["object_epe"] for r in table3 if r["reference"] == reference}
    base = [by[m] for m in FULL_FRAME_METHODS if m in by and np.isfinite(by[m])]
    if "idispnet" not in by or not base:
        return None
    return 1.0 - by["idispnet"] / min(base)


def _write_html(ctx: StageContext, markdown_text: str) -> None:
    """A self-contained page: the report rendered by the ``markdown`` package (its tables
    extension), the bias plot and a pseudo-GT preview inlined."""
    png = ctx.output("preview")
    pseudo_gt_preview(ctx.inputs["render-pseudo-gt"], png)
    body = markdown.markdown(markdown_text, extensions=["tables"], output_format="html")
    images = ""
    shown = (("Table 1: precision against recall", ctx.output("pr_png")),
             ("Ours on a few frames (green: GT, orange: predicted)", ctx.output("frames_png")),
             ("Per-car disparity bias against depth", ctx.output("bias_png")), ("Pseudo-GT preview", png))
    for title, path in shown:
        data = base64.b64encode(path.read_bytes()).decode()
        images += (f"<h2>{title}</h2>\n"
                   f"<img style='max-width:100%' alt='{title.lower()}' src='data:image/png;base64,{data}'>\n")
    page = ("<!doctype html>\n<html><head><meta charset='utf-8'><title>Disp R-CNN evaluation</title>\n"
            "<style>body{font-family:sans-serif;max-width:1300px;margin:2em auto}"
            "table{border-collapse:collapse;margin:1em 0}"
            "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#f3f3f3}</style>"
            f"</head><body>\n{body}\n{images}</body></html>\n")
    atomic_write_text(ctx.output("report_html"), page)


def _preview(evaluation: Artifact, png: Path, item: str | None = None, instance: str | None = None) -> None:
    evaluation.read("preview", None, lambda path: shutil.copyfile(path, png))


OUTPUTS = (
    Output("disparity", "disparity.parquet", "table",
           description="per (method, reference, region): pooled object-pixel metrics"),
    Output("detection", "detection.parquet", "table",
           description="per Table 1 row, AP definition, metric (bev, 3d) and IoU: Car APs, share found, box errors"),
    Output("runtime", "runtime.parquet", "table", description="per upstream stage: version, items, wall seconds"),
    Output("report_md", "report.md", "text", description="the tables as Markdown"),
    Output("report_html", "report.html", "text", description="the report as a self-contained page"),
    Output("preview", "pseudo_gt_preview.png", "png", description="a pseudo-GT frame"),
    Output("car_bias", "car_bias.parquet", "table",
           description="per reference car and disparity method: signed mean bias (px), depth (m), pixels"),
    Output("bias_png", "bias_vs_depth.png", "png", description="each car's disparity bias against its depth"),
    Output("pr_png", "precision_recall.png", "png", description="Table 1's rows: AP_3d @0.7 moderate PR curves"),
    Output("frames_png", "frames_3d.png", "png",
           description="a few frames: GT and ours' 3D boxes on the left image and in a bird's-eye view"),
)


STAGE = Stage(
    name="evaluate",
    section="evaluate",
    params_cls=EvaluateParams,
    code_version=CODE_VERSION,
    upstream=_upstream,
    outputs=OUTPUTS,
    reads=("pseudo_gt",),
    run=_run,
    preview=_preview,
    description="Disparity quality on object pixels against every reference, KITTI AP, runtime; report.",
)
