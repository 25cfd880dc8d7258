"""Benchmarks (``make bench``): speed and quality figures written as JSON artifacts, never timed tests."""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Callable

import numpy as np

from synthetic.exact_gt import instance_gt_path, read_disparity_gt


def _synth_root(pipe) -> tuple[str, Path]:
    """The profile's synth-data version and directory, generated first when missing."""
    pipe.run("synth-data")
    synth = pipe.artifact("synth-data")
    return synth.version, synth.kitti_root()


def synth_sgbm(pipe) -> dict:
    """OpenCV SGBM on the synthetic val pairs against the exact GT: background vs car pixels."""
    from kitti.formats import KittiLayout, read_image, read_label, read_png_uint16, read_split
    from kitti.stereo import error_summary, sgbm_disparity

    version, root = _synth_root(pipe)
    layout = KittiLayout(root)
    ids = read_split(layout.split_file("val"))
    acc: dict[str, list] = {"background": [], "car": []}
    seconds = []
    for image_id in ids:
        left, right = read_image(layout.image_2(image_id)), read_image(layout.image_3(image_id))
        gt = read_disparity_gt(root, image_id)
        inst = read_png_uint16(instance_gt_path(root, image_id))
        labels = read_label(layout.label_2(image_id))
        car_lines = np.array([0] + [1 if lab.type == "Car" else 0 for lab in labels], bool)
        t0 = time.perf_counter()
        pred = sgbm_disparity(left, right)
        seconds.append(time.perf_counter() - t0)
        for name, mask in (("background", inst == 0), ("car", car_lines[inst])):
            region = mask & (gt > 0)
            valid = region & (pred > 0)
            acc[name].append((np.abs(pred[valid] - gt[valid]), gt[valid], int(region.sum())))
    out: dict = {"synth_data_version": version, "frames": len(ids), "sgbm_seconds_per_frame": float(np.median(seconds))}
    for name, parts in acc.items():  # pooled over all pixels of the split, not averaged per frame
        err = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0)
        gt = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0)
        out[name] = error_summary(err, gt, sum(p[2] for p in parts))
    return out


def synth_speed(pipe, n_frames: int = 6) -> dict:
    """Seconds per synthetic frame by phase (one process), on the profile's world settings."""
    from synthetic import world as W
    from synthetic.lidar import LidarSpec, scan
    from synthetic.render import RayCaster, render_view

    params = pipe.config["synth_data"]
    spec = params.world()
    phases: dict[str, list[float]] = {k: [] for k in ("layout_and_meshes", "render_two_views", "lidar", "labels", "total")}
    for i in range(n_frames):
        t0 = time.perf_counter()
        rng = W.frame_rng(params.seed + 1000, i)
        calib = spec.calibration()
        layout = W.sample_layout(spec, rng)
        scene, cars = W.build_scene(layout, spec)
        caster = RayCaster(scene)
        t1 = time.perf_counter()
        left = render_view(scene, caster, calib.P2, spec.width, spec.height, rng=rng, view_name="left")
        render_view(scene, caster, calib.P3, spec.width, spec.height, rng=rng, view_name="right")
        t2 = time.perf_counter()
        scan(scene, caster, W.velo_to_rect_matrix(calib), LidarSpec(), rng)
        t3 = time.perf_counter()
        W.make_labels(layout, scene, cars, left.object_id, calib, spec)
        t4 = time.perf_counter()
        for k, v in zip(phases, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0)):
            phases[k].append(v)
    return {"frames": n_frames, "width": spec.width, "height": spec.height,
            "median_seconds": {k: float(np.median(v)) for k, v in phases.items()}}


_FRAME_TIMER = """
import sys, time
sys.path.insert(0, sys.argv[1])
from pipeline.config import load_config
from stages import SCHEMA
import synthetic.world as world
assert world.__file__.startswith(sys.argv[1]), world.__file__
params = load_config(sys.argv[2], [], SCHEMA)["synth_data"]
spec = params.world()
world.generate_frame(spec, params.seed, 0)  # imports, caches and JIT before the first timed frame
print("ready", flush=True)
for line in sys.stdin:
    t0 = time.perf_counter()
    world.generate_frame(spec, params.seed, int(line))
    print(time.perf_counter() - t0, flush=True)
"""


