"""``fit-shapes``: a shape code z per labelled car, fitted to its points (Disp R-CNN §3.3).

Points come from LiDAR (``pseudo_gt.variant = "vob"``) or from the init-disparity map back-projected
inside the car's 2D box (``"pob"``, no LiDAR at all); either way those inside the GT 3D box
(enlarged by ``box_enlarge``, bottom raised by ``ground_clearance``), in the box's object frame. z
minimises w_pc L_pc + w_dim L_dim + w_z L_z + w_free L_free (``shape_prior.objective``) with the
batched Levenberg-Marquardt solver (``shape_prior.solver``): every instance of a chunk of frames in one
vectorised solve. Fewer than ``min_points`` points: the mean shape (z = 0, as in the paper; the
box's mean shape under ``size_prior``).

``size_prior`` (on in the profiles): L_z is the prior of z *given the car's box*
(``shape_prior.pca.SizePrior``, regressed over the library's models and their boxes) instead of
the PCA's zero-mean prior. A metric basis spends its first components on size (on the demo library
the box explains 96 % and 86 % of the first two components' variance), which the labelled box
already tells; with the prior the points pay for shape alone, every fit starts from the box's mean
shape, and a car with too few points gets that shape (z = its prior mean) instead of the library's
mean. The shapes stay metric (DESIGN.md §4): the box informs the prior, it does not rescale the
shape. Real labels are drawn larger than their cars: ``box_margin`` (the mean excess) and
``box_noise`` (its spread) condition the prior on such a label rather than on the car's own box.

L_free (ours; weight ``w_free_lidar`` for vob, ``w_free_stereo`` for pob, 0 = the paper's
objective): the space crossed by the sensor's rays that pass through the box and return beyond
it (from the LiDAR to its returns; from camera 2 through every stereo pixel;
``kitti.instance_points.FrameRays``) is empty, and L_free keeps the shape out of it. The points
say where a car's surface is, but nothing in the paper's objective says where it is not: a shape
filled out to the prior's mean covers the car behind it, the road seen past its roof or through a
pickup's bed, and those pixels take the wrong car's disparity. A ray counts if it leaves the box
``free_margin`` metres before its return (the return's own noise); samples every ``free_step``
metres, at most ``max_free_points`` per car. On in demo for LiDAR only: stereo rays that miss a
glossy car carve it away; off in the paper profile, where it cost the real fixtures (README).

Shapes moved within their boxes (ours; ``shift_rounds`` > 0, on in the paper profile): a real
label is drawn larger than its car and not always around its middle (the fixtures' car 2:2 has
its rear 25 cm inside the label), and a shape centred in such a box cannot reach the points at
the end the label overhangs. Each shape gets an offset s in its box (object frame; a Gaussian
prior of spread ``shift_sigma``, 0 along an axis keeps it there). Per round, s is solved at the
current z (``ShapeFitProblem.shift_fit``: the points, free space and prior; L_dim has no gradient
in s), then z at that s; an instance keeps the round only if its whole L went down. ``shift`` and
``l_shift`` are recorded; render-pseudo-gt moves the mesh (and its box cut) by the shift. Not with
``box_normalise``, whose shapes are not metric.

``box_normalise`` (off by default: DESIGN.md §4 keeps shapes metric, not rescaled to the box): each
car is fitted in its box scaled per axis to the basis's reference box (``shape_prior.pca``: the
library's mean car), points and box alike, so the box gives the size and z the shape;
``shape_scale`` records the (x, y, z) factors (ones when off), and render-pseudo-gt divides the mesh
by them. Without it a car of a size the library lacks (a 2.5 m city car) cannot be fitted.

Every label line except DontCare gets a row: status ``ok``, ``mean_shape`` (too few points),
``no_points``, ``diverged`` (the solver failed or went outside the basis's reach), ``bad_box`` (a
zero or non-finite size) or ``unsupported_class`` (a class the basis does not model).

Output: ``instances.parquet`` (one row per instance: image id, label line, class, status, the K
coefficients, the shift, every loss term before and after, iterations (the z-solves' of every round),
termination, points used, fit time),
``points/<image_id>.npz`` (the object-frame points each instance was fitted to, before the
``shape_scale``). The free-space samples are only counted (``n_free_points``): ``free_space_of``
regenerates them.
"""
from __future__ import annotations

