"""How well a shape basis generalises: held-out models projected onto a basis built without them."""
from __future__ import annotations

import numpy as np

from shape_prior.grid import VoxelGrid
from shape_prior.pca import fit_pca
from shape_prior.surface import (
    chamfer_distance,
    field_mesh,
    near_surface_mae,
    volumetric_iou,
)


def heldout_table(fields: np.ndarray, meshes: list[tuple[np.ndarray, np.ndarray]], ids: list[str],
                  grid: VoxelGrid, holdout: float, k_max: int, near_band: float, chamfer_points: int,
                  seed: int, truncation: float | None) -> list[dict]:
    """Per held-out shape and K: the quality of its projection onto a basis built without it.

    K = 0 is the mean shape alone; the row with ``k = -1`` compares the shape's own field (its
    marching-cubes surface) with its mesh, the floor that voxelisation sets for the chamfer.
    """
    m = len(fields)
    n_hold = max(1, int(round(holdout * m)))
    if m - n_hold < 2:
        return []
    order = np.random.default_rng(seed).permutation(m)
    held, train = np.sort(order[:n_hold]), np.sort(order[n_hold:])
    basis = fit_pca(fields[train], grid, [ids[i] for i in train], truncation)
    ks = list(range(0, min(k_max, basis.n_components) + 1))
    rows = []
    for i in held:
        truth = fields[i]
        coeffs = basis.project(truth[None], basis.n_components)[0]
        for k in [-1] + ks:
            rec = truth.reshape(grid.shape) if k < 0 else basis.field(coeffs[:k]).reshape(grid.shape)
            rows.append({
                "model_id": ids[i], "k": k,
                "mae_near": near_surface_mae(rec, truth.reshape(grid.shape), near_band),
                "iou": volumetric_iou(rec, truth.reshape(grid.shape)),
                "chamfer": chamfer_distance(field_mesh(rec, grid), meshes[i], chamfer_points, seed=int(i)),
            })
    return rows


def summarise_heldout(rows: list[dict]) -> list[dict]:
    out = []
    for k in sorted({r["k"] for r in rows}):
        sel = [r for r in rows if r["k"] == k]
        out.append({"k": "own field" if k < 0 else k, "shapes": len(sel),
                    "mae_near_m": round(float(np.mean([r["mae_near"] for r in sel])), 4),
                    "iou": round(float(np.mean([r["iou"] for r in sel])), 4),
                    "chamfer_cm": round(100 * float(np.mean([r["chamfer"] for r in sel])), 3)})
    return out
