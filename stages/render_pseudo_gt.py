"""``render-pseudo-gt``: dense instance disparity and masks from the fitted shapes (Disp R-CNN §3.3).

Per image: each fitted instance's field (marching cubes), divided by its fit's ``shape_scale``
(the basis frame back to its own box), is placed by its GT box in the rect frame,
and all of the image's instances are ray cast together from camera 2 (``shape_prior.render``), so
occlusions between them are resolved by depth. That gives the disparity f·B/Z on object pixels, the
instance map (ids = label line numbers, as KITTI's label order), each instance's left 2D box from its
rendered mask, its right-view box (the mesh projected with P3, clipped to the image): KITTI ships no
right-view labels, and the stereo detector needs them; and the stereo RoI pair iDispNet crops: the
mesh vertices camera 2 sees inside its image (occluded ones included) projected with P2 and with
P3, the latter unclipped. Both boxes then frame the same part of the car, so ``b_l - b_r`` is the
disparity of that part's left edge even for a car cut by the image border (clipping both boxes
at the border would set it to 0; the whole projection of a car beside the camera reaches
thousands of pixels out, with the offset of a point half a metre away). Instances fit-shapes left
without a fit (too few points) are rendered with its z for them, the mean shape as in the paper
(or their box's mean shape under ``fit_shapes.size_prior``); diverged ones and unsupported
classes are not. ``clip_to_box`` cuts every shape to its GT box (plus ``clip_margin``) before
marching cubes, the field's intersection with the box's, so no surface reaches out of its box
over a neighbour; ``vertices_inside_box`` is measured on the uncut shape, as fitted. Labelled
objects of ``occluder_classes`` (vans, trucks, people, ...) join the depth test as proxies
(``occluder_mesh``) and are never written, so a car behind one is not painted over it; each car's
``pixels_hidden_by_objects`` counts the pixels they took from it. Then the fit's own source (the
init disparity for pob, the LiDAR for vob) has its say: where it shows a surface clearly in front
of the rendered car (``evidence_margin_px`` and ``evidence_margin_rel``, on ``evidence_support_px``
squares), the pixel leaves the mask (a pole, an unlabelled object, a label missing); each car's
``pixels_removed_by_evidence`` counts them.

Output: ``pseudo_gt/<image_id>.npz`` (``disparity`` float32, 0 = no object; ``instance`` uint16),
``instances.parquet`` (per instance: pixel count, left, right and RoI boxes, mean disparity, the
fraction of mesh vertices inside the GT box) and ``frames.parquet``.

On the synthetic world the finalize step also measures the pseudo-GT against the exact GT on the GT
car pixels (paper Table 3 definitions, ``kitti.disparity_metrics``), and, for pob, the SGBM maps
it was fitted to on the same pixels. That reads the synthetic-only GT after the pseudo-GT is made;
nothing it produces depends on it.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from scipy import ndimage

from fileio.arrays import save_npz, write_table
from kitti.disparity_metrics import DisparityAccumulator, mask_iou, mean_mask_iou
from kitti.formats import KittiLayout, read_calib, read_velodyne_finite
from kitti.geometry import Boxes3D, in_object_box
from kitti.instances import box2d_columns
from pipeline.catalog import Artifact, Output
from pipeline.stage import Stage, StageContext
from readers.outputs import frames, kitti_root, load_basis, load_disparity, load_instances, pseudo_gt_preview
from readers.sections import LIDAR_POINTS, point_source_upstream
from shape_prior.render import (
    InstanceRender,
    in_view,
    mask_boxes,
    nearer_evidence,
    nearest_disparity_map,
    occluder_mesh,
    project_box,
    render_instances,
)
from shape_prior.surface import fitted_mesh
from synthetic.exact_gt import exact_car_truth, exact_objects, has_exact_gt

CODE_VERSION = 11  # 10: labelled non-car objects occlude the cars; 11: the source's nearer surfaces leave the masks
RENDERED = ("ok", "mean_shape", "no_points")


@dataclass(frozen=True)
class RenderPseudoGtParams:
    # Render instances with fewer than fit_shapes.min_points points as the mean shape (the paper).
    render_mean_shapes: bool
    min_depth: float
    # Cut each shape to its GT box enlarged by clip_margin metres before meshing.
    clip_to_box: bool
    clip_margin: float
    # Labelled objects of these classes occlude the cars in the depth test (never written as
    # instances): vehicles as their boxes, people and riders (shape_prior.render.PERSON_CLASSES)
    # as an upright elliptic cylinder inside theirs.
    occluder_classes: tuple[str, ...]
    # A rendered pixel leaves its car's mask where the fit's source (pob: init disparity; vob: the
    # LiDAR, its points spread over evidence_support_px squares) is nearer by more than both margins
    # (px, and a share of the rendered disparity), on evidence_support_px squares at least.
    evidence_rule: bool
    evidence_margin_px: float
    evidence_margin_rel: float
    evidence_support_px: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "occluder_classes", tuple(self.occluder_classes))
        if not (self.evidence_margin_px >= 0 and self.evidence_margin_rel >= 0 and self.evidence_support_px >= 1):
            raise ValueError("evidence_margin_px and evidence_margin_rel must be >= 0, evidence_support_px >= 1")
        if "Car" in self.occluder_classes or "DontCare" in self.occluder_classes:
            raise ValueError("occluder_classes: Car is rendered as an instance, DontCare has no box")
        if self.min_depth <= 0:
            raise ValueError("min_depth > 0 required")
        if not (np.isfinite(self.clip_margin) and self.clip_margin >= 0):
            raise ValueError(f"clip_margin must be a finite number of metres >= 0, got {self.clip_margin}")


def _upstream(config) -> tuple[str, ...]:
    # init-disparity (pob) only for the SGBM rows of the quality table
    return ("dataset", "shape-basis", "fit-shapes") + point_source_upstream(config)


def _items(ctx: StageContext) -> list[str]:
    return [f["image_id"] for f in frames(ctx.inputs["dataset"], ok_only=True)]


def _renders(row: dict, params: RenderPseudoGtParams) -> bool:
    return row["status"] == "ok" or (params.render_mean_shapes and row["status"] in ("mean_shape", "no_points"))


def instance_mesh(basis, row: dict, params: RenderPseudoGtParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An instance row's rendered mesh in its object frame (vertices, faces) and the vertices of
    its fitted shape before the box cut (``shape_prior.surface.fitted_mesh``)."""
    return fitted_mesh(basis, np.asarray(row["z"], float), (row["h"], row["w"], row["l"]), row["shape_scale"],
                       row["shift"], params.clip_margin if params.clip_to_box else None)