import dataclasses
import zlib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fileio.arrays import save_npz, write_table
from kitti.formats import KittiFormatError, KittiLayout, read_calib, read_label, read_velodyne_finite
from kitti.geometry import Boxes3D, hwl_to_xyz
from kitti.instance_points import FramePoints, FrameRays, disparity_points, points_in_object_frame, subsample
from pipeline.catalog import Artifact, Output
from pipeline.stage import Stage, StageContext
from readers.outputs import frames, kitti_root, load_basis, load_disparity, load_instances, load_points
from readers.sections import LIDAR_POINTS, point_source_upstream
from shape_prior.fitting import TERM_KEYS, FitSettings, build_problem, fit_batch, shape_scale
from shape_prior.objective import FitWeights
from shape_prior.solver import TERMINATION
from viz.previews import fit_views

CODE_VERSION = 10



@dataclass(frozen=True)
class FitShapesParams:
    k: int
    w_pc: float
    w_dim: float
    w_z: float
    min_points: int
    max_points: int
    box_enlarge: float
    ground_clearance: float
    classes: tuple[str, ...]
    max_iterations: int
    reach_sigmas: float
    # Fit each car in its box scaled to the basis's reference box (see the module doc).
    box_normalise: bool
    # L_z as the prior of z given the box (see the module doc).
    size_prior: bool
    # Metres (h, w, l): the labelled box's standard deviation about the car's own box.
    box_noise: tuple[float, float, float]
    # Metres (h, w, l): how much larger than the car's own box a label is drawn, on average.
    box_margin: tuple[float, float, float]
    # L_free, the rays' free space inside the box (see the module doc), per point source; 0: off.
    w_free_lidar: float
    w_free_stereo: float
    free_margin: float
    free_step: float
    max_free_points: int
    # Metres (h, w, l): the prior's spread of a car's centre about its label's (see the module
    # doc); shift_rounds alternations of a shift step and a z-solve, 0: shapes centred in their boxes.
    shift_sigma: tuple[float, float, float]
    shift_rounds: int
    # A round that lowers a car's objective by less than this share ends its rounds (kept, settled).
    shift_settled: float
    seed: int

    def __post_init__(self) -> None:
        if self.k < 1 or self.min_points < 0 or self.max_points < max(1, self.min_points):
            raise ValueError("k >= 1 and 0 <= min_points <= max_points required")
        if min(self.w_pc, self.w_dim, self.w_z) < 0 or self.w_pc == 0:
            raise ValueError("weights must be >= 0 and w_pc > 0")
        if self.box_enlarge < 0 or self.max_iterations < 1 or self.reach_sigmas <= 0:
            raise ValueError("box_enlarge >= 0, max_iterations >= 1, reach_sigmas > 0 required")
        if len(self.box_noise) != 3 or not all(np.isfinite(v) and v >= 0 for v in self.box_noise):
            raise ValueError("box_noise must be three standard deviations >= 0 in metres (h, w, l), "
                             f"got {self.box_noise}")
        if len(self.box_margin) != 3 or not all(np.isfinite(v) for v in self.box_margin):
            raise ValueError(f"box_margin must be three lengths in metres (h, w, l), got {self.box_margin}")
        free = (self.w_free_lidar, self.w_free_stereo, self.free_margin, self.free_step, self.max_free_points)
        non_negative = all(np.isfinite(v) and v >= 0 for v in (self.w_free_lidar, self.w_free_stereo, self.free_margin))
        if not (non_negative and np.isfinite(self.free_step) and self.free_step > 0 and self.max_free_points >= 0):
            raise ValueError("w_free_lidar >= 0, w_free_stereo >= 0, free_margin >= 0, free_step > 0 and "
                             f"max_free_points >= 0 required, got {free}")
        if len(self.shift_sigma) != 3 or not all(np.isfinite(v) and v >= 0 for v in self.shift_sigma):
            raise ValueError(f"shift_sigma must be three standard deviations >= 0 in metres (h, w, l), "
                             f"got {self.shift_sigma}")
        if self.shift_rounds < 0 or (self.shift_rounds and not any(v > 0 for v in self.shift_sigma)):
            raise ValueError(f"shift_rounds must be >= 0, and > 0 only with a shift_sigma above 0, "
                             f"got {self.shift_rounds} with {self.shift_sigma}")
        if not (np.isfinite(self.shift_settled) and 0 <= self.shift_settled < 1):
            raise ValueError(f"shift_settled must be a share in [0, 1), got {self.shift_settled}")
        if self.shift_rounds and self.box_normalise:
            raise ValueError("shift_rounds > 0 and box_normalise exclude each other: a shift is metric, "
                             "a box-normalised shape is not")

    @property
    def shift_sigma_xyz(self) -> tuple[float, float, float] | None:
        """``shift_sigma`` along the object frame's x (l), y (h), z (w); None when shifts are off."""
        return tuple(float(v) for v in hwl_to_xyz(self.shift_sigma)) if self.shift_rounds else None

    def w_free(self, variant: str) -> float:
        """L_free's weight for a point source (``pseudo_gt.variant``)."""
        return self.w_free_lidar if variant == "vob" else self.w_free_stereo