def synth_speed_vs(pipe, ref: str = "HEAD", frames: int = 0) -> dict:
    """Seconds per synthetic frame of this checkout against git revision ``ref``, interleaved.

    One worker process per code tree (``ref`` in a temporary git worktree), each generating the
    profile's val frames with its own world settings; the frames alternate between the workers with
    the order rotated each frame, so this VM's drifting speed falls on both alike. ``frames`` limits
    the count (0: the whole val split). The ref must have ``stages.SCHEMA`` and ``pipeline.config``.
    """
    import subprocess
    import sys
    import tempfile

    from stages.synth_data import frame_ids, split_of

    repo = Path(__file__).resolve().parents[1]
    params = pipe.config["synth_data"]
    ids = [int(i) for i in frame_ids(params) if split_of(params, i) == "val"]
    ids = ids[:frames] if frames > 0 else ids
    try:
        commit = subprocess.run(["git", "-C", str(repo), "rev-parse", "--verify", f"{ref}^{{commit}}"],
                                capture_output=True, text=True, check=True).stdout.strip()
    except (subprocess.CalledProcessError, FileNotFoundError) as err:
        raise ValueError(f"--ref {ref!r}: not a git revision of {repo}") from err
    with tempfile.TemporaryDirectory(prefix="synth-speed-vs-") as tmp:
        ref_tree = Path(tmp) / "ref"
        subprocess.run(["git", "-C", str(repo), "worktree", "add", "--detach", str(ref_tree), commit],
                       capture_output=True, check=True)
        trees = {"ref": ref_tree, "this": repo}
        workers: dict[str, subprocess.Popen] = {}
        try:
            workers = {name: subprocess.Popen([sys.executable, "-c", _FRAME_TIMER, str(tree), pipe.config.profile],
                                              cwd=tree, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                       for name, tree in trees.items()}
            for name, w in workers.items():
                if w.stdout.readline().strip() != "ready":
                    raise RuntimeError(f"the {name} worker ({trees[name]}) did not start")
            seconds: dict[str, list[float]] = {name: [] for name in workers}
            order = list(workers)
            for n, image_id in enumerate(ids):
                for name in order[n % 2:] + order[:n % 2]:
                    workers[name].stdin.write(f"{image_id}\n")
                    workers[name].stdin.flush()
                    seconds[name].append(float(workers[name].stdout.readline()))
            for w in workers.values():
                w.stdin.close()
                w.wait()
        finally:
            for w in workers.values():  # after an error, no worker outlives the worktree
                if w.poll() is None:
                    w.kill()
            subprocess.run(["git", "-C", str(repo), "worktree", "remove", "--force", str(ref_tree)],
                           capture_output=True)
    ref_s, this_s = np.array(seconds["ref"]), np.array(seconds["this"])
    return {"ref": ref, "ref_commit": commit, "frames": len(ids),
            "ref_seconds": {"sum": float(ref_s.sum()), "median": float(np.median(ref_s))},
            "this_seconds": {"sum": float(this_s.sum()), "median": float(np.median(this_s))},
            "ratio_of_sums": float(this_s.sum() / ref_s.sum()),
            "median_per_frame_ratio": float(np.median(this_s / ref_s))}


def _library_meshes(pipe) -> tuple[str, list[tuple[np.ndarray, np.ndarray]]]:
    from readers.outputs import load_mesh, load_models

    cad = pipe.artifact(pipe.run("cad-library")[-1].stage)
    return cad.version, [load_mesh(cad, row) for row in load_models(cad) if row["status"] == "ok"]


def _sdf_of(args: tuple) -> float:
    from shape_prior.tsdf import mesh_sdf

    vertices, faces, grid = args
    t0 = time.perf_counter()
    mesh_sdf(vertices, faces, grid)
    return time.perf_counter() - t0


def tsdf(pipe, workers: int = 2) -> dict:
    """Meshes -> signed-distance volumes on the profile's grid: per phase in one process, then the
    whole library with a pool of ``workers`` processes (how the shape-basis stage runs it)."""
    import multiprocessing as mp

    from shape_prior.tsdf import inside_mask, mesh_sdf, unsigned_distance

    grid = pipe.config["shape_basis"].grid()
    version, meshes = _library_meshes(pipe)
    v0, f0 = meshes[0]
    t0 = time.perf_counter()
    mesh_sdf(v0, f0, grid)  # JIT compile (or load from numba's cache)
    warmup = time.perf_counter() - t0
    dist, sign = [], []
    points = grid.points()
    for v, f in meshes[: min(10, len(meshes))]:
        t0 = time.perf_counter()
        ud = unsigned_distance(points, v, f)
        t1 = time.perf_counter()
        inside_mask(v, f, grid, ud.reshape(grid.shape))
        t2 = time.perf_counter()
        dist.append(t1 - t0)
        sign.append(t2 - t1)
    ctx = mp.get_context("spawn")
    t0 = time.perf_counter()
    with ctx.Pool(workers) as pool:
        pool.map(_sdf_of, [(v, f, grid) for v, f in meshes[:workers]])  # warm the workers' JIT
        t1 = time.perf_counter()
        pool.map(_sdf_of, [(v, f, grid) for v, f in meshes], chunksize=4)
        t2 = time.perf_counter()
    return {
        "cad_library_version": version, "meshes": len(meshes), "grid_shape": list(grid.shape),
        "mean_faces": float(np.mean([len(f) for _, f in meshes])),
        "first_call_seconds": round(warmup, 3),
        "one_process": {"distance_seconds": round(float(np.median(dist)), 4),
                        "sign_seconds": round(float(np.median(sign)), 4),
                        "per_mesh_seconds": round(float(np.median(np.add(dist, sign))), 4)},
        "pool": {"workers": workers, "worker_start_seconds": round(t1 - t0, 2),
                 "library_seconds": round(t2 - t1, 2), "meshes_per_second": round(len(meshes) / (t2 - t1), 2)},
    }


def field_sampling(pipe, batch: int = 256, points: int = 1024, k: int = 5, repeats: int = 5) -> dict:
    """Batched trilinear sampling of K-component fields (the shape solver's inner loop), against
    the per-instance reference, on the profile's grid with random components."""
    from shape_prior.field import basis_at_points, reference_sample_field, sample_field, trilinear_stencil

    grid = pipe.config["shape_basis"].grid()
    rng = np.random.default_rng(0)
    mean = rng.normal(size=grid.size).astype(np.float32)
    comps = rng.normal(size=(k, grid.size)).astype(np.float32)
    lo, hi = np.asarray(grid.lower), np.asarray(grid.upper)
    pts = lo + (hi - lo) * rng.random((batch, points, 3))
    z = rng.normal(size=(batch, k))

    def best(fn) -> float:
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times)

    out: dict = {"instances": batch, "points_per_instance": points, "k": k, "grid_shape": list(grid.shape)}
    for name, dtype in (("float64", np.float64), ("float32", np.float32)):
        stencil = trilinear_stencil(grid, pts, dtype=dtype)
        out[name] = {
            "stencil_seconds": round(best(lambda: trilinear_stencil(grid, pts, dtype=dtype)), 4),
            "basis_at_points_seconds": round(best(lambda: basis_at_points(mean, comps, grid, pts, stencil=stencil, dtype=dtype)), 4),
            "sample_field_with_gradient_seconds": round(best(lambda: sample_field(mean, comps, z, grid, pts, dtype=dtype)), 4),
        }
    small = (8, 128)
    t_ref = best(lambda: reference_sample_field(mean, comps, z[: small[0]], grid, pts[: small[0], : small[1]]))
    t_fast = out["float64"]["sample_field_with_gradient_seconds"]
    out["reference_us_per_point"] = round(1e6 * t_ref / (small[0] * small[1]), 2)
    out["fast_us_per_point"] = round(1e6 * t_fast / (batch * points), 3)
    out["speedup"] = round(out["reference_us_per_point"] / out["fast_us_per_point"], 1)
    return out


def _fit_problem(pipe):
    """The profile's fitted instances (status ok) with the points they were fitted to, as one
    ShapeFitProblem: the residuals every solver below is given."""
    from readers.outputs import in_basis_frame, load_basis, load_instances, load_points
    from stages.fit_shapes import fit_problem, free_space_of

    pipe.run("fit-shapes")
    fit = pipe.artifact("fit-shapes")
    p = pipe.config["fit_shapes"]
    basis = load_basis(fit.input("shape-basis"))
    rows = [r for r in load_instances(fit) if r["status"] == "ok"]
    raw, cache = [], {}
    for r in rows:
        if r["image_id"] not in cache:
            cache.clear()
            cache[r["image_id"]] = load_points(fit, r["image_id"])
        raw.append(cache[r["image_id"]][r["line"]])
    points = [in_basis_frame(r, pts)[0] for r, pts in zip(rows, raw)]  # the solvers' view
    free = free_space_of(pipe.context("fit-shapes"), rows)
    t0 = time.perf_counter()
    problem = fit_problem(basis, p, pipe.config["pseudo_gt"].variant, rows, raw, free)
    return fit.version, problem, points, p, time.perf_counter() - t0


