"""The console script: stage commands, config errors, artifacts / inspect / diff, and the Makefile."""
from __future__ import annotations

import inspect
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner
from testutil import REPO

from disprcnn.cli import main


def invoke(*args: str):
    return CliRunner().invoke(main, list(args))


def test_help_lists_every_stage_and_tool() -> None:
    from stages import STAGES

    out = invoke("--help").output
    for name in [st.name for st in STAGES] + ["artifacts", "inspect", "diff", "dag", "run"]:
        assert name in out


def test_unknown_key_and_wrong_type_are_clear_errors(tmp_path: Path) -> None:
    res = invoke("dataset", "--profile", "tiny", "--artifacts", str(tmp_path), "--set", "dataset.rot=1")
    assert res.exit_code == 2
    assert "unknown key dataset.rot; valid keys of [dataset]: root" in res.output
    res = invoke("synth-data", "--profile", "tiny", "--artifacts", str(tmp_path), "--set", "synth_data.n_train=abc")
    assert res.exit_code == 2 and "synth_data.n_train: expected an integer, got 'abc'" in res.output


def test_artifacts_inspect_diff_on_a_real_root(kitti_fixtures: Path, tmp_path: Path) -> None:
    root = tmp_path / "kitti"
    shutil.copytree(kitti_fixtures, root)
    for p in root.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    art = str(tmp_path / "artifacts")
    base = ("dataset", "--profile", "tiny", "--artifacts", art, "--set", f"dataset.root={root}")
    first = invoke(*base)
    assert first.exit_code == 0, first.output
    assert re.search(r"dataset@[0-9a-f]{12}: published in [0-9.]+ s; 6 ok", first.output)
    again = invoke(*base)
    assert again.exit_code == 0 and "up to date" in again.output
    # chunk sizes schedule the work but do not change it: same version, nothing rerun
    rechunked = invoke(*base, "--set", "chunk_size.dataset=2")
    assert rechunked.exit_code == 0 and "up to date" in rechunked.output
    label = root / "training" / "label_2" / "000001.txt"
    label.write_text(label.read_text().replace("Car", "Van", 1))  # the external input changed
    second = invoke(*base)
    assert second.exit_code == 0, second.output
    v1 = re.search(r"dataset@([0-9a-f]{12})", first.output).group(1)
    v2 = re.search(r"dataset@([0-9a-f]{12})", second.output).group(1)
    assert v1 != v2
    listing = invoke("artifacts", "--artifacts", art).output
    assert v1 in listing and f"* {v2}" in listing  # latest is marked
    shown = invoke("inspect", f"dataset@{v1}", "--artifacts", art).output
    assert "table frames.parquet: 6 rows" in shown and "n_lidar_points" in shown and "chunk size: 4" in shown
    diff = invoke("diff", f"dataset@{v1}", f"dataset@{v2[:6]}", "--artifacts", art).output
    assert "fingerprint" in diff and "cars: 11 -> 10   (delta -1)" in diff
    bad = invoke("inspect", "dataset@zzzz", "--artifacts", art)
    assert bad.exit_code == 2 and "no version 'zzzz'" in bad.output


def test_dag_lists_stages_with_versions(tmp_path: Path) -> None:
    out = invoke("dag", "--profile", "tiny", "--artifacts", str(tmp_path)).output
    assert re.search(r"synth-data\s+[0-9a-f]{12}\s+missing", out)
    assert re.search(r"dataset\s+[0-9a-f]{12}\s+missing\s+<- synth-data", out)


def test_makefile_has_a_target_per_stage_calling_that_stage() -> None:
    from stages import STAGES

    text = (REPO / "Makefile").read_text()
    for st in STAGES:
        recipe = re.search(rf"^{re.escape(st.name)}:.*\n\t(.*)$", text, re.M)
        assert recipe, f"no Make target for stage {st.name}"
        assert f"$(DISPRCNN) {st.name} $(STAGE_ARGS)" in recipe.group(1)
    # `make all` (the README's first command) runs every sink of the DAG, hence all of it.
    from pipeline.config import load_config
    from stages import SCHEMA

    def sinks(overrides: list[str]) -> set[str]:
        config = load_config("demo", overrides, SCHEMA)
        return {st.name for st in STAGES} - {u for st in STAGES for u in st.upstream_for(config)}

    all_line = re.search(r"^all:(.*)$", text, re.M)
    assert all_line and set(all_line.group(1).split()) == sinks(["evaluate.vob_row=true"])
    # Without the optional vob row its family hangs off the DAG: `make vob-row` builds it.
    assert sinks([]) - sinks(["evaluate.vob_row=true"]) == {"predict-box3d-vob"}
    vob_row = re.search(r"^vob-row:.*\n\t(.*)$", text, re.M)
    assert vob_row and "$(DISPRCNN) evaluate $(STAGE_ARGS) --set 'evaluate.vob_row=true'" in vob_row.group(1)
    assert "pip install --quiet torch==2.14.1 torchvision==0.29.1" in text