def _occluders(rows: list[dict], classes: tuple[str, ...]) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for r in rows:
        box = np.array([r["h"], r["w"], r["l"], r["loc_x"], r["loc_y"], r["loc_z"], r["ry"]], float)
        if r["type"] in classes and np.all(np.isfinite(box)) and np.all(box[:3] > 0):
            out.append(occluder_mesh(r))
    return out


def _source_disparity(ctx: StageContext, layout: KittiLayout, image_id: str, calib, width: int,
                      height: int) -> np.ndarray:
    """The disparity the fit's source shows in image 2 (0 = nothing, also for a frame without a map
    or a scan): pob's init-disparity map;
    vob's LiDAR points projected (nearest per pixel), spread over evidence_support_px squares so
    that the sparse rows of a scan survive the support test."""
    if ctx.extra["pseudo_gt"].variant == "pob":
        try:
            return load_disparity(ctx.inputs["init-disparity"], image_id).astype(np.float64)
        except FileNotFoundError:  # a frame without a map: its init-disparity status says why
            return np.zeros((height, width))
    velo = layout.velodyne(image_id)
    if not velo.exists():
        return np.zeros((height, width))
    xyz, _ = read_velodyne_finite(velo)
    pts = calib.velo_to_rect(xyz)
    pts = pts[pts[:, 2] > ctx.params.min_depth]
    uv, depth = calib.rect_to_img(pts, 2)
    sparse = nearest_disparity_map(uv, calib.fu * calib.baseline / depth, width, height)
    k = ctx.params.evidence_support_px
    return ndimage.maximum_filter(sparse, size=k) if k > 1 else sparse