def shape_solver(pipe, n_reference: int = 0) -> dict:
    """The batched LM solver against Ceres (pyceres, DENSE_QR, one problem per instance) and
    scipy's 'lm' on the profile's fitted instances: the same residuals and Jacobians, the same
    start (the prior's mean, as fit-shapes), measured side by side. Ceres and scipy get every
    residual row (points, hinge voxels, prior, free-space samples); ours the exactly equivalent
    compressed rows.
    ``n_reference`` limits the reference solvers to the first N instances (0 = all)."""
    from shape_prior.solver import least_squares_batched, solve_ceres, solve_scipy

    version, problem, points, p, setup = _fit_problem(pipe)
    n = problem.n
    idx = np.arange(n)
    z0 = problem.start()
    t0 = time.perf_counter()
    res = least_squares_batched(lambda z, i: problem.compressed(z, idx[i]), z0,
                                max_iterations=p.max_iterations, chunk_size=512)
    ours_seconds = time.perf_counter() - t0
    ours_cost = 0.5 * problem.terms(res.x)["total"]
    m = n if n_reference <= 0 else min(n, n_reference)
    # Built one at a time (each holds a dense hinge Jacobian block), outside the timed solves.
    sample = [problem.full_residuals(b, points[b]) for b in range(min(m, 200))]
    out: dict = {"fit_shapes_version": version, "instances": n, "k": p.k,
                 "residual_rows_full_median": int(np.median([len(f(z0[b])[0]) for b, f in enumerate(sample)])),
                 "problem_setup_seconds": round(setup, 3), "size_prior": problem.prior is not None,
                 "w_free": problem.weights.w_free, "free_points_median": float(np.median(problem.n_free))}
    solve_scipy(sample[0], z0[0])
    solve_ceres(sample[0], z0[0], max_iterations=p.max_iterations)  # warm up imports
    del sample
    for name, solve in (("ceres", lambda f, x0: solve_ceres(f, x0, max_iterations=p.max_iterations)),
                        ("scipy", lambda f, x0: solve_scipy(f, x0))):
        costs, seconds = np.zeros(m), 0.0
        for b in range(m):
            f = problem.full_residuals(b, points[b])
            t0 = time.perf_counter()
            costs[b] = solve(f, z0[b])[1]
            seconds += time.perf_counter() - t0
        rel = (ours_cost[:m] - costs) / np.maximum(costs, 1e-300)
        out[name] = {"instances": m, "seconds": round(seconds, 3),
                     "instances_per_second": round(m / seconds, 1),
                     "share_ours_equal_or_lower_1e-6": round(float(np.mean(rel <= 1e-6)), 5),
                     "max_relative_excess": float(rel.max()), "median_relative_difference": float(np.median(rel))}
    out["ours"] = {"instances": n, "seconds": round(ours_seconds, 3),
                   "instances_per_second": round(n / ours_seconds, 1),
                   "iterations_mean": round(float(res.iterations.mean()), 2),
                   "terminations": {str(k): int(v) for k, v in zip(*np.unique(res.termination, return_counts=True))}}
    out["speedup_vs_ceres"] = round(out["ours"]["instances_per_second"] / out["ceres"]["instances_per_second"], 1)
    out["speedup_vs_scipy"] = round(out["ours"]["instances_per_second"] / out["scipy"]["instances_per_second"], 1)
    return out


def real_pseudo_gt(pipe, root: Path | None = None) -> dict:
    """vob pseudo-GT on real KITTI frames (``root``; else the profile's ``dataset.root`` when it
    names one, else the shared fixtures, ``disprcnn.fixtures.kitti_fixtures``): for each
    labelled car, the rendered depth against the LiDAR points that project into its rendered mask
    (median absolute depth error: check-pseudo-gt's table, joined with the fits). The profile's settings, except: dataset.root = ``root``,
    pseudo_gt.variant = vob, and a procedural CAD library scaled to KITTI's car sizes
    (cad.size_rule = dims, as the paper profile has it) unless the profile names a cad.dir.

    Two point sets: every LiDAR point projecting into the mask, and those of them inside the car's
    box (enlarged as fit-shapes enlarges it). The LiDAR sits 0.27 m behind and 0.08 m above camera
    2, so it sees road and walls the car hides from the camera; those project into the mask too
    and are not observations of the car."""
    import dataclasses

    from disprcnn.fixtures import kitti_fixtures
    from pipeline.config import Config
    from pipeline.runner import Pipeline, RunOptions
    from readers.outputs import load_instances
    from stages import STAGES

    root = Path(root or pipe.config["dataset"].root or kitti_fixtures())
    if not root.is_dir():
        raise FileNotFoundError(f"no KITTI frames at {root}")
    sections = dict(pipe.config.sections)
    sections["dataset"] = dataclasses.replace(sections["dataset"], root=str(root))
    sections["pseudo_gt"] = dataclasses.replace(sections["pseudo_gt"], variant="vob")
    if not sections["cad"].dir:
        sections["cad"] = dataclasses.replace(sections["cad"], size_rule="dims")
    real = Pipeline(STAGES, Config(pipe.config.profile, sections), pipe.store)
    real.run("check-pseudo-gt", RunOptions(quiet=True))  # the per-car LiDAR check every run makes
    render, fit = real.artifact("render-pseudo-gt"), real.artifact("fit-shapes")
    fitted = {(r["image_id"], r["line"]): r for r in load_instances(fit).rows()}
    cars = []
    for c in real.artifact("check-pseudo-gt").rows("cars"):
        r = fitted[(c["image_id"], c["line"])]
        cars.append({"image_id": c["image_id"], "line": c["line"], "depth_m": round(r["loc_z"], 2),
                     "fit_status": r["status"], "points_fitted": r["n_points"],
                     "lidar_in_mask": c["lidar_in_mask"], "lidar_in_mask_and_box": c["lidar_in_mask_and_box"],
                     **{k: None if c[k] is None else round(c[k], 4)
                        for k in ("median_abs_depth_error_m", "median_abs_depth_error_all_in_mask_m")}})
    out: dict = {"root": str(root), "render_pseudo_gt_version": render.version, "cars": cars}
    for key in ("median_abs_depth_error_m", "median_abs_depth_error_all_in_mask_m"):
        errs = [c[key] for c in cars if c[key] is not None]
        name = "car_points" if key == "median_abs_depth_error_m" else "all_in_mask"
        out[f"{name}_median_of_car_medians_m"] = round(float(np.median(errs)), 4) if errs else None
        out[f"{name}_cars_below_10cm"] = sum(e < 0.10 for e in errs)
    out["cars"] = cars
    return out


def _process_chunk(args: tuple) -> tuple[int, float]:
    """Worker: one stage's process() on a chunk of frames in a scratch directory."""
    profile, sections, store_root, stage, ids, workdir = args
    from pipeline.config import Config
    from pipeline.runner import Pipeline
    from pipeline.store import Store
    from stages import STAGES

    pipe = Pipeline(STAGES, Config(profile, sections), Store(Path(store_root)))
    ctx = pipe.context(stage, Path(workdir))
    Path(workdir).mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = pipe.stage(stage).process(ctx, ids)
    n = sum(len(r.get("instances", [])) for r in rows)
    return n, time.perf_counter() - t0


