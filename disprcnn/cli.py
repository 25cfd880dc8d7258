"""The ``disprcnn`` console script: one subcommand per stage plus artifact tools."""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

import click
import numpy as np

from fileio.atomic import atomic_write_text
from kitti.formats import KittiFormatError
from networks.configs import CheckpointError
from pipeline.catalog import ArtifactError
from pipeline.config import ConfigError, load_config
from pipeline.machine import machine
from pipeline.runner import OptionError, Pipeline, RunOptions, parse_shard, run_standalone
from pipeline.store import LockedError, Store


def default_artifacts() -> Path:
    return Path(os.environ.get("DISPRCNN_ARTIFACTS", "artifacts")).resolve()


def make_pipeline(profile: str, overrides: tuple[str, ...], artifacts: Path) -> Pipeline:
    from stages import SCHEMA, STAGES

    config = load_config(profile, overrides, SCHEMA)
    return Pipeline(STAGES, config, Store(artifacts))


USER_ERRORS = (ConfigError, KittiFormatError, LockedError, FileNotFoundError, KeyError, OptionError, ArtifactError,
               CheckpointError)


def declared_outputs() -> dict:
    """Every stage's declared outputs, for read handles on a store opened without a profile."""
    from stages import STAGES

    return {st.name: tuple(st.outputs) for st in STAGES}


def _fail(err: BaseException) -> None:
    """Print one clear line and exit 2. Errors that are not about the user's input also say where
    in the code they arose, so a bug report can point at it (set DISPRCNN_TRACEBACK=1 for all)."""
    if os.environ.get("DISPRCNN_TRACEBACK"):
        raise err
    message = err.args[0] if isinstance(err, KeyError) and err.args else str(err)
    if not isinstance(err, USER_ERRORS):
        tb = err.__traceback__
        while tb is not None and tb.tb_next is not None:
            tb = tb.tb_next
        if tb is not None:
            where = f"{Path(tb.tb_frame.f_code.co_filename).name}:{tb.tb_lineno} in {tb.tb_frame.f_code.co_name}"
            message = f"{type(err).__name__}: {message} (raised at {where})"
    click.echo(f"error: {message}", err=True)
    sys.exit(2)


def profile_options(fn: Any) -> Any:
    fn = click.option("--artifacts", type=click.Path(path_type=Path), default=None,
                      help="Artifact store root (default ./artifacts or $DISPRCNN_ARTIFACTS).")(fn)
    fn = click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE",
                      help="Override one profile value; repeatable.")(fn)
    fn = click.option("--profile", default="demo", show_default=True,
                      help="Profile name in configs/ or a path to a TOML file.")(fn)
    return fn


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main() -> None:
    """Disp R-CNN as a staged, reproducible pipeline. Stages read and write versioned artifacts."""


def run_stage_command(name: str, profile: str, overrides: tuple[str, ...], artifacts: Path | None,
                      workers: int, shard: str | None, merge: bool, no_upstream: bool) -> None:
    try:
        pipe = make_pipeline(profile, overrides, (artifacts or default_artifacts()).resolve())
        options = RunOptions(workers=workers, shard=parse_shard(shard) if shard else None, merge=merge)
        results = pipe.run(name, options, upstream=not no_upstream)
    except (*USER_ERRORS, ValueError, RuntimeError, OSError) as err:
        _fail(err)
        return
    # A shard that finished its own chunks succeeded, even while other shards are still running.
    for result in results:
        click.echo(result.message)


def run_options(fn: Any) -> Any:
    """The execution options every stage command takes (they never change a stage's output)."""
    fn = click.option("--no-upstream", is_flag=True, help="Fail instead of running missing upstream stages.")(fn)
    fn = click.option("--merge", is_flag=True, help="Publish the union of finished shards.")(fn)
    fn = click.option("--shard", default=None, metavar="I/N", help="Run only shard I of N (per-item stages).")(fn)
    fn = click.option("--workers", type=int, default=1, show_default=True,
                      help="Process pool size (per-item stages).")(fn)
    return fn


def _stage_command(name: str, help_text: str) -> None:
    @main.command(name, help=help_text)
    @profile_options
    @run_options
    def command(profile: str, overrides: tuple[str, ...], artifacts: Path | None, workers: int,
                shard: str | None, merge: bool, no_upstream: bool) -> None:
        run_stage_command(name, profile, overrides, artifacts, workers, shard, merge, no_upstream)


