"""The shape-basis stage on the tiny library: fields, PCA, held-out table, bad models left out."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import trimesh
from conftest import tiny_pipeline

from pipeline.runner import RunOptions
from shape_prior.pca import ShapeBasis


@pytest.fixture(scope="module")
def tiny_basis(tmp_path_factory: pytest.TempPathFactory):
    pipe = tiny_pipeline(tmp_path_factory.mktemp("artifacts"))
    pipe.run("shape-basis", RunOptions(workers=2, quiet=True))
    return pipe, pipe.store.version_dir("shape-basis", pipe.resolve("shape-basis").version)


def test_basis_holds_every_model_and_a_heldout_table(tiny_basis) -> None:
    import json

    pipe, out = tiny_basis
    basis = ShapeBasis.load(out / "shape_basis.npz")
    assert basis.grid.shape == (60, 40, 60) and basis.n_components == 11 and len(basis.model_ids) == 12
    assert np.all(np.diff(basis.sigma) <= 1e-9) and basis.truncation is None
    # The mean of plain SDFs: negative inside a car-sized region at the bottom centre, positive far away.
    mean = basis.mean.reshape(basis.grid.shape)
    centre = tuple(int(i) for i in np.round(basis.grid.to_voxel_coords([0.0, -0.7, 0.0])))
    assert mean[centre] < -0.3 and mean[0, 0, 0] > 2.0
    manifest = json.loads((out / "manifest.json").read_text())
    summary = manifest["summary"]
    assert summary["models_used"] == 12 and summary["heldout_shapes"] == 2
    ks = [r["k"] for r in summary["heldout"]]
    assert ks == ["own field"] + list(range(0, 10))
    held = pq.read_table(out / "heldout.parquet").to_pylist()
    # More components bring a held-out shape's projection closer in least squares, so the
    # near-surface error with all of them is below the mean shape's.
    mae = {k: np.mean([r["mae_near"] for r in held if r["k"] == k]) for k in range(0, 10)}
    assert mae[9] < mae[0]
    own = [r for r in held if r["k"] == -1]
    assert all(r["iou"] == 1.0 and r["chamfer"] < 0.03 for r in own)  # the voxelisation floor


def test_fields_match_the_library_and_the_stage_is_deterministic(tiny_basis, tmp_path: Path) -> None:
    from shape_prior.tsdf import mesh_sdf

    pipe, out = tiny_basis
    rows = pq.read_table(out / "models.parquet").to_pylist()
    assert all(r["status"] == "ok" and r["inside_voxels"] > 1000 for r in rows)
    cad = pipe.store.version_dir("cad-library", pipe.resolve("cad-library").version)
    library = pq.read_table(cad / "models.parquet").to_pylist()
    basis = ShapeBasis.load(out / "shape_basis.npz")
    # The default basis is metric (DESIGN.md §4): the library's meshes as they are; it still records
    # the library's mean box, which fit_shapes.box_normalise would fit against.
    assert not basis.canonical
    ref = np.array([np.mean([r[key] for r in library]) for key in ("height", "width", "length")])
    np.testing.assert_allclose(basis.reference_dims, ref, rtol=1e-12)
    # Each model's own box and coefficients, for fit_shapes.size_prior.
    by_id = {r["model_id"]: r for r in library}
    np.testing.assert_allclose(basis.model_dims, [[by_id[i][key] for key in ("height", "width", "length")]
                                                  for i in basis.model_ids], rtol=1e-12)
    fields = np.stack([np.load(out / f"fields/{i}.npz")["field"].reshape(-1) for i in basis.model_ids])
    np.testing.assert_allclose(basis.model_coeffs, basis.project(fields, basis.n_components), atol=1e-3)
    m = trimesh.load(str(cad / "meshes" / f"{rows[0]['model_id']}.ply"), force="mesh", process=False)
    field = np.load(out / rows[0]["file"])["field"]
    assert np.array_equal(field, mesh_sdf(np.asarray(m.vertices), np.asarray(m.faces), basis.grid))
    again = tiny_pipeline(tmp_path)
    again.run("shape-basis", RunOptions(workers=1, quiet=True))
    out2 = again.store.version_dir("shape-basis", again.resolve("shape-basis").version)
    assert out2.name == out.name
    assert (out2 / "shape_basis.npz").read_bytes() == (out / "shape_basis.npz").read_bytes()


def test_a_canonical_basis_scales_every_model_to_the_mean_box(tmp_path: Path) -> None:
    from shape_prior.tsdf import mesh_sdf

    pipe = tiny_pipeline(tmp_path, ("shape_basis.canonical_size=true",))
    pipe.run("shape-basis", RunOptions(workers=1, quiet=True))
    out = pipe.store.version_dir("shape-basis", pipe.resolve("shape-basis").version)
    rows = pq.read_table(out / "models.parquet").to_pylist()
    cad = pipe.store.version_dir("cad-library", pipe.resolve("cad-library").version)
    library = pq.read_table(cad / "models.parquet").to_pylist()
    basis = ShapeBasis.load(out / "shape_basis.npz")
    assert basis.canonical
    ref = np.array([np.mean([r[key] for r in library]) for key in ("height", "width", "length")])
    np.testing.assert_allclose(basis.reference_dims, ref, rtol=1e-12)
    np.testing.assert_allclose(basis.model_dims, np.tile(ref, (len(basis.model_ids), 1)), rtol=1e-12)
    m = trimesh.load(str(cad / "meshes" / f"{rows[0]['model_id']}.ply"), force="mesh", process=False)
    v = np.asarray(m.vertices, float)
    lo, hi = v.min(axis=0), v.max(axis=0)
    # Independently: the affine map of the mesh's bounds onto [-l/2, l/2] x [-h, 0] x [-w/2, w/2].
    target_lo, target_hi = np.array([-ref[2] / 2, -ref[0], -ref[1] / 2]), np.array([ref[2] / 2, 0.0, ref[1] / 2])
    v = target_lo + (v - lo) * (target_hi - target_lo) / (hi - lo)
    field = np.load(out / rows[0]["file"])["field"]
    np.testing.assert_allclose(field, mesh_sdf(v, np.asarray(m.faces), basis.grid), atol=1e-5)
    # Each model's inside then spans the reference box to within a voxel on every axis.
    for r in rows:
        inside = basis.grid.points()[np.load(out / r["file"])["field"].reshape(-1) < 0]
        extent = np.array([-inside[:, 1].min(), np.ptp(inside[:, 2]), np.ptp(inside[:, 0])])
        assert np.all(np.abs(extent - ref) <= basis.grid.voxel_size + 1e-9), (r["model_id"], extent, ref)


def test_preview_draws_the_modes(tiny_basis, tmp_path: Path) -> None:
    import cv2

    from stages.shape_basis import STAGE

    pipe, _ = tiny_basis
    STAGE.preview(pipe.artifact("shape-basis"), tmp_path / "basis.png")
    img = cv2.imread(str(tmp_path / "basis.png"))
    assert img is not None and img.shape[0] > 400 and (img < 250).any()


def test_unusable_models_are_recorded_and_left_out(tmp_path: Path) -> None:
    folder = tmp_path / "cad"
    folder.mkdir()
    for i, length in enumerate((3.9, 4.3, 4.6)):
        trimesh.creation.box(extents=(length, 1.5, 1.8)).export(str(folder / f"box{i}.ply"))
    trimesh.creation.box(extents=(8.0, 1.5, 1.8)).export(str(folder / "bus.ply"))  # longer than the grid
    trimesh.creation.box(extents=(4.0, 1.5, 1.8)).export(str(folder / "nan.obj"))
    text = (folder / "nan.obj").read_text().splitlines()
    first_v = next(i for i, line in enumerate(text) if line.startswith("v "))
    text[first_v] = "v nan 0 0"
    (folder / "nan.obj").write_text("\n".join(text) + "\n")
    pipe = tiny_pipeline(tmp_path / "art", (f"cad.dir={folder}", "cad.n_models=0", "cad.axes=identity",
                                            "cad.size_rule=native", "shape_basis.holdout=0.34"))
    pipe.run("shape-basis", RunOptions(quiet=True))
    out = pipe.store.version_dir("shape-basis", pipe.resolve("shape-basis").version)
    status = {r["model_id"]: (r["status"], r["reason"]) for r in pq.read_table(out / "models.parquet").to_pylist()}
    assert status["bus"][0] == "out_of_grid" and "leave the grid" in status["bus"][1]
    assert status["nan"][0] == "skipped" and "nan_vertices" in status["nan"][1]
    assert [s for s, _ in status.values()].count("ok") == 3
    basis = ShapeBasis.load(out / "shape_basis.npz")
    assert basis.model_ids == ("box0", "box1", "box2") and not basis.canonical
    # Native sizes still record the mean box of the usable models, which box_normalise fits against.
    np.testing.assert_allclose(basis.reference_dims, [1.5, 1.8, (3.9 + 4.3 + 4.6) / 3], rtol=1e-6)


def test_too_few_usable_models_is_a_clear_error(tmp_path: Path) -> None:
    folder = tmp_path / "cad"
    folder.mkdir()
    trimesh.creation.box(extents=(4.0, 1.5, 1.8)).export(str(folder / "one.ply"))
    pipe = tiny_pipeline(tmp_path / "art", (f"cad.dir={folder}", "cad.axes=identity"))
    with pytest.raises(ValueError, match="only 1 usable models"):
        pipe.run("shape-basis", RunOptions(quiet=True))


def test_the_basis_does_not_depend_on_the_callers_blas_threads(tiny_dag, dag_copy: Path) -> None:
    """LAPACK's last bits follow its thread count: shape-basis pins it (shape_basis.threads), so a
    run under one BLAS thread writes the bytes the session's run (the default threads) wrote."""
    import shutil

    from threadpoolctl import threadpool_limits

    shutil.rmtree(dag_copy / "shape-basis")
    pipe = tiny_pipeline(dag_copy)
    with threadpool_limits(limits=1, user_api="blas"):
        assert pipe.run("shape-basis", RunOptions(quiet=True))[-1].status == "published"
    old, new = tiny_dag.artifact("shape-basis"), pipe.artifact("shape-basis")
    assert old.version == new.version
    for name in ("shape_basis", "heldout"):
        assert old.path(name).read_bytes() == new.path(name).read_bytes(), name
