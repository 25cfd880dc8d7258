"""``shape-basis``: signed-distance volumes of the CAD library and the PCA shape space over them.

Per model (the per-item part, so ``--workers`` and ``--shard`` apply): the signed distance of its
mesh on the grid of DESIGN.md §4 (``shape_prior.tsdf``: exact point-to-triangle distance, sign by a
ray-parity vote robust to holes, double-sided faces and flipped normals), written to
``fields/<model_id>.npz``. A model that cad-library marked unusable, that does not fit in the grid or
whose field has no inside keeps a status row and stays out of the PCA.

``canonical_size`` (off by default) first scales every model per axis to the library's mean box
(``reference_dims``, recorded in the basis either way): the components then model shape alone, and
fit-shapes takes each car's size from its labelled box (``fit_shapes.box_normalise``). That departs
from DESIGN.md §4 (metric shapes, not rescaled to the box); on the synthetic world, whose labels are
the cars' tight boxes, it cuts the full-frame pseudo-GT error by two thirds, while real KITTI boxes
carry a labelling margin that a shape filling its box exactly cannot follow.

Then (finalize) the PCA over every usable field -> ``shape_basis.npz`` (see ``shape_prior.pca``;
it keeps each model's box and coefficients, from which fit-shapes draws its size prior),
and the held-out quality table: the basis rebuilt on the library minus ``holdout`` of it, each
held-out shape projected onto K = 1..``eval_k_max`` components and compared with its own field and
mesh (mean |SDF error| within ``near_band`` of the surface, volumetric IoU, chamfer distance of the
marching-cubes surface to the mesh) -> ``heldout.parquet`` and the manifest.
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from fileio.arrays import save_npz, write_table
from pipeline.catalog import Artifact, Output
from pipeline.stage import Stage, StageContext
from readers.outputs import load_basis, load_mesh, load_models
from shape_prior.grid import VoxelGrid
from shape_prior.heldout import heldout_table, summarise_heldout
from shape_prior.meshes import rescale
from shape_prior.pca import fit_pca
from shape_prior.tsdf import mesh_sdf
from viz.previews import shape_basis_sheet

CODE_VERSION = 3


@dataclass(frozen=True)
class ShapeBasisParams:
    grid_shape: tuple[int, int, int]
    voxel_size: float
    grid_lower: tuple[float, float, float]
    # metres; 0 = the plain signed distance (as Engelmann et al.'s reference mean shape)
    truncation: float
    # Scale every model to the library's mean (h, w, l) before its field (see the module doc).
    canonical_size: bool
    holdout: float
    eval_k_max: int
    near_band: float
    chamfer_points: int
    seed: int
    # BLAS threads for the PCA and the held-out table: LAPACK's results depend on them in the last
    # bits, so they are part of the version (the per-model fields run one thread per worker anyway).
    threads: int

    def __post_init__(self) -> None:
        self.grid()  # validates the grid
        if self.truncation < 0:
            raise ValueError("truncation must be >= 0 (0 = no truncation)")
        if not 0 < self.holdout < 1:
            raise ValueError("holdout must be a fraction in (0, 1)")
        if self.eval_k_max < 1 or self.chamfer_points < 100 or self.near_band <= 0 or self.threads < 1:
            raise ValueError("eval_k_max >= 1, chamfer_points >= 100, near_band > 0 and threads >= 1 required")

    def grid(self) -> VoxelGrid:
        return VoxelGrid(self.grid_shape, self.voxel_size, self.grid_lower)


def _models(ctx: StageContext) -> dict[str, dict]:
    return {r["model_id"]: r for r in load_models(ctx.inputs["cad-library"])}


def _items(ctx: StageContext) -> list[str]:
    return sorted(_models(ctx))


def reference_dims(models: dict[str, dict] | list[dict]) -> tuple[float, float, float]:
    """(h, w, l): the mean box of the library's usable models (cad-library's measured sizes)."""
    rows = [r for r in (models.values() if isinstance(models, dict) else models) if r["status"] == "ok"]
    if not rows:
        raise ValueError("no usable model in the CAD library: no reference size")
    return tuple(float(np.mean([r[key] for r in rows])) for key in ("height", "width", "length"))


def _canonical_box(ctx: StageContext, models: dict[str, dict]) -> tuple[float, float, float] | None:
    """The (h, w, l) every model is scaled to (all of cad-library's usable models, known per item),
    or None for native sizes."""
    return reference_dims(models) if ctx.params.canonical_size else None


def model_mesh(ctx: StageContext, model: dict, box: tuple[float, float, float] | None) -> tuple[np.ndarray, np.ndarray]:
    """A usable model's mesh as the basis sees it: scaled per axis to ``box`` (h, w, l) if given."""
    v, f = load_mesh(ctx.inputs["cad-library"], model)
    if box is not None:
        h, w, l = box
        v, _ = rescale(v, f, dims=(l, w, h))
    return v, f


def _process(ctx: StageContext, ids: list[str]) -> list[dict]:
    p = ctx.params
    grid = p.grid()
    models = _models(ctx)
    box = _canonical_box(ctx, models)
    span_lo = np.asarray(grid.lower) + grid.voxel_size
    span_hi = np.asarray(grid.upper) - grid.voxel_size
    rows = []
    for model_id in ids:
        model = models[model_id]
        row = {"model_id": model_id, "status": "ok", "reason": "", "file": "", "seconds": 0.0,
               "inside_voxels": 0, "volume_m3": 0.0, "sdf_min": 0.0, "sdf_max": 0.0}
        rows.append(row)
        if model["status"] != "ok":
            row.update(status="skipped", reason=f"cad-library: {model['status']}: {model['reason']}")
            continue
        v, f = model_mesh(ctx, model, box)
        lo, hi = v[np.unique(f)].min(axis=0), v[np.unique(f)].max(axis=0)
        if np.any(lo < span_lo) or np.any(hi > span_hi):
            row.update(status="out_of_grid",
                       reason=f"bounds {np.round(lo, 3).tolist()}..{np.round(hi, 3).tolist()} m leave the grid "
                              f"{list(grid.lower)}..{list(grid.upper)} m less one voxel")
            continue
        t0 = time.perf_counter()
        field = mesh_sdf(v, f, grid, truncation=p.truncation or None)
        row["seconds"] = round(time.perf_counter() - t0, 4)
        inside = int(np.count_nonzero(field < 0))
        row.update(inside_voxels=inside, volume_m3=round(inside * grid.voxel_size**3, 4),
                   sdf_min=float(field.min()), sdf_max=float(field.max()))
        if inside == 0:
            row.update(status="no_interior", reason="no voxel centre is inside the mesh (too thin, or open)")
            continue
        path = ctx.output("fields", model_id)
        save_npz(path, field=field.astype(np.float32))
        row["file"] = path.relative_to(ctx.workdir).as_posix()
    return rows


def _finalize(ctx: StageContext, rows: list[dict]) -> dict:
    with threadpool_limits(limits=ctx.params.threads, user_api="blas"):
        return _basis_and_heldout(ctx, rows)


def _basis_and_heldout(ctx: StageContext, rows: list[dict]) -> dict:
    p = ctx.params
    grid = p.grid()
    rows = sorted(rows, key=lambda r: r["model_id"])
    write_table(ctx.output("models"), rows)
    ok = [r for r in rows if r["status"] == "ok"]
    statuses = dict(Counter(r["status"] for r in rows))
    if len(ok) < 2:
        raise ValueError(f"shape-basis: only {len(ok)} usable models of {len(rows)} ({statuses}); "
                         "a PCA needs at least 2 (see models.parquet for the reasons)")
    ids = [r["model_id"] for r in ok]
    fields = np.stack([np.load(ctx.output("fields", r["model_id"]))["field"].reshape(-1) for r in ok])
    truncation = p.truncation or None
    models = _models(ctx)
    box = _canonical_box(ctx, models)
    # Native sizes: the mean box of the models the PCA used.
    ref = box if box is not None else reference_dims([models[i] for i in ids])
    # Each model's box as the basis saw it: its size prior (fit_shapes.size_prior) regresses on them.
    dims = np.array([box if box is not None else [models[i][key] for key in ("height", "width", "length")]
                     for i in ids], np.float64)
    basis = fit_pca(fields, grid, ids, truncation, reference_dims=ref, canonical=p.canonical_size, model_dims=dims)
    basis.save(ctx.output("shape_basis"))

    meshes = [model_mesh(ctx, models[i], box) for i in ids]
    t0 = time.perf_counter()
    held = heldout_table(fields, meshes, ids, grid, p.holdout, p.eval_k_max, p.near_band,
                         p.chamfer_points, p.seed, truncation)
    write_table(ctx.output("heldout"), held)
    table = summarise_heldout(held)
    cum = np.cumsum(basis.explained_variance_ratio)
    at = {r["k"]: r for r in table}
    summary = {
        "models": len(rows), "models_used": len(ok), "statuses": statuses,
        "components": basis.n_components,
        "canonical_size": p.canonical_size, "reference_dims_hwl_m": [round(v, 4) for v in ref],
        "explained_variance_cumulative": [round(float(c), 4) for c in cum[:10]],
        "sigma": [round(float(s), 4) for s in basis.sigma[:10]],
        "mean_sdf_range_m": [round(float(basis.mean.min()), 3), round(float(basis.mean.max()), 3)],
        "tsdf_seconds_per_model": round(float(np.mean([r["seconds"] for r in ok])), 4),
        "heldout_shapes": at[0]["shapes"] if 0 in at else 0,
        "heldout_seconds": round(time.perf_counter() - t0, 2),
        "heldout": table,
    }
    # The share of each of the first components' variance that the box (h, w, l) explains.
    k = min(5, basis.n_components)
    cond_var = np.diag(basis.size_prior(k).covariance)
    summary["box_explained_variance_k5"] = [round(float(v), 4) for v in 1 - cond_var / basis.sigma[:k] ** 2]
    if 5 in at:
        summary.update(iou_k5=at[5]["iou"], chamfer_k5_cm=at[5]["chamfer_cm"], mae_near_k5_m=at[5]["mae_near_m"])
    return summary


def _preview(basis: Artifact, png: Path, item: str | None = None, instance: str | None = None) -> None:
    shape_basis_sheet(load_basis(basis), png)


OUTPUTS = (
    Output("shape_basis", "shape_basis.npz", "npz", description="the PCA shape space (shape_prior.pca.ShapeBasis)"),
    Output("fields", "fields/{item}.npz", "npz", required=False, description="each usable model's signed distance"),
    Output("models", "models.parquet", "table", description="per model: status, seconds, inside voxels, volume"),
    Output("heldout", "heldout.parquet", "table", description="held-out models' error per K"),
)


STAGE = Stage(
    name="shape-basis",
    section="shape_basis",
    params_cls=ShapeBasisParams,
    code_version=CODE_VERSION,
    upstream=("cad-library",),
    outputs=OUTPUTS,
    items=_items,
    process=_process,
    finalize=_finalize,
    preview=_preview,
    chunk_size=10,
    description="Signed-distance volumes of the CAD library and their PCA shape space, with held-out quality.",
)