def pseudo_gt_throughput(pipe, n_frames: int = 120, workers: int = 2, target: int = 28000) -> dict:
    """fit-shapes then render-pseudo-gt on ``n_frames`` frames with a pool of ``workers`` processes
    (how the stages run), timed per stage after the workers have warmed up, and the rate
    extrapolated to ``target`` instances (KITTI's training-set cars)."""
    import multiprocessing as mp
    import tempfile

    pipe.run("render-pseudo-gt")  # inputs of both stages exist
    frames = pipe.artifact("dataset").rows("frames")
    ids = [f["image_id"] for f in frames if f["status"] == "ok"][:n_frames]
    chunks = [ids[i:i + 10] for i in range(0, len(ids), 10)]
    import os

    from pipeline.runner import WORKER_THREAD_VARS

    out: dict = {"frames": len(ids), "workers": workers, "variant": pipe.config["pseudo_gt"].variant}
    os.environ.update({k: "1" for k in WORKER_THREAD_VARS})  # as the runner's workers
    with tempfile.TemporaryDirectory() as tmp, mp.get_context("spawn").Pool(workers) as pool:
        common = (pipe.config.profile, dict(pipe.config.sections), str(pipe.store.root))
        total = 0.0
        for stage in ("fit-shapes", "render-pseudo-gt"):
            warm = [(*common, stage, chunks[0][:1], f"{tmp}/{stage}-warm{w}") for w in range(workers)]
            pool.map(_process_chunk, warm)
            t0 = time.perf_counter()
            res = pool.map(_process_chunk, [(*common, stage, c, f"{tmp}/{stage}") for c in chunks], chunksize=1)
            wall = time.perf_counter() - t0
            n = sum(r[0] for r in res)
            total += wall
            out[stage] = {"instances": n, "wall_seconds": round(wall, 2), "instances_per_second": round(n / wall, 1)}
        n = out["fit-shapes"]["instances"]
    out["combined_instances_per_second"] = round(n / total, 1)
    out[f"minutes_for_{target}_instances"] = round(target / (n / total) / 60, 2)
    return out


def _random_label_folders(root: Path, n_frames: int, per_frame: int, seed: int) -> None:
    """KITTI-format GT and prediction folders of random cars, pedestrians and cyclists with
    noisy detections of them plus false positives (for timing the evaluation at KITTI's size)."""
    from kitti.formats import LabelRecord, write_label

    rng = np.random.default_rng(seed)
    classes = ["Car"] * 6 + ["Pedestrian", "Cyclist", "Van", "DontCare"]
    (root / "gt").mkdir(parents=True)
    (root / "pred").mkdir()
    for f in range(n_frames):
        gts, preds = [], []
        for _ in range(max(1, rng.poisson(per_frame / 2))):
            cls = classes[rng.integers(len(classes))]
            x1, y1 = rng.uniform(0, 1100), rng.uniform(100, 300)
            w, h = rng.uniform(15, 200), rng.uniform(15, 120)
            if cls == "DontCare":
                gts.append(LabelRecord("DontCare", -1, -1, -10, (x1, y1, x1 + w, y1 + h), (-1, -1, -1),
                                       (-1000, -1000, -1000), -10))
                continue
            loc = (rng.uniform(-15, 15), rng.uniform(1.4, 1.8), rng.uniform(5, 60))
            dims = (rng.uniform(1.4, 1.7), rng.uniform(1.5, 1.8), rng.uniform(3.5, 4.5))
            ry = rng.uniform(-np.pi, np.pi)
            gts.append(LabelRecord(cls, float(rng.choice([0.0, 0.2, 0.4])), int(rng.integers(0, 3)), 0.0,
                                   (x1, y1, x1 + w, y1 + h), dims, loc, ry))
            if rng.random() < 0.85:
                jitter = rng.normal(0, 0.3, 3)
                preds.append(LabelRecord(cls, -1, -1, 0.1, (x1 + rng.normal(0, 3), y1, x1 + w, y1 + h), dims,
                                         tuple(np.add(loc, jitter)), ry + rng.normal(0, 0.1),
                                         score=float(rng.random())))
        while len(preds) < per_frame:
            x1, y1 = rng.uniform(0, 1100), rng.uniform(100, 300)
            preds.append(LabelRecord("Car", -1, -1, 0.0, (x1, y1, x1 + 60, y1 + 40), (1.5, 1.6, 3.9),
                                     (rng.uniform(-15, 15), 1.6, rng.uniform(5, 60)), 0.0, score=float(rng.random())))
        write_label(root / "gt" / f"{f:06d}.txt", gts)
        write_label(root / "pred" / f"{f:06d}.txt", preds)


def kitti_eval(pipe, n_frames: int = 3769, per_frame: int = 15) -> dict:
    """The KITTI evaluation (all classes, both overlap settings, R11 and R40, 2D/BEV/3D/AOS) on
    KITTI's val size: 3,769 frames with about 15 predictions each, read from label folders."""
    import tempfile

    from kitti import evaluation as ke

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        _random_label_folders(root, n_frames, per_frame, seed=0)
        t0 = time.perf_counter()
        gt, pred, _ = ke.load_folders(root / "gt", root / "pred", None)
        t1 = time.perf_counter()
        result = ke.evaluate_with_curves(gt, pred)
        t2 = time.perf_counter()
    n_pred = sum(len(v) for v in pred.values())
    return {"frames": len(gt), "predictions": n_pred, "read_seconds": round(t1 - t0, 2),
            "evaluate_seconds": round(t2 - t1, 2), "total_seconds": round(t2 - t0, 2),
            "car_0.7_R40_3d": [round(v, 2) for v in result.ap["Car"]["0.7"]["R40"]["3d"]]}