def _process(ctx: StageContext, ids: list[str]) -> list[dict]:
    p = ctx.params
    basis = load_basis(ctx.inputs["shape-basis"])
    layout = KittiLayout(kitti_root(ctx.inputs["dataset"]))
    by_frame = load_instances(ctx.inputs["fit-shapes"], ids).by_frame()
    sizes = {f["image_id"]: (f["height"], f["width"]) for f in frames(ctx.inputs["dataset"])}
    rows = []
    for image_id in ids:
        t0 = time.perf_counter()
        calib = read_calib(layout.calib(image_id))
        height, width = sizes[image_id]
        insts = [r for r in by_frame.get(image_id, []) if _renders(r, p)]
        meshes, records = [], []
        for r in insts:
            v, f, uncut = instance_mesh(basis, r, p)
            box = Boxes3D.from_rows([r])
            inside = in_object_box(uncut, (r["h"], r["w"], r["l"]))
            rect = box.object_to_rect(v, 0) if len(v) else v
            meshes.append((rect, f, r["line"]))
            records.append((r, rect, float(inside.mean()) if len(uncut) else 0.0))
        occluders = _occluders(by_frame.get(image_id, []), p.occluder_classes)
        rendered = render_instances(meshes, calib.P2, width, height, p.min_depth, occluders)
        hidden = np.bincount(rendered.hidden.ravel().astype(np.int64), minlength=1)
        disparity = np.where(rendered.depth > 0, calib.fu * calib.baseline / np.maximum(rendered.depth, 1e-9), 0.0)
        removed = np.zeros(1, np.int64)
        if p.evidence_rule and (rendered.instance > 0).any():
            evidence = _source_disparity(ctx, layout, image_id, calib, width, height)
            front = nearer_evidence(rendered.instance, disparity, evidence, p.evidence_margin_px,
                                    p.evidence_margin_rel, p.evidence_support_px)
            removed = np.bincount(rendered.instance[front].astype(np.int64), minlength=1)
            rendered = InstanceRender(np.where(front, 0.0, rendered.depth),
                                      np.where(front, 0, rendered.instance).astype(np.uint16), rendered.hidden)
            disparity = np.where(front, 0.0, disparity)
        save_npz(ctx.output("pseudo_gt", image_id), compress=1, disparity=disparity.astype(np.float32),
                 instance=rendered.instance)
        instances = []
        boxes = mask_boxes(rendered.instance)
        flat = rendered.instance.ravel().astype(np.int64)
        counts = np.bincount(flat, minlength=int(flat.max()) + 1)
        sums = np.bincount(flat, weights=disparity.ravel(), minlength=len(counts))
        for r, rect, inside in records:
            line = r["line"]
            n_px = int(counts[line]) if line < len(counts) else 0
            left = boxes.get(line)
            right = project_box(rect, calib.P3, width, height, p.min_depth)
            seen = rect[in_view(rect, calib.P2, width, height, p.min_depth)]
            roi_left = project_box(seen, calib.P2, width, height, p.min_depth, clip=False)
            roi_right = project_box(seen, calib.P3, width, height, p.min_depth, clip=False)
            nan4 = (float("nan"),) * 4
            instances.append({
                "image_id": image_id, "line": r["line"], "fit_status": r["status"],
                "pixels": n_px,
                # pixels a labelled non-car object in front took from this car's rendered surface
                "pixels_hidden_by_objects": int(hidden[line]) if line < len(hidden) else 0,
                # pixels the fit's source showed a nearer surface at, taken out of the mask after the render
                "pixels_removed_by_evidence": int(removed[line]) if line < len(removed) else 0,
                **dict(zip(box2d_columns("left"), left or nan4)),
                **dict(zip(box2d_columns("right"), right or nan4)),
                **dict(zip(box2d_columns("roi_left"), roi_left or nan4)),
                **dict(zip(box2d_columns("roi_right"), roi_right or nan4)),
                "mean_disparity": float(sums[line] / n_px) if n_px else 0.0,
                "vertices_inside_box": inside,
            })
        rows.append({"image_id": image_id, "status": "ok", "instances_rendered": len(records), "occluders": len(occluders),
                     "object_pixels": int((rendered.instance > 0).sum()),
                     "seconds": round(time.perf_counter() - t0, 4), "instances": instances})
    return rows