def _upstream(config) -> tuple[str, ...]:
    return ("dataset", "shape-basis") + point_source_upstream(config)


def _items(ctx: StageContext) -> list[str]:
    return [f["image_id"] for f in frames(ctx.inputs["dataset"], ok_only=True)]


def _basis(ctx: StageContext):
    basis = load_basis(ctx.inputs["shape-basis"])
    if ctx.params.k > basis.n_components:
        raise ValueError(f"fit_shapes.k = {ctx.params.k} but the shape basis has {basis.n_components} components")
    if ctx.params.box_normalise and basis.reference_dims is None:
        raise ValueError("fit_shapes.box_normalise needs a shape basis with reference_dims "
                         "(built by this version of shape-basis)")
    if ctx.params.size_prior and basis.model_dims is None:
        raise ValueError("fit_shapes.size_prior needs a shape basis that records its models' boxes "
                         "(built by this version of shape-basis)")
    return basis


def _row(image_id: str, line: int, rec, k: int) -> dict:
    return {"image_id": image_id, "line": line, "type": rec.type, "status": "ok", "reason": "",
            "h": float(rec.dimensions[0]), "w": float(rec.dimensions[1]), "l": float(rec.dimensions[2]),
            "loc_x": float(rec.location[0]), "loc_y": float(rec.location[1]), "loc_z": float(rec.location[2]),
            "ry": float(rec.rotation_y),
            "n_points": 0, "n_points_in_box": 0, "n_free_points": 0, "z": [0.0] * k, "shape_scale": [1.0, 1.0, 1.0],
            "shift": [0.0, 0.0, 0.0],
            "l_pc_initial": 0.0, "l_dim_initial": 0.0, "l_z_initial": 0.0, "l_free_initial": 0.0,
            "l_shift_initial": 0.0, "loss_initial": 0.0,
            "l_pc": 0.0, "l_dim": 0.0, "l_z": 0.0, "l_free": 0.0, "l_shift": 0.0, "loss": 0.0,
            "iterations": 0, "termination": "", "fit_seconds": 0.0}


def fit_settings(params: FitShapesParams, variant: str) -> FitSettings:
    """The profile's fit settings for a point source (``pseudo_gt.variant``)."""
    return FitSettings(params.k, FitWeights(params.w_pc, params.w_dim, params.w_z, params.w_free(variant)),
                       params.reach_sigmas, params.max_iterations,
                       (params.box_noise, params.box_margin) if params.size_prior else None,
                       params.shift_sigma_xyz, params.shift_rounds, params.shift_settled)


def fit_problem(basis, params: FitShapesParams, variant: str, rows: list[dict], points: list[np.ndarray],
                free: list[np.ndarray] | None = None, shifts: np.ndarray | None = None):
    """The ``ShapeFitProblem`` fit-shapes solves for instance rows, their object-frame points and
    free-space samples (``instance_inputs``), and each shape's ``shifts`` (B, 3) in its box (the
    rows' ``shift`` by default). The solver benchmark and the tests rebuild the stage's problem
    with it."""
    if shifts is None:
        shifts = np.array([r["shift"] for r in rows], float).reshape(-1, 3)
    dims = np.array([[r["h"], r["w"], r["l"]] for r in rows], float).reshape(-1, 3)
    scales = np.array([r["shape_scale"] for r in rows], float).reshape(-1, 3)
    return build_problem(basis, fit_settings(params, variant), points, dims, scales, free, shifts)