def synth_data_command() -> click.Command:
    """``disprcnn synth-data``: a stage run, or ``--out DIR`` to write a dataset anywhere."""
    from stages.synth_data import STAGE as SYNTH

    @click.command("synth-data", help=SYNTH.description + " With --out, writes to DIR outside the store.")
    @profile_options
    @run_options
    @click.option("--out", type=click.Path(path_type=Path), default=None, help="Write the dataset here.")
    @click.option("--n-frames", type=int, default=None, help="Frames in all (2/3 train, 1/3 val).")
    @click.option("--seed", type=int, default=None)
    def command(profile, overrides, artifacts, workers, shard, merge, no_upstream, out, n_frames, seed):
        overrides = tuple(overrides)
        if n_frames is not None and n_frames < 1:
            raise click.BadParameter("must be at least 1", param_hint="--n-frames")
        if n_frames is not None:
            n_train = max(1, round(n_frames * 2 / 3)) if n_frames > 1 else n_frames
            overrides += (f"synth_data.n_train={n_train}", f"synth_data.n_val={n_frames - n_train}")
        if seed is not None:
            overrides += (f"synth_data.seed={seed}",)
        if out is None:
            run_stage_command("synth-data", profile, overrides, artifacts, workers, shard, merge, no_upstream)
            return
        if shard or merge:
            raise click.UsageError("--shard and --merge apply to stage runs in the artifact store, not to --out")
        try:
            pipe = make_pipeline(profile, overrides, artifacts or Path("artifacts"))
        except ConfigError as err:
            raise click.UsageError(str(err)) from None
        try:
            summary = run_standalone(pipe, "synth-data", out.resolve(), workers)
        except (RuntimeError, OptionError) as err:
            raise click.UsageError(str(err)) from None
        click.echo(f"synth-data: wrote {summary['frames']} frames to {out} "
                   f"({summary['cars']} cars, median {summary['median_seconds_per_frame']} s/frame)", err=False)
        sys.stdout.flush()

    return command


def register_stage_commands() -> None:
    from stages import STAGES

    special = {"synth-data": synth_data_command()}
    for st in STAGES:
        if st.name in special:
            main.add_command(special[st.name], st.name)
        else:
            _stage_command(st.name, st.description or f"Run the {st.name} stage.")


@main.command("run")
@profile_options
@click.argument("stage")
@run_options
def run_cmd(profile: str, overrides: tuple[str, ...], artifacts: Path | None, stage: str, workers: int,
            shard: str | None, merge: bool, no_upstream: bool) -> None:
    """Run STAGE and whatever upstream of it is missing."""
    run_stage_command(stage, profile, overrides, artifacts, workers, shard, merge, no_upstream)


@main.command("upstream")
@profile_options
@click.argument("stage")
@click.option("--workers", type=int, default=1, show_default=True, help="Process pool size (per-item stages).")
def upstream_cmd(profile: str, overrides: tuple[str, ...], artifacts: Path | None, stage: str, workers: int) -> None:
    """Run whatever STAGE needs that is missing, but not STAGE: the step before a fan-out of
    `--shard I/N` tasks (shards never build upstream stages, or they would race for them)."""
    try:
        pipe = make_pipeline(profile, overrides, (artifacts or default_artifacts()).resolve())
        needed = pipe.ancestors(stage)[:-1]
        results = []
        for name in needed:
            results += pipe.run(name, RunOptions(workers=workers), upstream=False)
            if results[-1].status not in ("up to date", "published"):
                break
    except (*USER_ERRORS, ValueError, RuntimeError, OSError) as err:
        _fail(err)
        return
    for result in results:
        click.echo(result.message)
    if not needed:
        click.echo(f"{stage}: nothing upstream")
    if results and results[-1].status not in ("up to date", "published"):
        sys.exit(1)


@main.command("dag")
@profile_options
def dag_cmd(profile: str, overrides: tuple[str, ...], artifacts: Path | None) -> None:
    """Print the stages in run order with their upstream stages and current version ids."""
    try:
        pipe = make_pipeline(profile, overrides, artifacts or default_artifacts())
        rows = [(name, pipe.resolve(name)) for name in pipe.order]
    except USER_ERRORS as err:
        _fail(err)
        return
    width = max(len(name) for name, _ in rows)
    for name, res in rows:
        done = "complete" if pipe.store.is_complete(name, res.version) else "missing"
        ups = ", ".join(res.inputs) or "-"
        click.echo(f"{name:<{width}} {res.version}  {done:<8}  <- {ups}")


