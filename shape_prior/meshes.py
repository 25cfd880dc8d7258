"""CAD meshes from a user's folder: finding them, reading them, checking them, and bringing them into
the object frame (x along the length, front at +x; y down; z across; origin at the bottom centre).

Real CAD collections (ShapeNet, Google 3D Warehouse exports) are rarely clean: faces duplicated with
reversed winding so both sides render, holes, zero-area slivers, NaNs from broken exporters. Reading
and checking never raise for a bad mesh; they return a status and a reason the stage records.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

MESH_SUFFIXES = (".obj", ".off", ".ply", ".glb", ".gltf", ".stl")

# Object-frame axes (x, y, z) written as signed source axes. ShapeNet's normalised models are y-up
# and face -z, so forward = -z and down = -y; across then follows from the right-hand rule.
AXES_PRESETS = {
    "identity": "x,y,z",
    "shapenet": "-z,-y,-x",
    # y-up models facing +x (many 3D Warehouse exports)
    "y-up-x-forward": "x,-y,-z",
    # z-up models facing +x (Blender's default convention)
    "z-up-x-forward": "x,-z,y",
}

# Mesh statuses that keep a mesh out of the shape basis.
BAD_STATUSES = ("unreadable", "empty", "bad_index", "nan_vertices", "zero_area_faces", "non_manifold", "degenerate")


class MeshReadError(Exception):
    def __init__(self, path: Path, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path, self.reason = Path(path), reason


def find_mesh_files(root: Path) -> list[tuple[str, Path]]:
    """Every mesh file under ``root`` as (model id, path), sorted by path.

    ShapeNet's ``<synset>/<model>/models/model_normalized.obj`` gives the model id ``<model>``;
    other files give their path relative to ``root`` without the suffix, ``/`` written ``__``.
    Ids that would collide (``a.obj`` beside ``a.ply``) keep their suffix.
    """
    root = Path(root)
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    named = []
    for p in files:
        rel = p.relative_to(root)
        if p.parent.name == "models" and p.stem.startswith("model_normalized") and len(rel.parts) >= 3:
            base = p.parent.parent.name
        else:
            base = "__".join(rel.with_suffix("").parts)
        named.append((re.sub(r"[^A-Za-z0-9._-]", "_", base), p))
    counts: dict[str, int] = {}
    for base, _ in named:
        counts[base] = counts.get(base, 0) + 1
    return [(base if counts[base] == 1 else f"{base}_{p.suffix.lower().lstrip('.')}", p) for base, p in named]


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 and faces (F, 3) int64 of a mesh file; multi-part files (glTF
    scenes, OBJ groups) are concatenated with their transforms applied. Nothing is merged or
    repaired here, so that checking sees the file as it is."""
    path = Path(path)
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False, skip_materials=True)
    except Exception as exc:  # trimesh raises many types for broken files
        raise MeshReadError(path, f"cannot read: {type(exc).__name__}: {exc}") from None
    vertices = getattr(loaded, "vertices", None)
    faces = getattr(loaded, "faces", None)
    if vertices is None or faces is None:
        raise MeshReadError(path, f"holds no triangle mesh (read as {type(loaded).__name__})")
    return np.asarray(vertices, dtype=np.float64).reshape(-1, 3), np.asarray(faces, dtype=np.int64).reshape(-1, 3)


@dataclass(frozen=True)
class MeshCheck:
    status: str  # "ok" or one of BAD_STATUSES
    reason: str
    n_vertices: int
    n_faces: int
    n_zero_area_faces: int
    n_nonmanifold_edges: int
    n_boundary_edges: int

    @property
    def watertight(self) -> bool:
        return self.status == "ok" and self.n_boundary_edges == 0 and self.n_nonmanifold_edges == 0