def free_space_of(ctx: StageContext, rows: list[dict]) -> list[np.ndarray]:
    """The free-space samples fit-shapes fitted each of ``rows`` with (instance rows of this
    version; ``ctx`` its context): not stored, as they are thousands per car, but regenerated
    exactly (the same frame rays, the same seeds). The solver benchmark and the tests use them."""
    layout = KittiLayout(kitti_root(ctx.inputs["dataset"]))
    out: dict[tuple[str, int], np.ndarray] = {}
    for image_id in sorted({r["image_id"] for r in rows}):
        labels = read_label(layout.label_2(image_id))
        lines = sorted({r["line"] for r in rows if r["image_id"] == image_id})
        free = instance_inputs(ctx, layout, image_id, read_calib(layout.calib(image_id)),
                               [(ln, labels[ln - 1]) for ln in lines])[2]
        out.update({(image_id, ln): q for ln, q in zip(lines, free)})
    return [out[(r["image_id"], r["line"])] for r in rows]


def instance_inputs(ctx: StageContext, layout, image_id: str, calib, records) -> tuple[list, list, list, int]:
    """(rect points of the frame for vob | the disparity map for pob) -> per-record point arrays,
    their counts inside the box before subsampling, their free-space samples (none where the
    variant's L_free weight is 0), and the non-finite LiDAR rows dropped. ``records``: (label
    line, KittiObject) pairs."""
    p, variant = ctx.params, ctx.extra["pseudo_gt"].variant
    rect = disp = None
    dropped = 0
    if variant == "vob":
        velo = layout.velodyne(image_id)
        if velo.exists():
            xyz, dropped = read_velodyne_finite(velo)
            rect = FramePoints(calib.velo_to_rect(xyz))
        else:
            rect = FramePoints(np.zeros((0, 3)))
        rays = FrameRays(calib.velo_to_rect(np.zeros((1, 3)))[0], rect.points) if p.w_free(variant) > 0 else None
    else:
        disp = load_disparity(ctx.inputs["init-disparity"], image_id)
        rays = None
        if p.w_free(variant) > 0:
            h, w = disp.shape
            rays = FrameRays(calib.camera_center(2), disparity_points(disp, calib, (0, 0, w - 1, h - 1)))
    kept, in_box, free = [], [], []
    for line, rec in records:
        box = Boxes3D([[*rec.location, *rec.dimensions, rec.rotation_y]])
        src = rect.near(box, p.box_enlarge) if variant == "vob" else disparity_points(disp, calib, rec.bbox)
        obj = points_in_object_frame(src, box, p.box_enlarge, p.ground_clearance)
        in_box.append(len(obj))
        seed = [p.seed, zlib.crc32(image_id.encode()), line]
        kept.append(subsample(obj, p.max_points, seed))
        free.append(np.zeros((0, 3)) if rays is None else
                    rays.free_space(box, p.free_margin, p.free_step, p.ground_clearance, p.max_free_points, seed + [1]))
    return kept, in_box, free, dropped