@main.command("artifacts")
@click.option("--artifacts", type=click.Path(path_type=Path), default=None)
def artifacts_cmd(artifacts: Path | None) -> None:
    """List stages, versions, status and headline metrics."""
    from disprcnn.inspect import list_artifacts

    click.echo(list_artifacts(Store(artifacts or default_artifacts())))


@main.command("inspect")
@click.argument("ref", metavar="STAGE[@VERSION]")
@click.option("--artifacts", type=click.Path(path_type=Path), default=None)
@click.option("--png", "png", type=click.Path(path_type=Path), default=None, help="Write a PNG preview here.")
@click.option("--item", default=None, help="Which item (e.g. image id) the preview shows.")
@click.option("--instance", default=None, help="Which instance the preview shows, where the stage has them.")
def inspect_cmd(ref: str, artifacts: Path | None, png: Path | None, item: str | None, instance: str | None) -> None:
    """Show a version's manifest, each table's schema, row count and numeric summaries."""
    from disprcnn.inspect import inspect_version, write_preview

    store = Store(artifacts or default_artifacts())
    try:
        stage, version = store.resolve(ref)
        artifact = store.artifact(stage, version, declared_outputs())
        click.echo(inspect_version(artifact))
        if png is not None:
            out = write_preview(artifact, png, item=item, instance=instance)
            click.echo(f"preview written to {out}")
    except (*USER_ERRORS, ValueError, OSError) as err:
        _fail(err)


@main.command("report")
@profile_options
@click.option("--out", type=click.Path(path_type=Path), default=Path("docs") / "results.md", show_default=True,
              help="Markdown file to write.")
def report_cmd(profile: str, overrides: tuple[str, ...], artifacts: Path | None, out: Path) -> None:
    """Write the profile's measured results (every stage's summary, the evaluation, benchmarks) from the manifests."""
    from disprcnn.report import write_report

    try:
        pipe = make_pipeline(profile, overrides, artifacts or default_artifacts())
        click.echo(f"report written to {write_report(pipe, out, tuple(overrides))}")
    except (*USER_ERRORS, ValueError, OSError) as err:
        _fail(err)


@main.command("compare-stores")
@click.argument("store_a", type=click.Path(path_type=Path, exists=True, file_okay=False))
@click.argument("store_b", type=click.Path(path_type=Path, exists=True, file_okay=False))
def compare_stores_cmd(store_a: Path, store_b: Path) -> None:
    """Compare two stores stage by stage (latest versions, every file's sha256; timing columns aside).
    Exit 1 if a stage differs: the check that a refactor left every output as it was."""
    from disprcnn.compare import compare_stores, format_comparison

    results = compare_stores(Store(store_a.resolve()), Store(store_b.resolve()))
    click.echo(format_comparison(results) or "no stage in both stores")
    if not results or not all(r.equal for r in results):
        sys.exit(1)


@main.command("verify")
@click.argument("refs", metavar="STAGE[@VERSION]...", nargs=-1, required=True)
@click.option("--artifacts", type=click.Path(path_type=Path), default=None)
def verify_cmd(refs: tuple[str, ...], artifacts: Path | None) -> None:
    """Re-hash published versions and name every file that differs from its manifest (exit 1 if any)."""
    store = Store(artifacts or default_artifacts())
    damaged = 0
    try:
        for ref in refs:
            stage, version = store.resolve(ref)
            artifact = store.artifact(stage, version, declared_outputs())
            problems = artifact.verify()
            n_files = len(artifact.manifest["files"]["entries"])
            if problems:
                damaged += 1
                click.echo(f"{artifact.ref}: {len(problems)} of {n_files} files differ from the manifest")
                for line in problems:
                    click.echo(f"  {line}")
            else:
                click.echo(f"{artifact.ref}: intact ({n_files} files)")
    except (*USER_ERRORS, ValueError, OSError) as err:
        _fail(err)
    if damaged:
        sys.exit(1)


@main.command("diff")
@click.argument("ref_a", metavar="STAGE@A")
@click.argument("ref_b", metavar="STAGE@B")
@click.option("--artifacts", type=click.Path(path_type=Path), default=None)
def diff_cmd(ref_a: str, ref_b: str, artifacts: Path | None) -> None:
    """Show the params, inputs and summary-metric differences of two versions."""
    from disprcnn.inspect import diff_versions

    store = Store(artifacts or default_artifacts())
    try:
        click.echo(diff_versions(store, store.resolve(ref_a), store.resolve(ref_b)))
    except FileNotFoundError as err:
        _fail(err)