def idisp_runtime(pipe, n_frames: int = 8, threads: int = 2) -> dict:
    """Per frame: iDispNet on all of a frame's car RoIs (crop-and-align, the network, the map back
    to the image) against the full-frame network on the whole padded frame, both with the
    profile's width and depth ([idispnet]; the full-frame network with train_fullframe.max_disp), on the
    synthetic val frames with the most cars. The RoIs are the labelled cars' 3D boxes projected
    into both cameras (the crops have one size whatever the boxes, so the cost is the same). Runtime does not depend on the weights, so both networks are freshly built."""
    import torch

    from kitti.formats import KittiLayout, read_calib, read_image, read_label, read_split
    from kitti.geometry import Boxes3D
    from networks.idispnet import IDispNet
    from networks.instance_data import frame_rois, image_tensor, normalise
    from networks.roi_align import crop_pair, to_full_frame
    from networks.tasks import predict_full_frame
    from readers.sections import full_frame_network
    from shape_prior.render import project_box

    torch.set_num_threads(threads)
    _, root = _synth_root(pipe)
    layout = KittiLayout(root)
    cfg_roi = pipe.config["idispnet"]
    cfg_full = full_frame_network(cfg_roi, pipe.config["train_fullframe"].max_disp)
    roi_net, full_net = IDispNet.from_config(cfg_roi).eval(), IDispNet.from_config(cfg_full).eval()

    def cars(image_id: str) -> list:
        return [r for r in read_label(layout.label_2(image_id)) if r.type == "Car"]

    ids = sorted(read_split(layout.split_file("val")), key=lambda i: -len(cars(i)))[:n_frames]
    roi_s, full_s, n_rois = [], [], []
    with torch.no_grad():
        for image_id in ids:
            calib = read_calib(layout.calib(image_id))
            left, right = read_image(layout.image_2(image_id)), read_image(layout.image_3(image_id))
            h, w = left.shape[:2]
            usable = []
            for rec in cars(image_id):
                corners = Boxes3D([[*rec.location, *rec.dimensions, rec.rotation_y]]).corners()[0]
                lb, rb = project_box(corners, calib.P2, w, h, 0.5), project_box(corners, calib.P3, w, h, 0.5)
                if lb and rb and lb[2] > lb[0] and rb[2] > rb[0] and lb[3] > lb[1]:
                    usable.append({"left_box": list(lb), "right_box": list(rb)})
            lt_img, rt_img = image_tensor(left), image_tensor(right)
            t0 = time.perf_counter()
            if usable:
                rois = frame_rois(usable, h, w)
                lc, rc = crop_pair(lt_img, rt_img, rois, (cfg_roi.roi_size, cfg_roi.roi_size))
                pred = roi_net(normalise(lc.round()), normalise(rc.round())).disparity
                to_full_frame(pred, rois)
            t1 = time.perf_counter()
            predict_full_frame(full_net, lt_img.to(torch.uint8), rt_img.to(torch.uint8), "cpu")
            t2 = time.perf_counter()
            roi_s.append(t1 - t0)
            full_s.append(t2 - t1)
            n_rois.append(len(usable))
    roi_mean, full_mean = float(np.mean(roi_s)), float(np.mean(full_s))
    return {"frames": len(ids), "image_size": [int(h), int(w)], "threads": threads,
            "rois_per_frame": round(float(np.mean(n_rois)), 2),
            "idispnet": {"base_channels": cfg_roi.base_channels, "roi_size": cfg_roi.roi_size,
                         "disparities": cfg_roi.num_disparities, "seconds_per_frame": round(roi_mean, 4)},
            "full_frame": {"base_channels": cfg_full.base_channels, "disparities": cfg_full.num_disparities,
                           "seconds_per_frame": round(full_mean, 4)},
            "speedup": round(full_mean / roi_mean, 2) if roi_mean else None}


def smrcnn_speed(pipe, train_steps: int = 6, n_frames: int = 10, threads: int = 2) -> dict:
    """The stereo Mask R-CNN of the profile ([smrcnn], [train_smrcnn].batch_size), side by side in
    one process: seconds per training step in fp32 and under bf16 autocast (the same batches, after
    a warm-up step each), and inference seconds per frame with its parts (backbone, RPN, box head,
    masks pasted at full resolution) in fp32 with the trained network (train-smrcnn, run first when
    missing: how many detections a frame carries sets the cost of its masks), on the val frames with
    the most cars."""
    import torch

    from kitti.formats import KittiLayout, read_image, read_label
    from networks.tasks import StereoDetectionTask
    from readers.outputs import frames_of_split, kitti_root, load_detector
    from stages.predict_2d import detect_frame
    from stages.train_smrcnn import training_frames

    torch.set_num_threads(threads)
    pipe.run("train-smrcnn")
    dataset, render = pipe.artifact("dataset"), pipe.artifact("render-pseudo-gt")
    config, batch = pipe.config["smrcnn"], pipe.config["train_smrcnn"].batch_size
    train_set, _ = training_frames(dataset, render, frames_of_split(dataset, "train")[:batch * (train_steps + 1)],
                                   config.image_scale)
    result: dict = {"threads": threads, "batch_size": batch, "input_size": list(train_set.left.shape[-2:]),
                    "backbone": config.backbone, "train_step_seconds": {}}
    for name, bf16 in (("fp32", False), ("bf16", True)):
        torch.manual_seed(0)
        task = StereoDetectionTask(config, train_set, 0.0, bf16)
        model = task.build_model().train()
        optimiser = torch.optim.AdamW(model.parameters(), lr=1e-4)
        times = []
        for step in range(train_steps + 1):
            t0 = time.perf_counter()
            loss = task.loss(model, torch.arange(step * batch, (step + 1) * batch) % len(train_set),
                             torch.Generator().manual_seed(step))
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            times.append(time.perf_counter() - t0)
        result["train_step_seconds"][name] = round(float(np.median(times[1:])), 4)
    result["bf16_speedup"] = round(result["train_step_seconds"]["fp32"] / result["train_step_seconds"]["bf16"], 3)
    layout = KittiLayout(kitti_root(dataset))
    val = sorted((f["image_id"] for f in frames_of_split(dataset, "val")),
                 key=lambda i: -sum(r.type == "Car" for r in read_label(layout.label_2(i))))[:n_frames]
    _, model = load_detector(pipe.artifact("train-smrcnn"))
    params = pipe.config["predict_2d"]
    parts: dict[str, float] = {}
    total = []
    for image_id in val:
        left, right = read_image(layout.image_2(image_id)), read_image(layout.image_3(image_id))
        t0 = time.perf_counter()
        detect_frame(model, config, left, right, params, parts)
        total.append(time.perf_counter() - t0)
    result["inference"] = {"frames": len(val), "seconds_per_frame": round(float(np.mean(total)), 4),
                           "parts_seconds_per_frame": {k: round(v / len(val), 4) for k, v in parts.items()}}
    return result