def _process(ctx: StageContext, ids: list[str]) -> list[dict]:
    p = ctx.params
    basis = _basis(ctx)
    layout = KittiLayout(kitti_root(ctx.inputs["dataset"]))
    frames, rows, points_of, free_of = [], [], {}, {}
    for image_id in ids:
        frame = {"image_id": image_id, "status": "ok", "error": "", "lidar_nonfinite_dropped": 0, "instances": []}
        frames.append(frame)
        calib = read_calib(layout.calib(image_id))
        labels = read_label(layout.label_2(image_id)) if layout.label_2(image_id).exists() else []
        fittable = []
        for line, rec in enumerate(labels, start=1):
            if rec.type == "DontCare":
                continue
            row = _row(image_id, line, rec, p.k)
            rows.append(row)
            frame["instances"].append(row)
            dims, loc = np.asarray(rec.dimensions), np.asarray(rec.location)
            if rec.type not in p.classes:
                row.update(status="unsupported_class", reason=f"the shape basis models {', '.join(p.classes)}")
            elif not (np.all(np.isfinite(dims)) and np.all(dims > 0) and np.all(np.isfinite(loc))):
                row.update(status="bad_box", reason=f"box size (h, w, l) = {dims.tolist()} must be positive")
            else:
                fittable.append((line, rec, row))
                if p.box_normalise:
                    row["shape_scale"] = shape_scale(dims, basis.reference_dims).tolist()
        try:
            pts, in_box, free, frame["lidar_nonfinite_dropped"] = instance_inputs(
                ctx, layout, image_id, calib, [(ln, rec) for ln, rec, _ in fittable])
        except (KittiFormatError, OSError, ValueError) as err:
            for _, _, row in fittable:
                row.update(status="no_points", reason=f"points unreadable: {err}")
            frame.update(status="error", error=str(err))
            pts, in_box, free, fittable = [], [], [], []
        offsets = [0]
        for (line, rec, row), obj, n_box, q in zip(fittable, pts, in_box, free):
            row.update(n_points=len(obj), n_points_in_box=int(n_box))
            offsets.append(offsets[-1] + len(obj))
            if len(obj) == 0:
                row.update(status="no_points", reason="no point inside the box: the mean shape")
            elif len(obj) < p.min_points:
                row.update(status="mean_shape", reason=f"{len(obj)} points < min_points = {p.min_points}: the mean shape")
            else:
                points_of[_key(row)] = obj
                free_of[_key(row)] = q
                row["n_free_points"] = len(q)
        save_npz(ctx.output("points", image_id),
                 points=np.concatenate(pts).astype(np.float32) if pts else np.zeros((0, 3), np.float32),
                 offsets=np.asarray(offsets, np.int64),
                 lines=np.asarray([ln for ln, _, _ in fittable], np.int64))

    _solve(ctx, basis, [r for r in rows if r["status"] in ("ok", "mean_shape", "no_points")], points_of, free_of)
    return frames


def _key(row: dict) -> tuple[str, int]:
    """An instance's identity: its frame and label line."""
    return row["image_id"], row["line"]


def _loss_columns(terms: dict[str, np.ndarray], i: int) -> dict[str, float]:
    """Instance i's row columns of ``ShapeFitProblem.terms``: each term and ``loss`` (the total)."""
    return {key: float(terms[key][i]) for key in TERM_KEYS} | {"loss": float(terms["total"][i])}


def _solve(ctx: StageContext, basis, boxed: list[dict], points_of: dict[tuple[str, int], np.ndarray],
           free_of: dict[tuple[str, int], np.ndarray]) -> None:
    """Fill in the rows of ``boxed`` instances: the terms at the prior's mean (where every fit
    starts, and the shape of those left without a fit), then one batched solve of those with
    enough points (``points_of`` and their free-space samples ``free_of``, keyed by ``_key``)."""
    if not boxed:
        return
    none = np.zeros((0, 3))
    variant = ctx.extra["pseudo_gt"].variant
    problem = fit_problem(basis, ctx.params, variant, boxed, [points_of.get(_key(r), none) for r in boxed],
                          [free_of.get(_key(r), none) for r in boxed])
    fits = fit_batch(problem, np.array([_key(r) in points_of for r in boxed]), fit_settings(ctx.params, variant))
    for i, r in enumerate(boxed):
        initial = _loss_columns(fits.start_terms, i)
        r.update(initial, z=[float(v) for v in fits.z0[i]], **{f"{key}_initial": v for key, v in initial.items()})
    for j, i in enumerate(fits.fitted):
        r = boxed[i]
        r.update(_loss_columns(fits.terms, j), z=[float(v) for v in fits.x[j]],
                 shift=[float(v) for v in fits.shifts[j]], iterations=int(fits.iterations[j]),
                 termination=TERMINATION[int(fits.termination[j])], fit_seconds=fits.seconds)
        why = fits.diverged(j, ctx.params.reach_sigmas)
        if why is not None:
            r.update(status="diverged", reason=why)


