"""``cad-library``: the CAD meshes the shape basis is built from.

By default, ``cad.n_models`` procedural cars of the same family as the synthetic scene cars but from
a seed stream the scenes never use (scene cars draw seeds below 2**31; these start at 2**31), as the
paper's Google 3D Warehouse models differ from KITTI's cars. With ``cad.dir`` set, a user's folder of
``.obj/.off/.ply/.glb/.gltf/.stl`` files instead (ShapeNet's ``<synset>/<model>/models/
model_normalized.obj`` layout included), rotated by ``cad.axes`` into the object frame and brought to
metric size by ``cad.unit_scale`` (metres per file unit). Then ``cad.size_rule``, for both sources:
``native`` keeps that size; ``length`` scales each model uniformly to a length drawn from
N(length_mean, length_std); ``dims`` scales per axis to a length, width and height drawn from their
normals (a KITTI-like population from any library). Draws are clipped to two sigma and seeded per
model id. ShapeNet models are unit-normalised, so they need ``length`` or ``dims``.

A mesh that cannot be read or used gets a status row and a reason (see ``shape_prior.meshes``) and
no file; the stage goes on.

Output: ``meshes/<model_id>.<ply|obj>`` in the object frame (x forward, y down, z across, origin at
the bottom centre, metres) and ``models.parquet`` (model id, source, class, seed, dims, checks,
status).
"""
from __future__ import annotations

import hashlib
import zlib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import trimesh

from fileio.arrays import write_table
from fileio.atomic import atomic_write_bytes
from pipeline.catalog import Artifact, Output
from pipeline.config import ConfigError
from pipeline.stage import Stage, StageContext
from readers.outputs import load_mesh, load_models
from shape_prior.meshes import (
    MeshReadError,
    check_mesh,
    find_mesh_files,
    parse_axes,
    read_mesh,
    rescale,
    to_object_frame,
)
from synthetic.cars import make_car
from viz.previews import mesh_gallery

CODE_VERSION = 1
# Scene cars draw their seeds from rng.integers(2**31 - 1); the library's never collide with them.
PROCEDURAL_SEED_BASE = 2**31


@dataclass(frozen=True)
class CadParams:
    dir: str
    n_models: int
    seed: int
    format: Literal["ply", "obj"]
    axes: str
    size_rule: Literal["native", "length", "dims"]
    unit_scale: float
    length_mean: float
    length_std: float
    width_mean: float
    width_std: float
    height_mean: float
    height_std: float
    strict: bool

    def __post_init__(self) -> None:
        if self.n_models < 0 or (not self.dir and self.n_models < 2):
            raise ValueError("n_models must be >= 2 for the procedural library (0 = every file of cad.dir)")
        means = (self.length_mean, self.width_mean, self.height_mean)
        stds = (self.length_std, self.width_std, self.height_std)
        if self.unit_scale <= 0 or min(means) <= 0 or min(stds) < 0:
            raise ValueError("unit_scale and the size means must be positive, the size stds >= 0")
        if max(2 * s / m for s, m in zip(stds, means)) >= 1:
            raise ValueError("a size std must be below half its mean (draws are clipped to 2 sigma)")
        parse_axes(self.axes)  # a bad mapping fails when the profile loads


def _folder(params: CadParams) -> Path:
    root = Path(params.dir).expanduser().resolve()
    if not root.is_dir():
        raise ConfigError(f"cad.dir {params.dir!r} is not a directory")
    return root


def fingerprint_folder(params: CadParams) -> str | None:
    """Content fingerprint of a user's folder: each mesh's path, size and the hash of its first and
    last 64 KiB (whole-file hashes would take minutes on ShapeNet)."""
    if not params.dir:
        return None
    root = _folder(params)
    h = hashlib.sha256()
    for _, path in find_mesh_files(root):
        size = path.stat().st_size
        h.update(f"{path.relative_to(root).as_posix()}\0{size}\0".encode())
        with open(path, "rb") as fh:
            h.update(fh.read(65536))
            if size > 65536:
                fh.seek(max(65536, size - 65536))
                h.update(fh.read())
    return h.hexdigest()[:16]


def _folder_models(params: CadParams) -> list[tuple[str, Path]]:
    files = find_mesh_files(_folder(params))
    if not files:
        raise FileNotFoundError(f"cad.dir {params.dir}: no mesh files ({', '.join(('.obj', '.off', '.ply', '.glb'))} ...)")
    if 0 < params.n_models < len(files):
        pick = np.random.default_rng(params.seed).choice(len(files), size=params.n_models, replace=False)
        files = [files[i] for i in sorted(pick)]
    return files


def _items(ctx: StageContext) -> list[str]:
    p = ctx.params
    if not p.dir:
        return [f"proc-{i:04d}" for i in range(p.n_models)]
    return [model_id for model_id, _ in _folder_models(p)]


def _apply_size_rule(params: CadParams, model_id: str, vertices: np.ndarray, faces: np.ndarray
                     ) -> tuple[np.ndarray, float]:
    """The mesh at the size ``cad.size_rule`` gives, and its length scale factor."""
    if params.size_rule == "native":
        return vertices, 1.0
    rng = np.random.default_rng([params.seed, zlib.crc32(model_id.encode())])
    z = np.clip(rng.standard_normal(3), -2.0, 2.0)
    length = params.length_mean + params.length_std * z[0]
    if params.size_rule == "length":
        v, factors = rescale(vertices, faces, length=length)
    else:
        v, factors = rescale(vertices, faces, dims=(length, params.width_mean + params.width_std * z[1],
                                                    params.height_mean + params.height_std * z[2]))
    return v, float(factors[0])