def _edge_counts(faces: np.ndarray) -> tuple[int, int]:
    """(edges used by one face only, edges used by more than two faces), counting undirected edges."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int(np.sum(counts == 1)), int(np.sum(counts > 2))


def check_mesh(vertices: np.ndarray, faces: np.ndarray, strict: bool) -> tuple[MeshCheck, np.ndarray, np.ndarray]:
    """Check a mesh and return (report, vertices, faces) to use.

    Always fatal: no faces, face indices out of range, non-finite vertices, zero extent. With
    ``strict`` (the default profile), zero-area faces and non-manifold edges (an edge shared by more
    than two faces) are fatal too; without it, zero-area faces are dropped and non-manifold edges
    tolerated (the sign test of ``shape_prior.tsdf`` is robust to them), which suits ShapeNet-like
    collections where nearly every model is double-sided.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    nv, nf = len(v), len(f)

    def report(status: str, reason: str, zero: int = 0, nonman: int = 0, boundary: int = 0) -> MeshCheck:
        return MeshCheck(status, reason, nv, nf, zero, nonman, boundary)

    if nf == 0 or nv == 0:
        return report("empty", f"no faces ({nv} vertices, {nf} faces)"), v, f
    if f.min() < 0 or f.max() >= nv:
        return report("bad_index", f"face indices span [{f.min()}, {f.max()}] but there are {nv} vertices"), v, f
    used = np.unique(f)
    bad = ~np.all(np.isfinite(v[used]), axis=1)
    if bad.any():
        first = int(used[np.flatnonzero(bad)[0]])
        return report("nan_vertices", f"{int(bad.sum())} non-finite vertices used by faces (first: vertex {first})"), v, f
    extent = v[used].max(axis=0) - v[used].min(axis=0)
    diag = float(np.linalg.norm(extent))
    if diag == 0 or np.sum(extent > 1e-9 * diag) < 3:
        return report("degenerate", f"the mesh is flat or a point (extent {np.round(extent, 6).tolist()})"), v, f
    tri = v[f]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    zero = area2 <= 1e-12 * diag * diag
    n_zero = int(zero.sum())
    if n_zero == nf:
        return report("degenerate", "every face has zero area", n_zero), v, f
    boundary, nonman = _edge_counts(f[~zero])
    if strict and n_zero:
        return report("zero_area_faces", f"{n_zero} of {nf} faces have zero area", n_zero, nonman, boundary), v, f
    if strict and nonman:
        return report("non_manifold", f"{nonman} edges are shared by more than two faces", n_zero, nonman, boundary), v, f
    note = f"dropped {n_zero} zero-area faces" if n_zero else ""
    return report("ok", note, n_zero, nonman, boundary), v, f[~zero]


def parse_axes(spec: str) -> np.ndarray:
    """The 3x3 signed permutation taking source coordinates to the object frame.

    ``spec`` is a preset name (see ``AXES_PRESETS``) or three signed source axes giving the object
    frame's x (forward), y (down) and z (across), e.g. ``"-z,-y,-x"``. Mirror mappings are refused
    because they turn a mesh inside out.
    """
    text = AXES_PRESETS.get(spec, spec)
    parts = [p.strip().lower() for p in text.split(",")]
    if len(parts) != 3 or any(re.fullmatch(r"[+-]?[xyz]", p) is None for p in parts):
        raise ValueError(f"axes {spec!r}: expected a preset {sorted(AXES_PRESETS)} or three signed axes like '-z,-y,-x'")
    rot = np.zeros((3, 3))
    for row, p in enumerate(parts):
        rot[row, "xyz".index(p[-1])] = -1.0 if p.startswith("-") else 1.0
    if sorted(np.flatnonzero(np.abs(rot).sum(axis=0))) != [0, 1, 2]:
        raise ValueError(f"axes {spec!r}: each source axis must be used once")
    if np.linalg.det(rot) < 0:
        raise ValueError(f"axes {spec!r} is a mirror mapping (determinant -1); flip one axis")
    return rot


def to_object_frame(vertices: np.ndarray, faces: np.ndarray, rotation: np.ndarray, unit_scale: float
                    ) -> np.ndarray:
    """Rotate into the object frame, scale to metres (``unit_scale`` metres per file unit) and place
    the origin at the bottom centre. Only vertices used by faces count for the bounds."""
    v = np.asarray(vertices, float) @ np.asarray(rotation, float).T * float(unit_scale)
    return _bottom_centred(v, faces)


def _bottom_centred(v: np.ndarray, faces: np.ndarray) -> np.ndarray:
    used = v[np.unique(faces)]
    lo, hi = used.min(axis=0), used.max(axis=0)
    # x and z centred; y down, so the bottom is the largest y and goes to 0.
    return v - np.array([(lo[0] + hi[0]) / 2, hi[1], (lo[2] + hi[2]) / 2])


def rescale(vertices: np.ndarray, faces: np.ndarray, length: float | None = None,
            dims: tuple[float, float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """An object-frame mesh scaled uniformly to ``length`` (its x extent), or per axis to ``dims``
    = (length, width, height) along (x, z, y), re-centred at the bottom. Returns (vertices, the
    (x, y, z) scale factors applied)."""
    v = np.asarray(vertices, float)
    used = v[np.unique(faces)]
    ext = used.max(axis=0) - used.min(axis=0)
    if dims is not None:
        factors = np.array([dims[0] / ext[0], dims[2] / ext[1], dims[1] / ext[2]])
    elif length is not None:
        factors = np.full(3, length / ext[0])
    else:
        factors = np.ones(3)
    return _bottom_centred(v * factors, faces), factors