def _finalize(ctx: StageContext, frames: list[dict]) -> dict:
    rows = sorted((r for f in frames for r in f["instances"]), key=lambda r: (r["image_id"], r["line"]))
    write_table(ctx.output("instances"), rows)
    write_table(ctx.output("frames"),
                [{k: v for k, v in f.items() if k != "instances"} | {"instances": len(f["instances"])} for f in frames])
    statuses = dict(Counter(r["status"] for r in rows))
    fitted = [r for r in rows if r["status"] == "ok"]
    summary: dict = {"variant": ctx.extra["pseudo_gt"].variant, "instances": len(rows), "statuses": statuses}
    if fitted:
        summary.update(
            points_median=float(np.median([r["n_points"] for r in fitted])),
            iterations_mean=round(float(np.mean([r["iterations"] for r in fitted])), 2),
            loss_initial_mean=round(float(np.mean([r["loss_initial"] for r in fitted])), 4),
            loss_mean=round(float(np.mean([r["loss"] for r in fitted])), 4),
            l_pc_mean=round(float(np.mean([r["l_pc"] for r in fitted])), 4),
            l_dim_mean=round(float(np.mean([r["l_dim"] for r in fitted])), 4),
            l_z_mean=round(float(np.mean([r["l_z"] for r in fitted])), 4),
            l_free_mean=round(float(np.mean([r["l_free"] for r in fitted])), 4),
            free_points_median=float(np.median([r["n_free_points"] for r in fitted])),
            l_shift_mean=round(float(np.mean([r["l_shift"] for r in fitted])), 4),
            shift_abs_mean_m=[round(float(v), 4) for v in np.mean([np.abs(r["shift"]) for r in fitted], axis=0)],
            fit_ms_per_instance=round(1000 * float(np.mean([r["fit_seconds"] for r in fitted])), 3),
        )
    return summary


def _preview(fit: Artifact, png: Path, item: str | None = None, instance: str | None = None) -> None:
    if instance:  # that instance, whatever its status
        image_id, _, line = instance.partition(":")
        rows = [r for r in load_instances(fit, [image_id]) if str(r["line"]) == line]
        if not rows:
            raise KeyError(f"no instance {instance!r} (IMAGE_ID:LINE, e.g. 000004:2) in {fit.path('instances')}")
    else:  # the fitted instance with the most points (of frame ``item``, when given)
        rows = [r for r in load_instances(fit, [item] if item else None) if r["status"] == "ok"]
        if not rows:
            raise KeyError(f"no fitted instance to draw in {fit.ref}")
    row = max(rows, key=lambda r: r["n_points"])
    basis = load_basis(fit.input("shape-basis"))
    pts = load_points(fit, row["image_id"]).get(row["line"], np.zeros((0, 3)))
    fit_views(basis, np.asarray(row["z"]), pts, (row["h"], row["w"], row["l"]), np.asarray(row["shape_scale"]),
              f"{row['image_id']}:{row['line']}  {row['status']}  {row['n_points']} points  loss {row['loss_initial']:.3f} -> {row['loss']:.3f}",
              png, np.asarray(row.get("shift", (0.0, 0.0, 0.0)), float))  # versions before shifts have none


OUTPUTS = (
    Output("instances", "instances.parquet", "table",
           description="per non-DontCare label line: status, box, points, z, shift, loss terms"),
    Output("points", "points/{item}.npz", "npz", required=False,
           description="the object-frame points each instance was fitted to (readers.outputs.load_points)"),
    Output("frames", "frames.parquet", "table", description="per frame: status, non-finite LiDAR rows dropped"),
)


STAGE = Stage(
    name="fit-shapes",
    section="fit_shapes",
    params_cls=FitShapesParams,
    code_version=CODE_VERSION,
    upstream=_upstream,
    outputs=OUTPUTS,
    reads=("pseudo_gt",),
    items=_items,
    process=_process,
    finalize=_finalize,
    preview=_preview,
    chunk_size=25,
    description="Per-car shape codes fitted to LiDAR (vob) or stereo (pob) points with a batched LM solver.",
)

# Table 1's "Ours (vob)" row starts here: the same fit on LiDAR points, whatever the profile's variant.
VOB_STAGE = dataclasses.replace(
    STAGE, name="fit-shapes-vob", upstream=("dataset", "shape-basis"), pinned={"pseudo_gt": LIDAR_POINTS},
    description="fit-shapes on LiDAR points (vob), for Table 1's Ours (vob) row beside a pob profile.")