def _write_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    atomic_write_bytes(path, mesh.export(file_type=path.suffix.lstrip(".")) if path.suffix == ".ply"
                       else mesh.export(file_type="obj", include_normals=False, include_color=False,
                                        include_texture=False).encode())


def _row(model_id: str, source: str) -> dict:
    return {"model_id": model_id, "source": source, "car_class": "", "seed": -1, "status": "ok", "reason": "",
            "file": "", "length": 0.0, "height": 0.0, "width": 0.0, "scale": 1.0, "n_vertices": 0, "n_faces": 0,
            "n_zero_area_faces": 0, "n_nonmanifold_edges": 0, "n_boundary_edges": 0, "watertight": False}


def _finish_row(row: dict, ctx: StageContext, vertices: np.ndarray, faces: np.ndarray, check) -> None:
    row.update(status=check.status, reason=check.reason, n_vertices=check.n_vertices, n_faces=check.n_faces,
               n_zero_area_faces=check.n_zero_area_faces, n_nonmanifold_edges=check.n_nonmanifold_edges,
               n_boundary_edges=check.n_boundary_edges, watertight=check.watertight)
    if check.status != "ok":
        return
    used = vertices[np.unique(faces)]
    ext = used.max(axis=0) - used.min(axis=0)
    row.update(length=float(ext[0]), height=float(ext[1]), width=float(ext[2]))
    path = ctx.output("meshes", f"{row['model_id']}.{ctx.params.format}")
    _write_mesh(path, vertices, faces)
    row["file"] = path.relative_to(ctx.workdir).as_posix()


def _process(ctx: StageContext, ids: list[str]) -> list[dict]:
    p = ctx.params
    rows = []
    if not p.dir:
        for model_id in ids:
            seed = PROCEDURAL_SEED_BASE + p.seed * 1_000_000 + int(model_id.split("-")[1])
            car = make_car(seed)
            row = _row(model_id, "procedural")
            row.update(car_class=car.params.car_class, seed=seed)
            v, f = np.asarray(car.mesh.vertices, float), np.asarray(car.mesh.faces, np.int64)
            check, v, f = check_mesh(v, f, strict=p.strict)
            if check.status == "ok":
                v, row["scale"] = _apply_size_rule(p, model_id, v, f)
            _finish_row(row, ctx, v, f, check)
            rows.append(row)
        return rows
    root = _folder(p)
    paths = dict(_folder_models(p))
    rotation = parse_axes(p.axes)
    for model_id in ids:
        path = paths[model_id]
        row = _row(model_id, path.relative_to(root).as_posix())
        try:
            v, f = read_mesh(path)
        except MeshReadError as err:
            row.update(status="unreadable", reason=err.reason)
            rows.append(row)
            continue
        check, v, f = check_mesh(v, f, strict=p.strict)
        if check.status == "ok":
            v, row["scale"] = _apply_size_rule(p, model_id, to_object_frame(v, f, rotation, p.unit_scale), f)
            row["scale"] *= p.unit_scale
        _finish_row(row, ctx, v, f, check)
        rows.append(row)
    return rows


def _finalize(ctx: StageContext, rows: list[dict]) -> dict:
    write_table(ctx.output("models"), rows)
    ok = [r for r in rows if r["status"] == "ok"]
    statuses = dict(Counter(r["status"] for r in rows))
    summary: dict = {"source": "folder" if ctx.params.dir else "procedural", "models": len(rows),
                     "models_ok": len(ok), "statuses": statuses}
    if ok:
        for dim in ("length", "height", "width"):
            vals = np.array([r[dim] for r in ok])
            summary[f"{dim}_mean"] = round(float(vals.mean()), 4)
            summary[f"{dim}_std"] = round(float(vals.std()), 4)
        classes: dict[str, int] = {}
        for r in ok:
            if r["car_class"]:
                classes[r["car_class"]] = classes.get(r["car_class"], 0) + 1
        if classes:
            summary["classes"] = dict(sorted(classes.items()))
    return summary


def _preview(cad: Artifact, png: Path, item: str | None = None, instance: str | None = None) -> None:
    rows = [r for r in load_models(cad) if r["status"] == "ok"]
    if item:
        rows = [r for r in rows if r["model_id"] == item]
        if not rows:
            raise KeyError(f"no usable model {item!r} in {cad.path('models')}")
    meshes = [(*load_mesh(cad, r), f"{r['model_id']} {r['car_class']}".strip()) for r in rows[:16]]
    mesh_gallery(meshes, png)


OUTPUTS = (
    Output("models", "models.parquet", "table", description="per model: source, size, checks, status"),
    Output("meshes", "meshes/{item}", "mesh", required=False,
           description="each usable mesh in the object frame (.ply or .obj, cad.format)"),
)

STAGE = Stage(
    name="cad-library",
    section="cad",
    params_cls=CadParams,
    code_version=CODE_VERSION,
    outputs=OUTPUTS,
    items=_items,
    process=_process,
    finalize=_finalize,
    fingerprint=fingerprint_folder,
    preview=_preview,
    chunk_size=10,
    description="CAD meshes in the object frame: procedural cars, or a user's folder (cad.dir).",
)