def bench_file_name(name: str, profile: str, overrides: tuple[str, ...] = ()) -> str:
    """``NAME-PROFILE.json``, with the ``--set`` overrides appended when there are any, so that a
    run with other settings does not overwrite the profile's own result."""
    import re

    tail = "".join("-" + re.sub(r"[^A-Za-z0-9._=-]+", "_", o) for o in overrides)
    return f"{name}-{profile}{tail}.json"


@main.command("bench")
@click.argument("name")
@profile_options
@click.option("--out", type=click.Path(path_type=Path), default=None, help="JSON result path.")
@click.option("--root", "kitti", type=click.Path(path_type=Path), default=None,
              help="A KITTI object root, for the benchmarks that read real frames (real-pseudo-gt).")
@click.option("--ref", default=None, help="A git revision to compare this checkout with (synth-speed-vs).")
def bench_cmd(name: str, profile: str, overrides: tuple[str, ...], artifacts: Path | None, out: Path | None,
              kitti: Path | None, ref: str | None) -> None:
    """Run a benchmark (see disprcnn/bench.py) and write its result as an artifact."""
    import inspect

    from disprcnn.bench import BENCHMARKS

    if name not in BENCHMARKS:
        _fail(KeyError(f"unknown benchmark {name!r}; known: {', '.join(BENCHMARKS)}"))
    bench = BENCHMARKS[name]
    takes_root = "root" in inspect.signature(bench).parameters
    if kitti is not None and not takes_root:
        _fail(OptionError(f"benchmark {name!r} reads no KITTI root; --root is for: "
                               + ", ".join(n for n, f in BENCHMARKS.items() if "root" in inspect.signature(f).parameters)))
    if kitti is not None and not kitti.is_dir():
        _fail(FileNotFoundError(f"--root {kitti}: no such directory"))
    if ref is not None and "ref" not in inspect.signature(bench).parameters:
        _fail(OptionError(f"benchmark {name!r} compares with no git revision; --ref is for: "
                          + ", ".join(n for n, f in BENCHMARKS.items() if "ref" in inspect.signature(f).parameters)))
    root = (artifacts or default_artifacts()).resolve()
    kwargs = {**({"root": kitti.resolve()} if kitti is not None else {}), **({"ref": ref} if ref is not None else {})}
    try:
        pipe = make_pipeline(profile, overrides, root)
        result = bench(pipe, **kwargs)
    except (*USER_ERRORS, ValueError, RuntimeError) as err:
        _fail(err)
        return
    tail = (*overrides, *((f"root={kitti.resolve()}",) if kitti is not None else ()),
            *((f"ref={ref}",) if ref is not None else ()))
    out = out or root / "bench" / bench_file_name(name, profile, tail)
    if overrides:
        result = {**result, "overrides": list(overrides)}
    result = {**result, "machine": machine()}
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(result, indent=2) + "\n")
    click.echo(json.dumps(result, indent=2))
    click.echo(f"written to {out}")


@main.command("infer")
@profile_options
@click.option("--left", type=click.Path(path_type=Path), default=None, help="Left image (KITTI image_2) of one pair.")
@click.option("--right", type=click.Path(path_type=Path), default=None, help="Right image (image_3) of that pair.")
@click.option("--calib", type=click.Path(path_type=Path), default=None, help="Its KITTI calib file.")
@click.option("--root", type=click.Path(path_type=Path), default=None,
              help="Or a KITTI object root: every frame of ROOT/<split>/image_2 (with image_3 and calib).")
@click.option("--split", "split_dir", default="training", show_default=True, help="The folder below --root.")
@click.option("--out", type=click.Path(path_type=Path), required=True,
              help="Folder for <id>.txt (KITTI results) and infer.json (versions, statuses, seconds).")