def idisp_step(pipe, steps: int = 6, rounds: int = 3, threads: int = 2) -> dict:
    """Seconds per iDispNet training step (the profile's [idispnet], [train_idisp].batch_size random
    crops, forward, backward and AdamW), as built and in the reference formulation (the 3D part in
    the default memory layout, the trilinear upsampling by ``F.interpolate``), alternating
    ``rounds`` times in one process so that both see the same machine; the medians and their
    ratio. Both formulations start from the same weights, and the first step's outputs are
    compared too."""
    import contextlib

    import torch
    import torch.nn.functional as F

    import networks.idispnet as idispnet

    torch.set_num_threads(threads)
    config, batch = pipe.config["idispnet"], pipe.config["train_idisp"].batch_size
    size = config.roi_size
    generator = torch.Generator().manual_seed(0)
    left, right = torch.rand(batch, 3, size, size, generator=generator), torch.rand(batch, 3, size, size,
                                                                                      generator=generator)

    def reference_upsample(volume, out_size):
        return F.interpolate(volume[:, None], size=out_size, mode="trilinear", align_corners=False)[:, 0]

    @contextlib.contextmanager
    def reference():
        upsample, layout = idispnet.trilinear_upsample, idispnet.AGGREGATION_MEMORY_FORMAT
        idispnet.trilinear_upsample, idispnet.AGGREGATION_MEMORY_FORMAT = reference_upsample, torch.contiguous_format
        try:
            yield
        finally:
            idispnet.trilinear_upsample, idispnet.AGGREGATION_MEMORY_FORMAT = upsample, layout

    def run(context) -> tuple[list[float], torch.Tensor]:
        torch.manual_seed(0)
        model = idispnet.IDispNet.from_config(config).train()
        optimiser = torch.optim.AdamW(model.parameters(), lr=1e-3)
        times, first = [], None
        with context():
            for _ in range(steps + 1):
                t0 = time.perf_counter()
                out = model(left, right)
                loss = sum(stage.mean() for stage in out.stages)
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
                times.append(time.perf_counter() - t0)
                first = out.disparity.detach() if first is None else first
        return times[1:], first

    seconds: dict[str, list[float]] = {"as_built": [], "reference": []}
    for _ in range(rounds):
        reference_times, reference_first = run(reference)
        built_times, built_first = run(contextlib.nullcontext)
        seconds["reference"] += reference_times
        seconds["as_built"] += built_times
    medians = {k: round(float(np.median(v)), 4) for k, v in seconds.items()}
    return {"threads": threads, "batch_size": batch, "roi_size": size, "steps_per_round": steps, "rounds": rounds,
            "step_seconds": medians, "speedup": round(medians["reference"] / medians["as_built"], 3),
            "first_step_max_disparity_difference_px": float((built_first - reference_first).abs().max())}


def infer_runtime(pipe, n_frames: int = 10, threads: int = 2) -> dict:
    """``disprcnn infer`` (stereo Mask R-CNN -> crop-and-align and iDispNet on the detected RoIs
    -> the 3D detector) in seconds per frame and per part, with the profile's trained networks
    (``make detect`` first, else this runs it), on the val frames with the most cars; beside it the
    full-frame network (train-fullframe's architecture; freshly built: runtime does not depend on
    the weights) on the same frames, for iDispNet's speed-up over it: one frame a pass (a user's
    single pair; PyTorch then runs the half-resolution 3D convolutions on its slow reference
    kernels) and two a pass (predict-fullframe's way, oneDNN's kernels throughout)."""
    import torch

    from disprcnn.infer import infer_frame, load_models
    from kitti.formats import KittiLayout, read_calib, read_image, read_label
    from networks.idispnet import IDispNet
    from networks.instance_data import image_tensor
    from networks.tasks import predict_full_frame, predict_full_frames
    from readers.outputs import frames_of_split, kitti_root
    from readers.sections import full_frame_network

    pipe.run("predict-box3d-detected")
    models = load_models(pipe, threads)
    dataset = pipe.artifact("dataset")
    layout = KittiLayout(kitti_root(dataset))
    val = sorted((f["image_id"] for f in frames_of_split(dataset, "val")),
                 key=lambda i: (-sum(r.type == "Car" for r in read_label(layout.label_2(i))), i))[:n_frames]
    full_net = IDispNet.from_config(full_frame_network(pipe.config["idispnet"],
                                                       pipe.config["train_fullframe"].max_disp)).eval()
    full_s, boxes, pairs = [], 0, []
    torch.set_num_threads(threads)
    for image_id in val:
        left, right = read_image(layout.image_2(image_id)), read_image(layout.image_3(image_id))
        rows, _ = infer_frame(models, image_id, left, right, read_calib(layout.calib(image_id)))
        boxes += sum(r["status"] == "ok" for r in rows)
        pairs.append((image_tensor(left).to(torch.uint8), image_tensor(right).to(torch.uint8)))
        with torch.no_grad():
            t0 = time.perf_counter()
            predict_full_frame(full_net, *pairs[-1], "cpu")
            full_s.append(time.perf_counter() - t0)
    with torch.no_grad():
        t0 = time.perf_counter()
        predict_full_frames(full_net, pairs, 2, "cpu")
        two = round((time.perf_counter() - t0) / len(pairs), 4)
    mean = {k: round(float(np.mean(v)), 4) for k, v in models.timings.items()}
    full = round(float(np.mean(full_s)), 4)
    return {"frames": len(val), "threads": threads, "versions": models.versions, "boxes_per_frame": boxes / len(val),
            "seconds_per_frame": mean, "full_frame_network_seconds_per_frame": full,
            "idispnet_speedup_over_full_frame": round(full / mean["idispnet"], 2) if mean["idispnet"] else None,
            # with the SGBM offset prior ([predict_idisp] offset_prior) counted as part of iDispNet's work
            "idispnet_and_offset_prior_speedup_over_full_frame":
                round(full / (mean["idispnet"] + mean["offset_prior"]), 2) if mean["idispnet"] else None,
            "full_frame_network_seconds_per_frame_two_a_pass": two,
            "idispnet_speedup_over_full_frame_two_a_pass": round(two / mean["idispnet"], 2) if mean["idispnet"] else None,
            "idispnet_and_offset_prior_speedup_over_full_frame_two_a_pass":
                round(two / (mean["idispnet"] + mean["offset_prior"]), 2) if mean["idispnet"] else None}


# One training through networks.tasks.launch in a fresh process: the OpenMP settings of its
# environment are the ones libgomp reads when torch loads, as for a user's `disprcnn train-*`.
_CONTENTION_CHILD = """
import json, sys, time
from pathlib import Path
import torch
import pyarrow.parquet as pq
from networks.tasks import _task_from_payload, launch
from networks.training import TrainSchedule
spec = json.loads(sys.argv[1])
task = _task_from_payload(torch.load(spec["payload"], weights_only=True))
schedule = TrainSchedule(steps=spec["steps"], batch_size=spec["batch"], lr=1e-4, warmup_steps=0, weight_decay=0.0,
                         min_lr_ratio=1.0, checkpoint_every=1000, log_every=1, val_every=0)
t0 = time.perf_counter()
summary = launch(task, schedule, Path(spec["out"]), progress=False, threads=spec["threads"])
wall = time.perf_counter() - t0
seconds = [r["seconds"] for r in pq.read_table(Path(spec["out"]) / "log.parquet").to_pylist()]
print(json.dumps({"wall": wall, "step_seconds": [b - a for a, b in zip(seconds, seconds[1:])],
                  "start": summary.get("wait_policy_at_start", "default"),
                  "switches": summary.get("wait_policy_switches")}))
"""

# A competitor as the issue measured it: one single-threaded process that never sleeps.
_BUSY_LOOP = "while True:\n    pass\n"