@pytest.mark.skipif(shutil.which("make") is None, reason="make not installed")
def test_make_passes_profile_and_set_through() -> None:
    out = subprocess.run(["make", "-n", "synth-data", "PROFILE=tiny", "SET=synth_data.seed=7 dataset.root=/x"],
                         cwd=REPO, capture_output=True, text=True).stdout
    assert "synth-data --profile tiny --set 'synth_data.seed=7' --set 'dataset.root=/x' --workers 2" in out


def test_bad_command_line_values_are_clear_errors(tmp_path: Path) -> None:
    res = invoke("synth-data", "--out", str(tmp_path / "o"), "--n-frames", "0")
    assert res.exit_code == 2 and "--n-frames" in res.output and "at least 1" in res.output
    res = invoke("synth-data", "--out", str(tmp_path / "o"), "--set", "synth_data.max_cars=-1")
    assert res.exit_code == 2 and "need 0 < min_cars <= max_cars" in res.output
    res = invoke("synth-data", "--profile", "tiny", "--artifacts", str(tmp_path), "--shard", "2/2")
    assert res.exit_code == 2 and "--shard '2/2': shard I of N needs 0 <= I < N" in res.output
    res = invoke("dataset", "--profile", "nope", "--artifacts", str(tmp_path))
    assert res.exit_code == 2 and "nope.toml does not exist" in res.output
    assert not (tmp_path / "o").exists()


def test_unknown_stage_and_bad_preview_path_are_clear_errors(tmp_path: Path) -> None:
    res = invoke("run", "nosuch", "--profile", "tiny", "--artifacts", str(tmp_path))
    assert res.exit_code == 2 and "unknown stage 'nosuch'; stages: synth-data, dataset" in res.output
    assert "Traceback" not in res.output


def test_shards_never_build_upstream_stages(tmp_path: Path) -> None:
    res = invoke("dataset", "--profile", "tiny", "--artifacts", str(tmp_path), "--shard", "0/2")
    assert res.exit_code == 2
    assert "upstream synth-data@" in res.output and "run `disprcnn synth-data`" in res.output
    assert not (tmp_path / "synth-data").exists()


def test_out_dir_is_never_mixed(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "something.txt").write_text("mine")
    res = invoke("synth-data", "--profile", "tiny", "--out", str(out), "--n-frames", "1")
    assert res.exit_code == 2 and "is not empty" in res.output
    # An interrupted run with other parameters is refused rather than resumed with the new ones.
    stale = tmp_path / "stale"
    (stale / "_chunks").mkdir(parents=True)
    (stale / "_chunks" / "VERSION").write_text("0123456789ab\n")
    (stale / "_chunks" / "00000.json").write_text("{}")
    res = invoke("synth-data", "--profile", "tiny", "--out", str(stale), "--n-frames", "1")
    assert res.exit_code == 2 and "interrupted run with other parameters (synth-data@0123456789ab)" in res.output
    res = invoke("synth-data", "--profile", "tiny", "--out", str(out), "--shard", "0/2")
    assert res.exit_code == 2 and "not to --out" in res.output


def test_bench_results_with_overrides_get_their_own_file(tmp_path: Path) -> None:
    import json

    from disprcnn.cli import bench_file_name
    from pipeline.machine import machine

    assert bench_file_name("shape-solver", "demo") == "shape-solver-demo.json"
    assert (bench_file_name("real-pseudo-gt", "paper", ("fit_shapes.box_normalise=true", "cad.dir=/a b"))
            == "real-pseudo-gt-paper-fit_shapes.box_normalise=true-cad.dir=_a_b.json")
    runner = CliRunner()
    for args in ((), ("--set", "shape_basis.voxel_size=0.1")):
        result = runner.invoke(main, ["bench", "field-sampling", "--profile", "tiny", "--artifacts", str(tmp_path), *args])
        assert result.exit_code == 0, result.output
    plain = json.loads((tmp_path / "bench" / "field-sampling-tiny.json").read_text())
    other = json.loads((tmp_path / "bench" / "field-sampling-tiny-shape_basis.voxel_size=0.1.json").read_text())
    assert "overrides" not in plain and other["overrides"] == ["shape_basis.voxel_size=0.1"]
    assert plain["machine"] == other["machine"] == machine()


