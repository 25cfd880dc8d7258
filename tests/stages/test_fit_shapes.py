"""fit-shapes on the tiny synthetic world (LiDAR "vob" and stereo "pob" points), on a KITTI root with
broken instances in it, after a kill -9, and its preview."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import tiny_pipeline
from testutil import REPO, tree_digest

from kitti.formats import read_calib, read_label, write_velodyne
from kitti.geometry import Boxes3D
from pipeline.catalog import Artifact
from pipeline.runner import Pipeline, RunOptions
from readers.outputs import kitti_root, load_disparity, load_instances, load_mesh, load_models, load_points
from shape_prior.objective import FitWeights, ShapeFitProblem
from shape_prior.pca import ShapeBasis
from stages.fit_shapes import STAGE, fit_problem, free_space_of

STATUSES = {"ok", "mean_shape", "no_points", "diverged", "bad_box", "unsupported_class"}
WITH_POINTS = {"ok", "mean_shape", "no_points", "diverged"}  # rows whose points are stored


def run_fit(store: Path, *overrides: str) -> tuple[Pipeline, Path]:
    pipe = tiny_pipeline(store, overrides)
    result = pipe.run("fit-shapes", RunOptions(quiet=True))[-1]
    assert result.status in ("published", "up to date"), result.message
    return pipe, pipe.artifact("fit-shapes", result.version)


@pytest.fixture(scope="module")
def runs(store_copy: Path) -> dict[str, tuple[Pipeline, Path]]:
    return {v: run_fit(store_copy, f"pseudo_gt.variant={v}") for v in ("vob", "pob")}


def label_lines(root: Path, image_id: str) -> list[tuple[int, object]]:
    return [(i, r) for i, r in enumerate(read_label(root / "training" / "label_2" / f"{image_id}.txt"), start=1)
            if r.type != "DontCare"]


def check_points(out: Path, rows: list[dict], params) -> None:
    """points/<id>.npz: exactly n_points object-frame points per instance, inside the enlarged box
    and above the ground clearance."""
    e, gc = params.box_enlarge, params.ground_clearance
    for image_id in sorted({r["image_id"] for r in rows}):
        stored = load_points(out, image_id)
        frame_rows = [r for r in rows if r["image_id"] == image_id]
        assert set(stored) == {r["line"] for r in frame_rows if r["status"] in WITH_POINTS}
        for r in frame_rows:
            if r["line"] not in stored:
                continue
            p = stored[r["line"]]
            assert p.shape == (r["n_points"], 3) and p.dtype == np.float32
            assert r["n_points"] <= r["n_points_in_box"]
            assert np.all(np.isfinite(p))
            tol = 1e-4  # float32 storage
            assert np.all(np.abs(p[:, 0]) <= r["l"] / 2 + e + tol)
            assert np.all(np.abs(p[:, 2]) <= r["w"] / 2 + e + tol)
            assert np.all(p[:, 1] >= -r["h"] - e - tol) and np.all(p[:, 1] <= -gc + tol)


@pytest.mark.parametrize("variant", ["vob", "pob"])
def test_one_row_per_labelled_object_with_consistent_fits(runs, variant: str) -> None:
    pipe, out = runs[variant]
    params = pipe.config["fit_shapes"]
    assert params.size_prior  # the profiles' default
    basis = ShapeBasis.load(pipe.store.version_dir("shape-basis", pipe.resolve("shape-basis").version) / "shape_basis.npz")
    prior = basis.size_prior(params.k)
    rows = load_instances(out)
    root = kitti_root(pipe.artifact("dataset"))
    frames = [f["image_id"] for f in out.rows("frames")]
    assert len(frames) == 5
    expected = [(i, ln) for i in frames for ln, _ in label_lines(root, i)]
    assert [(r["image_id"], r["line"]) for r in rows] == expected
    for r in rows:
        assert r["status"] in STATUSES, r
        assert len(r["z"]) == params.k and np.all(np.isfinite(r["z"]))
        for key in ("loss", "loss_initial", "l_pc", "l_dim", "l_z", "l_free", "l_free_initial"):
            assert np.isfinite(r[key]) and r[key] >= 0
        if r["status"] == "ok":
            assert r["loss"] <= r["loss_initial"] + 1e-12
            assert r["iterations"] >= 1 and r["termination"] in ("CONVERGENCE", "NO_CONVERGENCE")
            assert r["n_points"] >= params.min_points
            total = (params.w_pc * r["l_pc"] + params.w_dim * r["l_dim"] + params.w_z * r["l_z"]
                     + params.w_free(variant) * r["l_free"])
            assert r["loss"] == pytest.approx(total, rel=1e-9, abs=1e-12)
        elif r["status"] in ("mean_shape", "no_points"):  # the box's mean shape (size_prior)
            np.testing.assert_allclose(r["z"], prior.mean([r["h"], r["w"], r["l"]])[0], rtol=1e-12)
            assert r["iterations"] == 0
    # The world's pedestrians, cyclists, vans and trucks get a row each and no fit.
    cars = [r for r in rows if r["type"] == "Car"]
    assert all(r["status"] == "unsupported_class" for r in rows if r["type"] != "Car")
    ok = [r for r in cars if r["status"] == "ok"]
    assert len(ok) >= len(cars) - 2, "nearly every synthetic car has enough points for a fit"
    # The fit did something: on average well below the loss where it started (the box's mean
    # shape), and for nearly every car below that of the library's mean shape (z = 0, where the
    # paper's fits start). The same objective, size prior and free space included, rebuilt from the
    # stored points and the regenerated free-space samples (as many as the rows counted).
    free = free_space_of(pipe.context("fit-shapes"), ok)
    assert [len(q) for q in free] == [r["n_free_points"] for r in ok]
    if variant == "vob":  # LiDAR free space is on in the profiles, stereo's off
        assert params.w_free(variant) > 0 and np.mean([len(q) > 0 for q in free]) > 0.9
    else:
        assert params.w_free(variant) == 0 and not any(len(q) for q in free)
    problem = ShapeFitProblem(basis, params.k, [load_points(out, r["image_id"])[r["line"]] for r in ok],
                              np.array([[r["h"], r["w"], r["l"]] for r in ok]),
                              FitWeights(params.w_pc, params.w_dim, params.w_z, params.w_free(variant)), params.reach_sigmas,
                              prior, free)
    fitted = np.array([r["loss"] for r in ok])
    np.testing.assert_allclose(problem.terms(np.array([r["z"] for r in ok]))["total"], fitted, rtol=1e-5)  # float32 points
    assert fitted.mean() < 0.8 * np.mean([r["loss_initial"] for r in ok])
    assert np.mean(fitted < 0.99 * problem.terms(np.zeros((len(ok), params.k)))["total"]) > 0.9
    check_points(out, rows, params)
    summary = pipe.store.manifest("fit-shapes", pipe.resolve("fit-shapes").version)["summary"]
    assert summary["variant"] == variant and summary["instances"] == len(rows)
    assert sum(summary["statuses"].values()) == len(rows)


SHIFTED = ("fit_shapes.shift_rounds=2", "fit_shapes.shift_sigma=[0.0,0.1,0.3]")


def test_shapes_moved_in_their_boxes_only_lower_the_loss(runs, store_copy: Path) -> None:
    """shift_rounds > 0: the same rows as the centred fit, each fitted car's loss (L_shift
    included) no higher than centred, some cars moved along their length and none in height, and
    the objective rebuilt at the stored shifts reproduces the stored losses."""
    pipe, out = run_fit(store_copy, "pseudo_gt.variant=vob", *SHIFTED)
    params = pipe.config["fit_shapes"]
    rows, centred = load_instances(out), load_instances(runs["vob"][1])
    assert [(r["image_id"], r["line"], r["status"]) for r in rows] == [
        (r["image_id"], r["line"], r["status"]) for r in centred]
    sigma = np.array(params.shift_sigma_xyz)
    for r, c in zip(rows, centred):
        shift = np.asarray(r["shift"])
        assert shift[1] == 0.0
        assert r["l_shift"] == pytest.approx(float(np.sum((shift[[0, 2]] / sigma[[0, 2]]) ** 2)), rel=1e-9, abs=1e-15)
        if r["status"] != "ok":
            assert np.all(shift == 0) and r["l_shift"] == 0
            continue
        assert r["loss"] <= c["loss"] * (1 + 1e-9) + 1e-12
        total = (params.w_pc * r["l_pc"] + params.w_dim * r["l_dim"] + params.w_z * r["l_z"]
                 + params.w_free("vob") * r["l_free"] + r["l_shift"])
        assert r["loss"] == pytest.approx(total, rel=1e-9, abs=1e-12)
        assert r["iterations"] >= c["iterations"]
    ok = [r for r in rows if r["status"] == "ok"]
    moved = [r for r in ok if abs(r["shift"][0]) > 0.01]
    assert moved and all(r["loss"] < c["loss"] for r, c in zip(rows, centred) if r in moved)
    basis = ShapeBasis.load(pipe.store.version_dir("shape-basis", pipe.resolve("shape-basis").version) / "shape_basis.npz")
    problem = fit_problem(basis, params, "vob", ok, [load_points(out, r["image_id"])[r["line"]] for r in ok],
                          free_space_of(pipe.context("fit-shapes"), ok))
    np.testing.assert_allclose(problem.terms(np.array([r["z"] for r in ok]))["total"], [r["loss"] for r in ok],
                               rtol=1e-5)  # float32 points


def test_the_variants_take_points_from_different_sources(runs) -> None:
    (vob, vob_out), (pob, pob_out) = runs["vob"], runs["pob"]
    assert "init-disparity" in pob.resolve("fit-shapes").inputs
    assert "init-disparity" not in vob.resolve("fit-shapes").inputs
    a, b = load_instances(vob_out), load_instances(pob_out)
    assert [r["n_points_in_box"] for r in a] != [r["n_points_in_box"] for r in b]



def test_stereo_free_space_runs_from_camera_2(store_copy: Path) -> None:
    """pob with w_free_stereo > 0 (off in the profiles): free-space samples for most cars, inside
    their boxes, each on camera 2's ray through a pixel centre whose stereo point lies at least the
    margin beyond it; the stored losses include L_free."""
    from kitti.formats import read_calib
    from kitti.geometry import Boxes3D

    pipe, out = run_fit(store_copy, "pseudo_gt.variant=pob", "fit_shapes.w_free_stereo=0.5")
    params = pipe.config["fit_shapes"]
    assert params.w_free("pob") == 0.5
    ok = [r for r in load_instances(out) if r["status"] == "ok"]
    free = free_space_of(pipe.context("fit-shapes"), ok)
    assert [len(q) for q in free] == [r["n_free_points"] for r in ok]
    assert np.mean([len(q) > 0 for q in free]) > 0.5
    root = kitti_root(pipe.artifact("dataset"))
    disp_dir = pipe.artifact("init-disparity")

    def calib_of(image_id: str):
        return read_calib(root / "training" / "calib" / f"{image_id}.txt")

    disparity = {i: load_disparity(disp_dir, i) for i in {r["image_id"] for r in ok}}
    for r, q in zip(ok, free):
        if not len(q):
            continue
        centre = calib_of(r["image_id"]).camera_center(2)
        fb = calib_of(r["image_id"]).fu * calib_of(r["image_id"]).baseline
        box = Boxes3D.from_rows([r])
        rect = box.object_to_rect(q, 0)
        assert np.all(rect[:, 2] - centre[2] > 0)
        assert np.all(np.abs(q[:, 0]) <= r["l"] / 2 + 1e-9) and np.all(np.abs(q[:, 2]) <= r["w"] / 2 + 1e-9)
        # Each sample projects onto a pixel centre whose stereo point lies beyond it on its ray:
        # farther by at least the margin (along the ray; in depth at least margin * cos).
        uv, depth = calib_of(r["image_id"]).rect_to_img(rect, 2)
        pix = np.round(uv).astype(int)
        np.testing.assert_allclose(uv, pix, atol=1e-6)
        d = disparity[r["image_id"]][pix[:, 1], pix[:, 0]]
        assert np.all(d > 0)
        ray_len = np.linalg.norm(rect - centre, axis=1)
        assert np.all((fb / d - depth) * ray_len / depth >= params.free_margin - 1e-6)
    assert any(r["l_free_initial"] > 0 for r in ok)
    for r in ok:
        total = (params.w_pc * r["l_pc"] + params.w_dim * r["l_dim"] + params.w_z * r["l_z"]
                 + params.w_free("pob") * r["l_free"])
        assert r["loss"] == pytest.approx(total, rel=1e-9, abs=1e-12)


# ---- bad inputs ---------------------------------------------------------------------------------

def _label(kind: str, h: float, w: float, l: float, x: float, y: float, z: float, ry: float = 0.0) -> str:
    return f"{kind} 0.00 0 0.00 100.00 40.00 140.00 70.00 {h:.2f} {w:.2f} {l:.2f} {x:.2f} {y:.2f} {z:.2f} {ry:.2f}"


def _box_surface(h: float, w: float, l: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """n object-frame points on the sides and top of a box 10 % smaller than (h, w, l)."""
    h, w, l = 0.9 * h, 0.9 * w, 0.9 * l
    face = rng.integers(0, 5, n)
    p = np.stack([rng.uniform(-l / 2, l / 2, n), rng.uniform(-h, -0.15, n), rng.uniform(-w / 2, w / 2, n)], axis=1)
    p[face == 0, 0], p[face == 1, 0] = l / 2, -l / 2
    p[face == 2, 2], p[face == 3, 2] = w / 2, -w / 2
    p[face == 4, 1] = -h
    return p


CAR = (1.5, 1.7, 4.2)


@pytest.fixture(scope="module")
def bad_root(runs, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """A copy of the tiny root whose first frame holds one broken case per label line, with a
    velodyne file written point by point."""
    pipe, _ = runs["vob"]
    src = kitti_root(pipe.artifact("dataset"))
    root = tmp_path_factory.mktemp("bad_kitti") / "kitti"
    shutil.copytree(src, root, ignore=shutil.ignore_patterns("manifest.json", "*.parquet"))
    image_id = "000000"
    calib = read_calib(root / "training" / "calib" / f"{image_id}.txt")
    rng = np.random.default_rng(0)
    h, w, l = CAR
    cases = [  # (label line, object-frame points of that box or None)
        (_label("Car", h, w, l, -9.0, 1.6, 12.0), None),                            # 1: no points
        (_label("Car", h, w, l, -4.0, 1.6, 12.0), _box_surface(h, w, l, 3, rng)),     # 2: 3 points
        (_label("Car", h, w, l, 1.0, 1.6, 12.0, 0.3), _box_surface(h, w, l, 9, rng)),  # 3: 9 points
        (_label("Car", h, w, l, 6.0, 1.6, 12.0, -0.4), _box_surface(h, w, l, 300, rng)),  # 4: fine + NaN rows
        (_label("Car", 0.0, w, l, -6.0, 1.6, 20.0), _box_surface(1.0, w, l, 50, rng)),  # 5: h = 0
        ("DontCare -1.00 -1 -10.00 10.00 10.00 20.00 20.00 -1.00 -1.00 -1.00 -1000.00 -1000.00 -1000.00 -10.00",
         None),                                                                      # 6: no row
        (_label("Car", h, w, l, -2.0, 1.6, 20.0, 1.2), None),                         # 7: coplanar points
        (_label("Truck", 3.0, 2.5, 8.0, 3.0, 1.6, 24.0), _box_surface(3.0, 2.5, 8.0, 100, rng)),  # 8
        (_label("Pedestrian", 1.8, 0.6, 0.8, -6.0, 1.6, 28.0), _box_surface(1.8, 0.6, 0.8, 60, rng)),  # 9
    ]
    # 7: 150 points of one plane (all on y = -0.7 in the object frame).
    plane = np.stack([rng.uniform(-1.8, 1.8, 150), np.full(150, -0.7), rng.uniform(-0.7, 0.7, 150)], axis=1)
    cases[6] = (cases[6][0], plane)
    (root / "training" / "label_2" / f"{image_id}.txt").write_text("\n".join(c[0] for c in cases) + "\n")
    rect = []
    for text, obj in cases:
        if obj is None or text.startswith("DontCare"):
            continue
        rec = read_label_line(text)
        dims = [max(d, 1.0) for d in rec.dimensions]  # (the zero-size box: its points as if 1 m high)
        box = Boxes3D([[*rec.location, *dims, rec.rotation_y]])
        rect.append(box.object_to_rect(obj, 0))
    rect = np.concatenate(rect)
    velo = np.concatenate([calib.rect_to_velo(rect), np.full((len(rect), 1), 0.5)], axis=1)
    nan_rows = np.array([[np.nan, 0, 0, 0.5], [np.nan] * 4, [1.0, np.inf, 0, 0.5], [5.0, 0, -np.inf, 0.1]])
    velo = np.concatenate([velo[:100], nan_rows, velo[100:]])
    write_velodyne(root / "training" / "velodyne" / f"{image_id}.bin", velo)
    return root, image_id


def read_label_line(text: str):
    from kitti.formats import parse_label_line

    return parse_label_line(text)


def test_broken_instances_end_in_a_recorded_status(runs, bad_root, store_copy: Path) -> None:
    root, image_id = bad_root
    pipe, out = run_fit(store_copy, f"dataset.root={root}", "pseudo_gt.variant=vob")
    rows = {r["line"]: r for r in load_instances(out) if r["image_id"] == image_id}
    assert sorted(rows) == [1, 2, 3, 4, 5, 7, 8, 9]  # DontCare gets no row
    assert rows[1]["status"] == "no_points" and rows[1]["n_points"] == 0
    assert rows[2]["status"] == "mean_shape" and rows[2]["n_points"] == 3
    assert rows[3]["status"] == "mean_shape" and rows[3]["n_points"] == 9
    # NaN and inf rows of the .bin are dropped; the other points of the frame are used.
    assert rows[4]["status"] == "ok" and rows[4]["n_points"] == 300, rows[4]["reason"]
    assert rows[4]["loss"] < rows[4]["loss_initial"]
    assert rows[5]["status"] == "bad_box" and "positive" in rows[5]["reason"]
    assert rows[7]["status"] == "ok" and rows[7]["n_points"] == 150  # 150 >= min_points: fitted
    assert np.all(np.isfinite(rows[7]["z"])) and np.isfinite(rows[7]["loss"])
    assert rows[8]["status"] == rows[9]["status"] == "unsupported_class"
    for r in rows.values():
        assert r["reason"] or r["status"] == "ok"
    check_points(out, list(rows.values()), pipe.config["fit_shapes"])
    frames = {f["image_id"]: f for f in out.rows("frames")}
    assert frames[image_id]["status"] == "ok" and frames[image_id]["instances"] == 8
    assert frames[image_id]["lidar_nonfinite_dropped"] == 4  # the four NaN / inf rows, counted
    # The other frames of the copy are untouched and fit as in the synthetic run.
    _, synth_out = runs["vob"]
    others = [r for r in load_instances(out) if r["image_id"] != image_id]
    same = [r for r in load_instances(synth_out) if r["image_id"] != image_id]
    assert [(r["image_id"], r["line"], r["status"], r["n_points"]) for r in others] == \
        [(r["image_id"], r["line"], r["status"], r["n_points"]) for r in same]


def test_a_missing_velodyne_file_gives_no_points(bad_root, store_copy: Path, tmp_path: Path) -> None:
    root, image_id = bad_root
    copy = tmp_path / "kitti"
    shutil.copytree(root, copy)
    (copy / "training" / "velodyne" / f"{image_id}.bin").unlink()
    _, out = run_fit(store_copy, f"dataset.root={copy}", "pseudo_gt.variant=vob")
    rows = [r for r in load_instances(out) if r["image_id"] == image_id]
    assert {r["line"]: r["status"] for r in rows} == {1: "no_points", 2: "no_points", 3: "no_points",
                                                       4: "no_points", 5: "bad_box", 7: "no_points",
                                                       8: "unsupported_class", 9: "unsupported_class"}


# ---- kill -9 and resume -------------------------------------------------------------------------

# The real CLI, with each chunk's points file followed by a pause, so that the kill reliably lands
# after the first chunk is recorded and while a later chunk has written files but no marker yet.
SLOW_CLI = ("import time, stages.fit_shapes as fs\n"
            "_save = fs.save_npz\n"
            "def slow(*a, **k):\n"
            "    _save(*a, **k)\n"
            "    time.sleep(0.4)\n"
            "fs.save_npz = slow\n"
            "from disprcnn.cli import main\n"
            "main()\n")


def _store_with_upstream(src: Path, dst: Path) -> None:
    for stage in ("synth-data", "dataset", "cad-library", "shape-basis"):
        shutil.copytree(src / stage, dst / stage, symlinks=True, ignore=shutil.ignore_patterns(".partial-*", ".lock*"))


def _comparable(out) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "fit_seconds"} for r in load_instances(out)]


@pytest.mark.slow
def test_kill_9_then_resume_equals_an_uninterrupted_run(runs, store_copy: Path, tmp_path: Path) -> None:
    overrides = ("pseudo_gt.variant=vob", "chunk_size.fit_shapes=1")
    clean_root, killed_root = tmp_path / "clean", tmp_path / "killed"
    for dst in (clean_root, killed_root):
        _store_with_upstream(store_copy, dst)
    clean, clean_out = run_fit(clean_root, *overrides)
    version = clean.resolve("fit-shapes").version
    assert version == runs["vob"][0].resolve("fit-shapes").version  # chunk sizes are in no version

    cmd = [sys.executable, "-c", SLOW_CLI, "fit-shapes", "--profile", "tiny", "--artifacts", str(killed_root),
           "--no-upstream"] + [a for o in overrides for a in ("--set", o)]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    chunks = killed_root / "fit-shapes" / f".partial-{version}" / "_chunks"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if chunks.is_dir() and len(list(chunks.glob("0*.json"))) >= 1:
            os.kill(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.01)
    _, err = proc.communicate()
    assert proc.returncode == -signal.SIGKILL, f"the run was not killed mid-way: {err.decode()[-2000:]}"
    done = sorted(p.name for p in chunks.glob("0*.json"))
    assert 1 <= len(done) < 5, done

    resumed = tiny_pipeline(killed_root, overrides)
    assert not resumed.store.is_complete("fit-shapes", version)
    assert resumed.run("fit-shapes", RunOptions(quiet=True))[-1].status == "published"
    killed_out = resumed.artifact("fit-shapes")
    assert _comparable(killed_out) == _comparable(clean_out)
    a, b = tree_digest(killed_out.root), tree_digest(clean_out.root)
    a.pop("instances.parquet"), b.pop("instances.parquet")  # (fit_seconds differ)
    assert a == b and "frames.parquet" in a and len([k for k in a if k.startswith("points/")]) == 5
    # Chunking never changes a fit: the module's run did all five frames in one batch.
    for x, y in zip(_comparable(killed_out), _comparable(runs["vob"][1])):
        assert x["status"] == y["status"] and x["n_points"] == y["n_points"]
        np.testing.assert_allclose(x["z"], y["z"], rtol=1e-7, atol=1e-9)


# ---- preview ------------------------------------------------------------------------------------

def test_preview_draws_an_instance_and_refuses_an_unknown_one(runs, tmp_path: Path) -> None:
    _, out = runs["vob"]
    ok = next(r for r in load_instances(out) if r["status"] == "ok")
    png = tmp_path / "fit.png"
    STAGE.preview(out, png, instance=f"{ok['image_id']}:{ok['line']}")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 1000
    default = tmp_path / "default.png"
    STAGE.preview(out, default)
    assert default.is_file()
    with pytest.raises(KeyError, match="no instance"):
        STAGE.preview(out, tmp_path / "nope.png", instance="999999:1")
    with pytest.raises(KeyError):
        STAGE.preview(out, tmp_path / "nope.png", instance=f"{ok['image_id']}:99")
    assert not (tmp_path / "nope.png").exists()


def test_box_normalise_scales_each_car_onto_the_reference_box(runs, store_copy: Path) -> None:
    from readers.outputs import in_basis_frame
    from shape_prior.pca import ShapeBasis

    assert all(r["shape_scale"] == [1.0, 1.0, 1.0] for r in load_instances(runs["vob"][1]))  # the default
    pipe, out = run_fit(store_copy, "pseudo_gt.variant=vob", "fit_shapes.box_normalise=true")
    basis = ShapeBasis.load(pipe.store.version_dir("shape-basis", pipe.resolve("shape-basis").version)
                            / "shape_basis.npz")
    rh, rw, rl = basis.reference_dims
    rows = [r for r in load_instances(out) if r["status"] == "ok"]
    assert rows and pipe.config["fit_shapes"].box_normalise
    for r in rows[:20]:
        np.testing.assert_allclose(r["shape_scale"], [rl / r["l"], rh / r["h"], rw / r["w"]], rtol=1e-12)
        pts, box = in_basis_frame(r, load_points(out, r["image_id"])[r["line"]])
        np.testing.assert_allclose(box, basis.reference_dims, rtol=1e-12)
        e = 0.1 * max(r["shape_scale"]) + 1e-4  # box_enlarge, scaled
        assert np.all(np.abs(pts[:, 0]) <= rl / 2 + e) and np.all(np.abs(pts[:, 2]) <= rw / 2 + e)


def test_a_car_smaller_than_the_library_fits_only_box_normalised(runs) -> None:
    """A library car shrunk to a 2.5 m city car (the size of KITTI's smallest): with its points and
    box scaled onto the reference box, the fitted surface passes through the points; fitted in its
    own metres (the default), the basis, built on full-size cars, cannot shrink to it."""
    from shape_prior.fitting import shape_scale
    from shape_prior.meshes import rescale
    from shape_prior.objective import FitWeights, ShapeFitProblem
    from shape_prior.pca import ShapeBasis
    from shape_prior.solver import least_squares_batched
    from shape_prior.surface import field_mesh
    from shape_prior.tsdf import unsigned_distance

    pipe, _ = runs["vob"]
    basis = ShapeBasis.load(pipe.store.version_dir("shape-basis", pipe.resolve("shape-basis").version)
                            / "shape_basis.npz")
    cad = pipe.artifact("cad-library")
    v, f = load_mesh(cad, next(r for r in load_models(cad) if r["status"] == "ok"))
    dims = np.array([1.45, 1.55, 2.5])  # h, w, l
    v, _ = rescale(v, f, dims=(dims[2], dims[1], dims[0]))
    tri = v[f]
    rng = np.random.default_rng(0)
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(f), 600, p=area / area.sum())  # uniform over the surface
    a, b = rng.random((2, 600, 1))
    flip = (a + b) > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    points = tri[pick, 0] + a * (tri[pick, 1] - tri[pick, 0]) + b * (tri[pick, 2] - tri[pick, 0])

    def fitted_distance(scale: np.ndarray) -> float:
        box = np.array([dims[0] * scale[1], dims[1] * scale[2], dims[2] * scale[0]])
        problem = ShapeFitProblem(basis, 5, [points * scale], box[None], FitWeights(10 / 3, 1.0, 0.1))
        res = least_squares_batched(lambda z, idx: problem.compressed(z, idx), np.zeros((1, 5)), max_iterations=50)
        mv, mf = field_mesh(basis.field(res.x[0]), basis.grid)
        return float(np.median(unsigned_distance(points, mv / scale, mf)))

    normalised = fitted_distance(shape_scale(dims, basis.reference_dims))
    native = fitted_distance(np.ones(3))
    assert normalised < 0.03 and normalised < 0.5 * native, (normalised, native)


@pytest.mark.parametrize("override, message", [
    ("fit_shapes.box_noise=[0.1,-0.1,0.1]", "box_noise must be three standard deviations >= 0"),
    ("fit_shapes.box_noise=[0.1,0.1]", r"fit_shapes.box_noise: expected 3 values, got 2"),
    ("fit_shapes.box_margin=[0.1,0.1,nan]", r"fit_shapes.box_margin\[2\]: expected a finite number, got nan"),
    ("render_pseudo_gt.clip_margin=-0.1", "clip_margin must be a finite number of metres >= 0"),
    ("fit_shapes.w_free_lidar=-1", r"w_free_lidar >= 0, .* required, got \(-1.0,"),
    ("fit_shapes.free_step=0", r"free_step > 0 .* required, got .*, 0.0, 4096\)"),
    ("fit_shapes.free_margin=nan", r"fit_shapes.free_margin: expected a finite number, got nan"),
    ("fit_shapes.shift_sigma=[0.0,-0.1,0.3]", "shift_sigma must be three standard deviations >= 0"),
    ("fit_shapes.shift_rounds=-1", "shift_rounds must be >= 0"),
    ("fit_shapes.shift_settled=1", r"shift_settled must be a share in \[0, 1\), got 1.0"),
    ("fit_shapes.shift_rounds=2", r"> 0 only with a shift_sigma above 0, got 2 with \(0.0, 0.0, 0.0\)"),
    ("fit_shapes.shift_rounds=2 fit_shapes.shift_sigma=[0,0,0.3] fit_shapes.box_normalise=true",
     "shift_rounds > 0 and box_normalise exclude each other"),
])
def test_bad_size_prior_and_clip_parameters_are_named(tmp_path: Path, override: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        pipe = tiny_pipeline(tmp_path, tuple(override.split()))
        pipe.resolve("render-pseudo-gt")


def test_a_size_prior_without_the_models_boxes_is_a_clear_error(runs, tmp_path: Path) -> None:
    """A shape basis from before the size prior (no model boxes in shape_basis.npz): fit-shapes
    stops with a message that says what is missing, instead of fitting with another prior."""
    from shape_prior.pca import ShapeBasis
    from stages.fit_shapes import _basis

    pipe, _ = runs["vob"]
    src = pipe.store.version_dir("shape-basis", pipe.resolve("shape-basis").version) / "shape_basis.npz"
    with np.load(src) as z:
        keys = {k: z[k] for k in z.files if k not in ("model_dims", "model_coeffs")}
    old = Artifact("shape-basis", "old", tmp_path / "store", pipe.outputs_of)
    old.root.mkdir(parents=True)
    np.savez(old.path("shape_basis"), **keys)
    assert ShapeBasis.load(old.path("shape_basis")).model_dims is None

    class Ctx:
        params = pipe.config["fit_shapes"]
        inputs = {"shape-basis": old}

    with pytest.raises(ValueError, match="size_prior needs a shape basis that records its models' boxes"):
        _basis(Ctx())