def _contention_payloads(pipe, directory: Path, smrcnn_steps: int, idisp_steps: int) -> dict[str, tuple[Path, int, int]]:
    """The two trainings the issue measured, as torchrun-style payloads: the stereo detector on
    the profile's first train frames, iDispNet on RoIs of the profile's size (random pixels: a
    step's cost does not depend on them). name -> (payload, batch, steps)."""
    import torch

    from networks.idispnet import IDispNetConfig
    from networks.instance_data import RoISet
    from networks.tasks import RoITask, StereoDetectionTask, _payload
    from readers.outputs import frames_of_split
    from stages.train_smrcnn import resolve_bf16, training_frames

    pipe.run("render-pseudo-gt")
    dataset, render = pipe.artifact("dataset"), pipe.artifact("render-pseudo-gt")
    sm_config, sm_training = pipe.config["smrcnn"], pipe.config["train_smrcnn"]
    sm_batch = sm_training.batch_size
    frames = frames_of_split(dataset, "train")[:sm_batch * (smrcnn_steps + 1)]
    train_set, _ = training_frames(dataset, render, frames, sm_config.image_scale)
    bf16 = resolve_bf16(sm_training.bf16)
    idisp_config: IDispNetConfig = pipe.config["idispnet"]
    idisp_batch, size = pipe.config["train_idisp"].batch_size, idisp_config.roi_size
    n = idisp_batch * (idisp_steps + 1)
    gen = torch.Generator().manual_seed(0)
    rois = RoISet(torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8, generator=gen),
                  torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8, generator=gen),
                  idisp_config.min_disp / 2 + torch.rand((n, size, size), generator=gen) * (idisp_config.max_disp - idisp_config.min_disp) / 2,
                  torch.ones((n, size, size), dtype=torch.bool), torch.ones(n, dtype=torch.float64), [{}] * n)
    tasks = {"train-smrcnn": (StereoDetectionTask(sm_config, train_set, 0.0, bf16), sm_batch, smrcnn_steps),
             "train-idisp": (RoITask(idisp_config, rois, RoISet.empty(size), 0.0), idisp_batch, idisp_steps)}
    out = {}
    for name, (task, batch, steps) in tasks.items():
        path = directory / f"{name}.pt"
        torch.save(_payload(task), path)
        out[name] = (path, batch, steps)
    return out


def training_contention(pipe, smrcnn_steps: int = 12, idisp_steps: int = 24, threads: int = 2) -> dict:
    """Seconds per training step of the stereo detector and of iDispNet (the profile's sizes and
    batches, ``threads`` as the demo trains) through ``networks.tasks.launch``, each run in a fresh
    process: on the idle machine and beside one busy single-threaded process that starts before it,
    *before* (``DISPRCNN_ADAPTIVE_WAIT=0``: libgomp's default wait policy throughout) and *after*
    (the policy chosen by the load, ``networks.contention``). Median step after the first; the
    wall time includes the process start and any hand-over. Run it on an otherwise idle machine."""
    import subprocess
    import sys
    import tempfile

    from networks.contention import ADAPTIVE_ENV

    repo = Path(__file__).resolve().parents[1]
    base_env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", ADAPTIVE_ENV)}
    base_env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(repo), base_env.get("PYTHONPATH")]))
    result: dict = {"cpus": os.cpu_count(), "threads": threads, "competitor": "python busy loop, one thread",
                    "trainings": {}}
    with tempfile.TemporaryDirectory() as tmp:
        payloads = _contention_payloads(pipe, Path(tmp), smrcnn_steps, idisp_steps)
        for name, (path, batch, steps) in payloads.items():
            rows = []
            for setting in ("before", "after"):
                for busy in (False, True):
                    env = dict(base_env)
                    if setting == "before":
                        env[ADAPTIVE_ENV] = "0"
                    out = Path(tmp) / f"{name}-{setting}-{int(busy)}"
                    spec = json.dumps({"payload": str(path), "threads": threads, "batch": batch, "steps": steps,
                                       "out": str(out)})
                    competitor = subprocess.Popen([sys.executable, "-c", _BUSY_LOOP]) if busy else None
                    try:
                        if busy:
                            time.sleep(1.0)  # running before the training starts, as on a shared box
                        done = subprocess.run([sys.executable, "-c", _CONTENTION_CHILD, spec], env=env, cwd=repo,
                                              capture_output=True, text=True, check=False)
                    finally:
                        if competitor is not None:
                            competitor.kill()
                            competitor.wait()
                    if done.returncode != 0:
                        raise RuntimeError(f"{name} training process failed: {done.stderr[-2000:]}")
                    run = json.loads(done.stdout.strip().splitlines()[-1])
                    rows.append({"setting": setting, "busy_competitor": busy,
                                 "step_seconds": round(float(np.median(run["step_seconds"])), 4),
                                 "wall_seconds": round(run["wall"], 2), "wait_policy_at_start": run["start"],
                                 "wait_policy_switches": run["switches"] or []})
            step = {(r["setting"], r["busy_competitor"]): r["step_seconds"] for r in rows}
            result["trainings"][name] = {
                "batch_size": batch, "steps": steps, "cases": rows,
                "before_busy_over_idle": round(step[("before", True)] / step[("before", False)], 2),
                # the goals: busy at most 2.5x idle, idle at most 10 % slower than before
                "after_busy_over_idle": round(step[("after", True)] / step[("after", False)], 2),
                "after_idle_over_before_idle": round(step[("after", False)] / step[("before", False)], 3)}
    return result


def _labels_digest(texts: dict[str, str]) -> str:
    """One sha256 over a set of label files' texts, in frame order (equal digests: equal files)."""
    import hashlib

    h = hashlib.sha256()
    for image_id in sorted(texts):
        h.update(f"{image_id}\n{texts[image_id]}\0".encode())
    return h.hexdigest()


