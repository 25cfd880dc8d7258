"""Reading, checking and orienting user CAD meshes: bad meshes get a status, never an exception."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from shape_prior.meshes import (
    AXES_PRESETS,
    MeshReadError,
    check_mesh,
    find_mesh_files,
    parse_axes,
    read_mesh,
    rescale,
    to_object_frame,
)


def box() -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.box(extents=(4.0, 1.5, 1.8))
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def test_clean_box_is_ok_and_watertight() -> None:
    v, f = box()
    check, v2, f2 = check_mesh(v, f, strict=True)
    assert check.status == "ok" and check.watertight and check.n_faces == 12 and len(f2) == 12


@pytest.mark.parametrize("strict", [True, False])
def test_fatal_defects_whatever_the_policy(strict: bool) -> None:
    v, f = box()
    assert check_mesh(v, f[:0], strict)[0].status == "empty"
    assert check_mesh(v, np.vstack([f, [[0, 1, 99]]]), strict)[0].status == "bad_index"
    bad = v.copy()
    bad[3, 1] = np.nan
    check = check_mesh(bad, f, strict)[0]
    assert check.status == "nan_vertices" and "vertex 3" in check.reason
    flat = v.copy()
    flat[:, 2] = 0.0
    assert check_mesh(flat, f, strict)[0].status == "degenerate"


def test_zero_area_faces_and_non_manifold_edges_depend_on_strict() -> None:
    v, f = box()
    sliver = np.vstack([f, [[0, 0, 1]]])  # a repeated vertex: zero area
    assert check_mesh(v, sliver, strict=True)[0].status == "zero_area_faces"
    check, _, kept = check_mesh(v, sliver, strict=False)
    assert check.status == "ok" and check.n_zero_area_faces == 1 and len(kept) == 12 and "dropped 1" in check.reason
    double = np.vstack([f, f[:, ::-1]])  # double-sided, as ShapeNet models are: every edge used 4 times
    check = check_mesh(v, double, strict=True)[0]
    assert check.status == "non_manifold" and check.n_nonmanifold_edges == 18
    check = check_mesh(v, double, strict=False)[0]
    assert check.status == "ok" and not check.watertight


def test_unreadable_and_faceless_files_raise_read_errors(tmp_path: Path) -> None:
    (tmp_path / "junk.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n")
    with pytest.raises(MeshReadError) as err:
        read_mesh(tmp_path / "junk.ply")
    assert "junk.ply" in str(err.value)
    # Vertices without faces: refused when read, or (some trimesh versions) read as a faceless
    # mesh that the check then calls empty; never a usable mesh.
    (tmp_path / "cloud.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    try:
        v, f = read_mesh(tmp_path / "cloud.obj")
    except MeshReadError as err:
        assert "cloud.obj" in str(err)
    else:
        assert len(f) == 0 and check_mesh(v, f, strict=True)[0].status == "empty"


def test_formats_round_trip(tmp_path: Path) -> None:
    v, f = box()
    for suffix in ("obj", "off", "ply", "glb", "stl"):
        path = tmp_path / f"m.{suffix}"
        trimesh.Trimesh(v, f, process=False).export(str(path))
        rv, rf = read_mesh(path)
        assert len(rf) == 12
        corners = np.unique(np.round(rv[np.unique(rf)], 6), axis=0)
        assert np.allclose(corners, np.unique(np.round(v, 6), axis=0)), suffix


def test_shapenet_layout_gives_model_ids(tmp_path: Path) -> None:
    v, f = box()
    for model in ("1a2b", "3c4d"):
        d = tmp_path / "02958343" / model / "models"
        d.mkdir(parents=True)
        trimesh.Trimesh(v, f).export(str(d / "model_normalized.obj"))
    (tmp_path / "extra").mkdir()
    trimesh.Trimesh(v, f).export(str(tmp_path / "extra" / "car.ply"))
    trimesh.Trimesh(v, f).export(str(tmp_path / "extra" / "car.stl"))
    (tmp_path / "readme.txt").write_text("not a mesh")
    ids = [i for i, _ in find_mesh_files(tmp_path)]
    assert ids == ["1a2b", "3c4d", "extra__car_ply", "extra__car_stl"]


def test_axes_mapping_is_a_proper_rotation_and_shapenet_faces_forward() -> None:
    for name in AXES_PRESETS:
        rot = parse_axes(name)
        assert np.allclose(rot @ rot.T, np.eye(3)) and np.isclose(np.linalg.det(rot), 1.0)
    rot = parse_axes("shapenet")
    # ShapeNet: +y up and the front at -z; ours: y down and the front at +x.
    assert np.allclose(rot @ [0, 0, -1], [1, 0, 0]) and np.allclose(rot @ [0, 1, 0], [0, -1, 0])
    for bad in ("x,y", "x,x,z", "a,b,c", "-x,y,z"):
        with pytest.raises(ValueError):
            parse_axes(bad)


def test_object_frame_places_the_bottom_centre_at_the_origin_and_scales() -> None:
    # A ShapeNet-like box: unit-normalised, y up, long along z.
    m = trimesh.creation.box(extents=(0.4, 0.35, 1.0))
    v = np.asarray(m.vertices) + [0.1, 0.2, 0.3]
    out, factors = rescale(to_object_frame(v, m.faces, parse_axes("shapenet"), 1.0), m.faces, length=4.2)
    lo, hi = out.min(axis=0), out.max(axis=0)
    assert np.allclose(factors, 4.2) and np.allclose(hi - lo, [4.2, 0.35 * 4.2, 0.4 * 4.2])
    assert np.allclose([lo[0] + hi[0], hi[1], lo[2] + hi[2]], 0.0) and lo[1] < 0  # y down: the car is above 0
    out = to_object_frame(v * 1000, m.faces, parse_axes("shapenet"), 0.001)
    assert np.allclose(out.max(axis=0) - out.min(axis=0), [1.0, 0.35, 0.4])
    # Per axis: (length, width, height) along (x, z, y).
    out, factors = rescale(out, m.faces, dims=(3.9, 1.6, 1.5))
    assert np.allclose(out.max(axis=0) - out.min(axis=0), [3.9, 1.5, 1.6]) and np.isclose(out.max(axis=0)[1], 0)