def evaluate_against_gt(pseudo_gt: Callable[[str], dict], root: Path, image_ids: list[str],
                        sgbm: Artifact | None) -> dict:
    """Pseudo-GT (and the SGBM it was fitted to) against the synthetic world's exact disparity on
    the GT car pixels, two ways:

    * ``instance``: instance disparity, as iDispNet trains on it: car k's pseudo-GT on the pixels
      where the rendered mask of k and the GT mask of k agree (mask disagreement is what ``mask_iou``
      and ``density`` measure);
    * ``full_frame``: the pseudo-GT disparity map, whichever instance it shows, on every GT car
      pixel: a pixel where a neighbour's rendered shape overlaps car k counts with the neighbour's
      disparity, so occlusion boundaries add their depth jumps.

    SGBM is measured on the same pixel sets. ``pseudo_gt(image_id)``: a frame's arrays.

    ``occluded_by_objects`` (where synth-data's objects table says which cars a non-car object
    hides in part) and ``all_cars``: per car, its mask's precision (the share of its pseudo-GT mask
    that is the car in the exact instance map), the mask's EPE (the pseudo-GT against the exact
    disparity on the mask: painting over an occluder shows here) and its object EPE on the GT
    car pixels (full-frame reading), each averaged over the cars with a mask.
    """
    layout = KittiLayout(root)
    names = ("instance", "full_frame") + (("sgbm_instance", "sgbm_full_frame") if sgbm is not None else ())
    acc = {name: DisparityAccumulator() for name in names}
    ious = []
    objects = exact_objects(root)
    per_car: dict[str, list[tuple[float, float, float]]] = {"occluded_by_objects": [], "all_cars": []}
    for image_id in image_ids:
        gt, car_inst, cars = exact_car_truth(root, image_id)
        calib = read_calib(layout.calib(image_id))
        fb = calib.fu * calib.baseline
        z = pseudo_gt(image_id)
        pgt, inst = z["disparity"], z["instance"]
        matched = (inst == car_inst) & (car_inst > 0)
        acc["instance"].add(pgt, gt, car_inst, fb, valid_pred=matched)
        acc["full_frame"].add(pgt, gt, car_inst, fb)
        ious.append(mask_iou(np.where(np.isin(inst, cars), inst, 0), car_inst, match="id"))
        for line in cars:
            mask = inst == line
            if not mask.any():
                continue
            own = car_inst == line
            on_gt = own & (pgt > 0)
            on_mask = mask & (gt > 0)
            stats = (float(own[mask].mean()),
                     float(np.abs(pgt[on_mask] - gt[on_mask]).mean()) if on_mask.any() else float("nan"),
                     float(np.abs(pgt[on_gt] - gt[on_gt]).mean()) if on_gt.any() else float("nan"))
            per_car["all_cars"].append(stats)
            if objects.get((image_id, line), {}).get("hidden_by_others_2", 0):
                per_car["occluded_by_objects"].append(stats)
        if sgbm is not None:
            sgbm_map = load_disparity(sgbm, image_id)
            acc["sgbm_instance"].add(sgbm_map, gt, car_inst, fb, valid_pred=matched)
            acc["sgbm_full_frame"].add(sgbm_map, gt, car_inst, fb)
    out: dict = {"frames": len(image_ids)}
    out.update({name: a.summary() for name, a in acc.items()})
    out["mask_iou"] = mean_mask_iou(ious)
    for name, stats in per_car.items():
        a = np.array(stats, float).reshape(-1, 3)
        out[name] = {"cars": len(a), "mask_precision_mean": round(float(np.nanmean(a[:, 0])), 4) if len(a) else None,
                     "mask_epe_mean": round(float(np.nanmean(a[:, 1])), 4) if len(a) else None,
                     "object_epe_mean": round(float(np.nanmean(a[:, 2])), 4) if len(a) else None}
    return out