def box3d_seeds(pipe, seeds: tuple[int, ...] = (1, 2),
                rows: tuple[str, ...] = ("predict-box3d-detected", "predict-box3d-sgbm"),
                subset_frames: int = 50) -> dict:
    """How much of a Table 1 gap one 3D-detector training's seed can make: each row's detector
    retrained (its train-box3d stage, the store's clouds, the profile's recipe) with
    ``training.seed`` = each of ``seeds``, in a scratch folder, its boxes predicted as its
    predict-box3d stage predicts them (the same functions and threads), and AP_bev / AP_3d at 0.7
    (R11 and R40, easy / moderate / hard) on evaluate's frames by the devkit, and AP_3d R11 on the
    first ``subset_frames`` of them too (how much of the spread a smaller val set adds); the store's
    version (the profile's seed) first. Only [training].seed changes, so nothing upstream is
    retrained (as a profile override it would reach every training); the store is left as it was."""
    import dataclasses
    import tempfile

    from kitti import evaluation as kitti_eval
    from kitti.formats import KittiLayout, parse_label_line, read_label
    from networks.box3d import Box3DConfig, Box3DNet
    from networks.training import fixed_threads, latest_checkpoint_in, load_model_weights
    from pipeline.runner import RunOptions
    from readers.outputs import instance_clouds, kitti_root
    from stages.evaluate import _frames
    from stages.predict_box3d import CLOUDS_OF, TRAINED_BY, _detected, frame_boxes, label_text

    pipe.run("evaluate", RunOptions(quiet=True))
    ids = [f["image_id"] for f in _frames(pipe.context("evaluate"))]
    layout = KittiLayout(kitti_root(pipe.artifact("dataset")))
    gt = {i: read_label(layout.label_2(i)) for i in ids}
    predict = pipe.config["predict_box3d"]

    subset = ids[:subset_frames] if 0 < subset_frames < len(ids) else []

    def table(pred: dict) -> dict:
        car = kitti_eval.evaluate(gt, pred, ["Car"])["Car"]["0.7"]
        out = {f"{metric}_{d}": [round(v, 2) for v in car[d][metric]] for d in ("R11", "R40") for metric in ("bev", "3d")}
        if subset:
            first = kitti_eval.evaluate({i: gt[i] for i in subset}, {i: pred[i] for i in subset}, ["Car"])["Car"]["0.7"]
            out["3d_R11_subset"] = [round(v, 2) for v in first["R11"]["3d"]]
        return out

    out: dict = {"frames": len(ids), "subset_frames": len(subset), "seeds": [pipe.config["training"].seed, *seeds],
                 "rows": {}}
    for row in rows:
        clouds, trained = pipe.artifact(CLOUDS_OF[row]), TRAINED_BY[row]
        store_boxes = pipe.artifact(row)
        texts = {i: store_boxes.path("label_2", i).read_text() for i in ids}
        runs = [{"seed": pipe.config["training"].seed, "version": pipe.artifact(trained).version,
                 "labels_sha256": _labels_digest(texts),
                 **table({i: store_boxes.read("label_2", i, kitti_eval.read_predictions) for i in ids})}]
        detections, _ = _detected(clouds, ids)
        for seed in seeds:
            with tempfile.TemporaryDirectory(prefix=f"box3d-seed{seed}-") as tmp:
                ctx = pipe.context(trained, Path(tmp))
                ctx = dataclasses.replace(ctx, extra={**ctx.extra, "training": dataclasses.replace(
                    ctx.extra["training"], seed=seed)})
                t0 = time.perf_counter()
                pipe.stage(trained).run(ctx)
                seconds = time.perf_counter() - t0
                config = Box3DConfig(**json.loads(ctx.output("network").read_text()))
                net = Box3DNet(config)
                load_model_weights(net, latest_checkpoint_in(ctx.output("checkpoints")))
                net.eval()
            pred, texts = {}, {}
            with fixed_threads(predict.threads):
                for i in ids:
                    mine = detections.get(i, {})
                    _, records = frame_boxes(net, i, mine, instance_clouds(clouds, i) if mine else {},
                                             predict.min_points, predict.batch_size, predict.draws)
                    # through the label file's text, as evaluate reads the stage's files
                    texts[i] = label_text(records)
                    pred[i] = [parse_label_line(line, f"{trained}/seed{seed}/{i}.txt", k)
                               for k, line in enumerate(texts[i].splitlines(), start=1)]
            runs.append({"seed": seed, "train_seconds": round(seconds, 1), "labels_sha256": _labels_digest(texts),
                         **table(pred)})
        summary = {}
        for key, suffix in (("3d_R11", ""), ("3d_R11_subset", "_subset")):
            if key in runs[0]:
                moderate = [r[key][1] for r in runs]
                summary[f"ap_3d_R11_moderate_mean{suffix}"] = round(float(np.mean(moderate)), 2)
                summary[f"ap_3d_R11_moderate_spread{suffix}"] = round(float(np.max(moderate) - np.min(moderate)), 2)
        out["rows"][row] = {"runs": runs, **summary}
    return out


#: The occlusion rules of render-pseudo-gt, off and on one at a time (overrides of its section).
OCCLUSION_SETTINGS = {"none": {"occluder_classes": (), "evidence_rule": False},
                      "labelled_objects": {"evidence_rule": False},
                      "labelled_objects_and_evidence": {}}


def occlusion_rules(pipe, variants: tuple[str, ...] = ("pob", "vob")) -> dict:
    """The pseudo-GT on the synthetic world with render-pseudo-gt's occlusion rules off, with the
    labelled non-car objects only, and with the source's evidence too (the profile's settings
    otherwise), for each variant: its quality table against the exact GT, for the cars non-car
    objects hide in part (mask precision, mask EPE, object EPE) and pooled (full-frame and instance
    object EPE, mask IoU), with the pixels each rule took. Each setting is a version of its own in
    the store, so a rerun only reads them."""
    import dataclasses

    from pipeline.config import Config
    from pipeline.runner import Pipeline, RunOptions
    from stages import STAGES

    out: dict = {"settings": {k: {a: list(b) if isinstance(b, tuple) else b for a, b in v.items()}
                              for k, v in OCCLUSION_SETTINGS.items()}}
    for variant in variants:
        for name, change in OCCLUSION_SETTINGS.items():
            sections = dict(pipe.config.sections)
            sections["pseudo_gt"] = dataclasses.replace(sections["pseudo_gt"], variant=variant)
            sections["render_pseudo_gt"] = dataclasses.replace(sections["render_pseudo_gt"], **change)
            run = Pipeline(STAGES, Config(pipe.config.profile, sections), pipe.store)
            run.run("render-pseudo-gt", RunOptions(quiet=True))
            art = run.artifact("render-pseudo-gt")
            quality = art.summary.get("quality_vs_exact_gt")
            if quality is None:
                raise ValueError("occlusion-rules needs the synthetic world's exact GT (dataset.root empty)")
            rows = art.rows("instances")
            out[f"{variant}/{name}"] = {
                "render_pseudo_gt_version": art.version,
                "occluded_by_objects": quality["occluded_by_objects"], "all_cars": quality["all_cars"],
                "full_frame_object_epe": quality["full_frame"]["object_epe"],
                "instance_object_epe": quality["instance"]["object_epe"],
                "mask_iou": quality["mask_iou"]["mean_iou"],
                "pixels_hidden_by_objects": int(sum(r["pixels_hidden_by_objects"] for r in rows)),
                "pixels_removed_by_evidence": int(sum(r.get("pixels_removed_by_evidence", 0) for r in rows)),
            }
    return out


BENCHMARKS: dict[str, Callable] = {"training-contention": training_contention, "infer-runtime": infer_runtime, "smrcnn-speed": smrcnn_speed, "idisp-runtime": idisp_runtime,
                                   "idisp-step": idisp_step, "synth-sgbm": synth_sgbm, "synth-speed": synth_speed,
                                   "synth-speed-vs": synth_speed_vs, "tsdf": tsdf,
                                   "field-sampling": field_sampling, "shape-solver": shape_solver,
                                   "real-pseudo-gt": real_pseudo_gt, "pseudo-gt-throughput": pseudo_gt_throughput,
                                   "kitti-eval": kitti_eval, "occlusion-rules": occlusion_rules,
                                   "box3d-seeds": box3d_seeds}
