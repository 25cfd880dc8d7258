"""The cad-library stage: the procedural library, and a user's folder with bad meshes in it."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import trimesh
from conftest import tiny_pipeline
from testutil import tree_digest

from pipeline.runner import RunOptions


def run(tmp_path: Path, *overrides: str, workers: int = 1):
    pipe = tiny_pipeline(tmp_path, overrides)
    pipe.run("cad-library", RunOptions(workers=workers, quiet=True))
    out = pipe.store.version_dir("cad-library", pipe.resolve("cad-library").version)
    return pipe, out, pq.read_table(out / "models.parquet").to_pylist()


def test_procedural_library_is_deterministic_and_apart_from_scene_seeds(tmp_path: Path) -> None:
    _, out, rows = run(tmp_path / "a")
    assert len(rows) == 12 and all(r["status"] == "ok" and r["watertight"] for r in rows)
    assert all(r["seed"] >= 2**31 for r in rows)  # scene cars draw seeds below 2**31
    for r in rows:
        m = trimesh.load(str(out / r["file"]), force="mesh", process=False)
        lo, hi = m.bounds
        # Object frame: bottom centre at the origin, y down, length along x.
        assert np.allclose([lo[0] + hi[0], hi[1], lo[2] + hi[2]], 0, atol=1e-6) and lo[1] < -1.0
        assert np.isclose(hi[0] - lo[0], r["length"]) and r["length"] > r["width"] > 1.0
    _, out_b, _ = run(tmp_path / "b", workers=2)
    assert tree_digest(out / "meshes") == tree_digest(out_b / "meshes")
    _, out_c, rows_c = run(tmp_path / "c", "cad.seed=1")
    assert {r["seed"] for r in rows_c}.isdisjoint({r["seed"] for r in rows})


def write_folder(root: Path) -> None:
    """A ShapeNet-like folder: unit-normalised, y up, facing -z; plus broken files."""
    def shapenet(model: str, mesh: trimesh.Trimesh) -> None:
        d = root / "02958343" / model / "models"
        d.mkdir(parents=True)
        mesh.export(str(d / "model_normalized.obj"))

    car = trimesh.creation.box(extents=(0.42, 0.36, 1.0))  # width, height, length (along z)
    shapenet("good", car)
    doubled = trimesh.Trimesh(car.vertices, np.vstack([car.faces, car.faces[:, ::-1]]), process=False)
    shapenet("double_sided", doubled)
    nan = car.copy()
    nan.vertices[0] = np.nan
    d = root / "02958343" / "nan" / "models"
    d.mkdir(parents=True)
    (d / "model_normalized.obj").write_text(
        "".join(f"v {x} {y} {z}\n" for x, y, z in nan.vertices) + "".join(f"f {a+1} {b+1} {c+1}\n" for a, b, c in nan.faces))
    (root / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n")
    (root / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")


def test_user_folder_orients_scales_and_records_bad_meshes(tmp_path: Path) -> None:
    folder = tmp_path / "cad"
    write_folder(folder)
    _, out, rows = run(tmp_path / "art", f"cad.dir={folder}", "cad.n_models=0", "cad.size_rule=length")
    by_id = {r["model_id"]: r for r in rows}
    assert set(by_id) == {"good", "double_sided", "nan", "broken", "points"}
    good = by_id["good"]
    assert good["status"] == "ok" and good["source"] == "02958343/good/models/model_normalized.obj"
    # Scaled to a length drawn around 3.88 m; the proportions of the box kept.
    assert abs(good["length"] - 3.88) <= 2 * 0.43 + 1e-9
    assert np.isclose(good["width"] / good["length"], 0.42) and np.isclose(good["height"] / good["length"], 0.36)
    assert by_id["double_sided"]["status"] == "non_manifold"  # strict by default
    assert by_id["nan"]["status"] == "nan_vertices"
    assert by_id["broken"]["status"] == "unreadable" and by_id["broken"]["reason"]
    assert by_id["points"]["status"] in ("unreadable", "empty")
    assert all(r["file"] == "" for r in rows if r["status"] != "ok")
    _, _, lenient = run(tmp_path / "art2", f"cad.dir={folder}", "cad.n_models=0", "cad.strict=false")
    native = {r["model_id"]: r for r in lenient}["good"]
    assert np.isclose(native["length"], 1.0) and native["scale"] == 1.0  # the file's own size
    assert {r["model_id"]: r["status"] for r in lenient}["double_sided"] == "ok"


def test_dims_rule_gives_a_kitti_like_population(tmp_path: Path) -> None:
    _, _, native = run(tmp_path / "n")
    _, out, rows = run(tmp_path / "d", "cad.size_rule=dims")
    for dim, mean, std in (("length", 3.88, 0.43), ("width", 1.63, 0.10), ("height", 1.53, 0.14)):
        vals = np.array([r[dim] for r in rows])
        assert np.all(np.abs(vals - mean) <= 2 * std + 1e-9), dim
    # Same procedural cars, other sizes: the seeds are the native library's.
    assert [r["seed"] for r in rows] == [r["seed"] for r in native]
    assert any(abs(a["length"] - b["length"]) > 0.05 for a, b in zip(rows, native))


def test_editing_a_mesh_in_the_folder_changes_the_version(tmp_path: Path) -> None:
    folder = tmp_path / "cad"
    write_folder(folder)
    pipe = tiny_pipeline(tmp_path / "art", (f"cad.dir={folder}",))
    before = pipe.resolve("cad-library").version
    trimesh.creation.box(extents=(0.5, 0.4, 1.0)).export(str(folder / "02958343" / "good" / "models" / "model_normalized.obj"))
    assert tiny_pipeline(tmp_path / "art", (f"cad.dir={folder}",)).resolve("cad-library").version != before


def test_bad_parameters_are_refused_when_the_profile_loads(tmp_path: Path) -> None:
    from pipeline.config import ConfigError

    with pytest.raises(ConfigError, match="mirror"):
        tiny_pipeline(tmp_path, ("cad.axes=-x,y,z",))
    with pytest.raises(ConfigError, match="n_models"):
        tiny_pipeline(tmp_path, ("cad.n_models=1",))
    with pytest.raises(ConfigError, match="not a directory"):
        tiny_pipeline(tmp_path, (f"cad.dir={tmp_path / 'nope'}",)).resolve("cad-library")