def _finalize(ctx: StageContext, rows: list[dict]) -> dict:
    rows = sorted(rows, key=lambda r: r["image_id"])
    instances = [i for r in rows for i in r["instances"]]
    write_table(ctx.output("frames"), [{k: v for k, v in r.items() if k != "instances"} for r in rows])
    write_table(ctx.output("instances"), instances)
    inside = np.array([i["vertices_inside_box"] for i in instances if i["fit_status"] == "ok"])
    summary: dict = {
        "variant": ctx.extra["pseudo_gt"].variant, "frames": len(rows), "instances": len(instances),
        "instances_with_pixels": sum(1 for i in instances if i["pixels"] > 0),
        "seconds_per_frame": round(float(np.mean([r["seconds"] for r in rows])), 4) if rows else 0.0,
        # Paper §4.2: the share of fitted instances with more than 70 % of the mesh inside the box.
        "share_vertices_inside_box_gt_70": round(float(np.mean(inside > 0.7)), 4) if len(inside) else None,
        "vertices_inside_box_mean": round(float(inside.mean()), 4) if len(inside) else None,
    }
    root = kitti_root(ctx.inputs["dataset"])
    if has_exact_gt(root):
        def own(image_id: str) -> dict:  # this version's own files, not yet published
            with np.load(ctx.output("pseudo_gt", image_id)) as z:
                return {k: z[k] for k in z.files}

        quality = evaluate_against_gt(own, root, [r["image_id"] for r in rows], ctx.inputs.get("init-disparity"))
        summary["quality_vs_exact_gt"] = quality
    return summary


def _preview(render: Artifact, png: Path, item: str | None = None, instance: str | None = None) -> None:
    pseudo_gt_preview(render, png, item)


OUTPUTS = (
    Output("pseudo_gt", "pseudo_gt/{item}.npz", "npz", required=False,
           description="disparity float32 (px, image_2, 0 = no object), instance uint16 (label line)"),
    Output("instances", "instances.parquet", "table",
           description="per rendered instance: pixels, left/right boxes, RoI pair, mean disparity"),
    Output("frames", "frames.parquet", "table", description="per frame: instances rendered, object pixels, seconds"),
)


STAGE = Stage(
    name="render-pseudo-gt",
    section="render_pseudo_gt",
    params_cls=RenderPseudoGtParams,
    code_version=CODE_VERSION,
    upstream=_upstream,
    outputs=OUTPUTS,
    reads=("pseudo_gt",),
    items=_items,
    process=_process,
    finalize=_finalize,
    preview=_preview,
    chunk_size=10,
    description="Instance disparity, masks and left/right boxes rendered from the fitted shapes.",
)

VOB_STAGE = dataclasses.replace(
    STAGE, name="render-pseudo-gt-vob", upstream=("dataset", "shape-basis", "fit-shapes-vob"),
    inputs_as={"fit-shapes-vob": "fit-shapes"}, pinned={"pseudo_gt": LIDAR_POINTS},
    description="render-pseudo-gt of fit-shapes-vob's LiDAR fits (Table 1's Ours (vob) row).")