@click.option("--threads", type=int, default=None, help="torch threads (default: the profile's, as the DAG).")
def infer_cmd(profile: str, overrides: tuple[str, ...], artifacts: Path | None, left: Path | None,
              right: Path | None, calib: Path | None, root: Path | None, split_dir: str, out: Path,
              threads: int | None) -> None:
    """Stereo pair(s) + calibration -> KITTI 3D car detections, with the profile's trained stereo
    Mask R-CNN, iDispNet and 3D detector from the store (reads no label, LiDAR or GT)."""
    from disprcnn.infer import InferenceError, infer_frame, load_models, read_pair
    from fileio.atomic import atomic_write_text
    from kitti.formats import KittiLayout
    from pipeline.store import atomic_write_json

    one = (left, right, calib)
    if root is None and not all(one) or root is not None and any(one):
        raise click.UsageError("give --left, --right and --calib for one pair, or --root for a KITTI folder")
    if threads is not None and threads < 1:
        raise click.BadParameter("must be at least 1", param_hint="--threads")
    try:
        models = load_models(make_pipeline(profile, overrides, artifacts or default_artifacts()), threads)
    except (*USER_ERRORS, InferenceError) as err:
        _fail(err)
        return
    if root is not None:
        layout = KittiLayout(root, split_dir)
        ids = layout.ids()
        if not ids:
            _fail(FileNotFoundError(f"{layout.folder('image_2')}: no <id>.png frame"))
            return
        pairs = [(i, layout.image_2(i), layout.image_3(i), layout.calib(i)) for i in ids]
    else:
        pairs = [(Path(left).stem, left, right, calib)]
    out.mkdir(parents=True, exist_ok=True)
    frames = {}
    for image_id, lp, rp, cp in pairs:
        try:
            pair = read_pair(lp, rp, cp)
        except InferenceError as err:
            frames[image_id] = {"status": "unreadable", "reason": str(err)}
            click.echo(f"{image_id}: {err}", err=True)
            atomic_write_text(out / f"{image_id}.txt", "")
            continue
        rows, text = infer_frame(models, image_id, *pair)
        atomic_write_text(out / f"{image_id}.txt", text)
        frames[image_id] = {"status": "ok", "detections": len(rows), "boxes": sum(r["status"] == "ok" for r in rows),
                            **{f"{k}_seconds": round(v[-1], 4) for k, v in models.timings.items()}}
    done = [f for f in frames.values() if f["status"] == "ok"]
    summary = {"versions": models.versions, "threads": models.threads, "frames": frames,
               "seconds_per_frame": {k: round(float(np.mean(v)), 4) for k, v in models.timings.items() if v}}
    atomic_write_json(out / "infer.json", summary)
    click.echo(f"infer: {len(done)} of {len(frames)} frames, {sum(f['boxes'] for f in done)} boxes -> {out} "
               f"({summary['seconds_per_frame'].get('total', 0.0):.2f} s per frame)")
    if not done:
        sys.exit(1)


@main.command("evaluate-kitti")
@click.option("--gt", "gt_dir", type=click.Path(path_type=Path), required=True, help="KITTI label_2 folder.")
@click.option("--pred", "pred_dir", type=click.Path(path_type=Path), required=True,
              help="Folder of <id>.txt detections (16 fields, score last).")
@click.option("--split", type=click.Path(path_type=Path), default=None,
              help="ImageSets file of the frames to evaluate (default: every GT file).")
@click.option("--classes", default="Car,Pedestrian,Cyclist", show_default=True, help="Comma-separated classes.")
@click.option("--out", type=click.Path(path_type=Path), default=None, help="Write the APs as JSON here.")
@click.option("--plots", type=click.Path(path_type=Path), default=None, help="Write precision-recall PNGs here.")
def evaluate_kitti_cmd(gt_dir: Path, pred_dir: Path, split: Path | None, classes: str, out: Path | None,
                       plots: Path | None) -> None:
    """Official KITTI object evaluation (2D, BEV, 3D, AOS; R11 and R40 APs) of any two label folders."""
    from kitti import evaluation as kitti_eval

    known = {c.lower(): c for c in kitti_eval.CLASSES}  # case-insensitive, as the devkit compares
    names = [known.get(c.strip().lower(), c.strip()) for c in classes.split(",") if c.strip()]
    bad = [c for c in names if c not in kitti_eval.CLASSES]
    if bad or not names:
        raise click.BadParameter(f"unknown class {bad[0] if bad else classes!r}; choose from "
                                 f"{', '.join(kitti_eval.CLASSES)}", param_hint="--classes")
    try:
        gt, pred, warnings = kitti_eval.load_folders(gt_dir, pred_dir, split)
        for line in warnings:
            click.echo(f"warning: {line}", err=True)
        result = kitti_eval.evaluate_with_curves(gt, pred, names)
        click.echo(f"{result.n_frames} frames; AOS {'computed' if result.compute_aos else 'not computed (alpha -10)'}")
        click.echo(kitti_eval.format_table(result.ap))
        if out is not None:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(result.ap, indent=2) + "\n")
            click.echo(f"written to {out}")
        if plots is not None:
            kitti_eval.write_plots(result, plots)
            click.echo(f"plots written to {plots}")
    except (*USER_ERRORS, ValueError, OSError) as err:
        _fail(err)


register_stage_commands()