def test_bad_run_options_read_as_user_errors(tmp_path: Path) -> None:
    for args, message in ((("--workers", "0"), "error: --workers 0: give a number of processes >= 1"),
                          (("--workers", "-3"), "error: --workers -3: give a number of processes >= 1"),
                          (("--shard", "3/2"), "error: --shard '3/2': shard I of N needs 0 <= I < N")):
        res = invoke("dataset", "--profile", "tiny", "--artifacts", str(tmp_path), *args)
        assert res.exit_code == 2 and message in res.output, res.output
        assert "raised at" not in res.output  # not worded as an internal error


def test_verify_names_each_damaged_file(tiny_run, tmp_path: Path) -> None:
    store = tmp_path / "artifacts"
    shutil.copytree(tiny_run.store.root, store, symlinks=True)
    version = tiny_run.resolve("dataset").version
    ok = invoke("verify", "dataset", "synth-data", "--artifacts", str(store))
    assert ok.exit_code == 0 and f"dataset@{version}: intact (3 files)" in ok.output, ok.output
    frames = store / "dataset" / version / "frames.parquet"
    data = bytearray(frames.read_bytes())
    data[100] ^= 0x20
    frames.write_bytes(bytes(data))
    bad = invoke("verify", f"dataset@{version[:6]}", "--artifacts", str(store))
    assert bad.exit_code == 1
    assert f"dataset@{version}: 1 of 3 files differ from the manifest" in bad.output
    assert f"{frames}: content differs from the manifest's sha256" in bad.output
    # A downstream stage refuses the damaged input, naming the file.
    res = invoke("init-disparity", "--profile", "tiny", "--artifacts", str(store))
    assert res.exit_code == 2 and "is damaged, refusing to run on it" in res.output and str(frames) in res.output


def test_a_truncated_synthetic_image_is_refused_downstream(tiny_run, tmp_path: Path) -> None:
    """A damaged file of an upstream version never reaches a new version with the same id: the next
    stage to run re-hashes its inputs (all the way up) and stops, naming the file."""
    store = tmp_path / "artifacts"
    shutil.copytree(tiny_run.store.root, store, symlinks=True)
    png = store / "synth-data" / tiny_run.resolve("synth-data").version / "training" / "image_2" / "000001.png"
    png.write_bytes(png.read_bytes()[:1000])
    res = invoke("init-disparity", "--profile", "tiny", "--artifacts", str(store))
    assert res.exit_code == 2, res.output
    assert f"its input synth-data@{tiny_run.resolve('synth-data').version} is damaged" in res.output
    assert f"{png}: 1000 bytes, the manifest recorded" in res.output
    assert not list((store / "init-disparity").glob("[0-9a-f]*"))  # nothing published


def test_compare_stores_sees_through_timings_but_not_content(tiny_run, tmp_path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    a, b = tmp_path / "a", tmp_path / "b"
    for dst in (a, b):
        shutil.copytree(tiny_run.store.root, dst, symlinks=True)
    same = invoke("compare-stores", str(a), str(b))
    assert same.exit_code == 0, same.output
    assert "synth-data (" in same.output and "same," in same.output and "DIFFERENT" not in same.output
    # Another run's timings: still the same outputs.
    version = tiny_run.resolve("synth-data").version
    frames = b / "synth-data" / version / "frames.parquet"
    table = pq.read_table(frames)
    timed = table.append_column("seconds", pa.array([1.0] * table.num_rows))
    pq.write_table(timed, frames)
    pq.write_table(table.append_column("seconds", pa.array([2.0] * table.num_rows)), a / "synth-data" / version / "frames.parquet")
    res = invoke("compare-stores", str(a), str(b))
    assert res.exit_code == 0 and "frames.parquet: equal without seconds" in res.output, res.output
    # A changed label is a difference.
    label = b / "synth-data" / version / "training" / "label_2" / "000000.txt"
    label.write_text(label.read_text().replace("Car", "Van", 1))
    res = invoke("compare-stores", str(a), str(b))
    assert res.exit_code == 1 and "training/label_2/000000.txt: differs" in res.output and "DIFFERENT" in res.output


def test_bench_root_reaches_the_benchmarks_that_read_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``bench --root DIR``: the benchmark gets DIR (not the profile's dataset.root), its result
    file is named after it; a benchmark that reads no root, or a missing DIR, is a clear error."""
    from disprcnn import bench

    seen: list[Path] = []

    def reads_root(pipe, root: Path | None = None) -> dict:
        seen.append(root)
        return {"root": str(root), "profile_root": pipe.config["dataset"].root}

    monkeypatch.setitem(bench.BENCHMARKS, "fake-real", reads_root)
    monkeypatch.setitem(bench.BENCHMARKS, "fake-plain", lambda pipe: {"ok": True})
    user_root = tmp_path / "my kitti"
    user_root.mkdir()
    res = invoke("bench", "fake-real", "--profile", "tiny", "--artifacts", str(tmp_path / "a"), "--root", str(user_root))
    assert res.exit_code == 0, res.output
    assert seen == [user_root.resolve()]
    written = list((tmp_path / "a" / "bench").glob("fake-real-tiny-root=*.json"))
    assert len(written) == 1 and str(user_root.resolve()) in written[0].read_text()
    res = invoke("bench", "fake-plain", "--profile", "tiny", "--artifacts", str(tmp_path / "a"), "--root", str(user_root))
    assert res.exit_code == 2 and "reads no KITTI root" in res.output and "fake-real" in res.output
    res = invoke("bench", "fake-real", "--profile", "tiny", "--artifacts", str(tmp_path / "a"),
                 "--root", str(tmp_path / "absent"))
    assert res.exit_code == 2 and "absent" in res.output
    assert "root" in inspect.signature(bench.BENCHMARKS["real-pseudo-gt"]).parameters


def test_bench_ref_reaches_the_benchmarks_that_compare_revisions(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """``bench --ref REV`` goes to a benchmark that takes a revision and names its result file;
    elsewhere it is a usage error; synth-speed-vs refuses a name git does not know, naming it."""
    from disprcnn import bench
    from disprcnn.cli import make_pipeline

    seen: list[str] = []
    monkeypatch.setitem(bench.BENCHMARKS, "fake-vs", lambda pipe, ref="HEAD": seen.append(ref) or {"ref": ref})
    monkeypatch.setitem(bench.BENCHMARKS, "fake-plain", lambda pipe: {"ok": True})
    res = invoke("bench", "fake-vs", "--profile", "tiny", "--artifacts", str(tmp_path), "--ref", "abc123")
    assert res.exit_code == 0, res.output
    assert seen == ["abc123"] and (tmp_path / "bench" / "fake-vs-tiny-ref=abc123.json").is_file()
    res = invoke("bench", "fake-plain", "--profile", "tiny", "--artifacts", str(tmp_path), "--ref", "abc123")
    assert res.exit_code == 2 and "--ref is for" in res.output and "synth-speed-vs" in res.output
    with pytest.raises(ValueError, match="no-such-revision-anywhere"):
        bench.synth_speed_vs(make_pipeline("tiny", (), tmp_path), ref="no-such-revision-anywhere")


def test_the_cli_and_a_data_stage_run_without_importing_torch(tiny_run, tmp_path: Path) -> None:
    """`disprcnn` and the stage registry import torch only where a stage computes with it: a data
    stage run through the console script (init-disparity on the tiny store, in-process) never
    imports torch or torchvision, which cost about 6 s of every process's start on 2 cores.
    ``-X importtime`` lists every module the process imported."""
    store = tmp_path / "artifacts"
    shutil.copytree(tiny_run.store.root, store, symlinks=True)
    code = "import sys; from disprcnn.cli import main; sys.exit(main())"
    done = subprocess.run([sys.executable, "-X", "importtime", "-c", code, "init-disparity", "--profile", "tiny",
                           "--artifacts", str(store), "--workers", "1"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "init-disparity" in done.stdout and "published" in done.stdout, done.stdout
    imported = {line.rsplit("|", 1)[1].strip() for line in done.stderr.splitlines() if line.startswith("import time:")}
    assert {"stages.init_disparity", "cv2", "disprcnn.cli"} <= imported  # the listing is what it says
    assert not {m for m in imported if m.split(".")[0] in ("torch", "torchvision")}
