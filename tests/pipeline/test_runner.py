"""The stage runner on toy stages: versions, reuse, atomic publish, resume, shards, workers, locks."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from testutil import tree_digest

from disprcnn.inspect import diff_versions, inspect_version, list_artifacts
from fileio.arrays import save_npz, write_table
from pipeline.catalog import Output
from pipeline.config import Config
from pipeline.machine import machine
from pipeline.runner import WORKER_POOL, Pipeline, RunOptions
from pipeline.stage import Stage, StageContext, check_dag
from pipeline.store import LockedError, Store


@dataclass(frozen=True)
class SourceParams:
    n_items: int
    scale: float


@dataclass(frozen=True)
class SumParams:
    offset: float


FAIL_AT: dict[str, str] = {}  # item id -> raise when processing it (simulates a crash)
CALLS: list[str] = []


def _items(ctx: StageContext) -> list[str]:
    return [f"{i:06d}" for i in range(ctx.params.n_items)]


def _process(ctx: StageContext, ids: list[str]) -> list[dict]:
    rows = []
    for image_id in ids:
        if FAIL_AT.get("id") == image_id:
            raise RuntimeError("simulated crash")
        CALLS.append(image_id)
        value = int(image_id) * ctx.params.scale
        save_npz(ctx.output("item", image_id), value=np.full((4, 4), value))
        rows.append({"image_id": image_id, "status": "ok" if int(image_id) % 5 else "empty", "value": value})
    return rows


def _finalize(ctx: StageContext, rows: list[dict]) -> dict:
    write_table(ctx.output("items"), rows)
    return {"total": float(sum(r["value"] for r in rows))}


def _sum_run(ctx: StageContext) -> dict:
    values = ctx.inputs["source"].table("items")["value"].to_pylist()
    total = sum(values) + ctx.params.offset
    ctx.output("sum").write_text(f"{total}\n")
    return {"sum": total}


SOURCE_OUTPUTS = (Output("item", "items/{item}.npz", "npz", required=False), Output("items", "items.parquet", "table"))
SOURCE = Stage("source", "source", SourceParams, 1, (), outputs=SOURCE_OUTPUTS, items=_items, process=_process,
               finalize=_finalize, chunk_size=3)
SUM = Stage("sum", "sum", SumParams, 1, ("source",), outputs=(Output("sum", "sum.txt", "text"),), run=_sum_run)


def make(tmp_path: Path, n_items: int = 10, scale: float = 1.0, offset: float = 0.0, code: int = 1,
         process=_process, chunk_size: int = 3) -> Pipeline:
    cfg = Config("test", {"source": SourceParams(n_items, scale), "sum": SumParams(offset)})
    source = Stage("source", "source", SourceParams, code, (), outputs=SOURCE_OUTPUTS, items=_items, process=process,
                   finalize=_finalize, chunk_size=chunk_size)
    return Pipeline([source, SUM], cfg, Store(tmp_path / "artifacts"))


@pytest.fixture(autouse=True)
def _reset() -> None:
    FAIL_AT.clear()
    CALLS.clear()
    PARTS.clear()


def test_run_publishes_manifest_latest_and_reuses(tmp_path: Path) -> None:
    pipe = make(tmp_path)
    results = pipe.run("sum")
    assert [r.status for r in results] == ["published", "published"]
    store = pipe.store
    src_v = pipe.resolve("source").version
    m = store.manifest("sum", pipe.resolve("sum").version)
    assert m["inputs"] == {"source": src_v} and m["params"] == {"offset": 0.0}
    assert m["summary"]["sum"] == 45.0 and m["status"] == "complete"
    assert m["machine"] == machine() and m["machine"]["cpus"] == os.cpu_count()  # beside its wall_seconds
    src_m = store.manifest("source", src_v)
    assert src_m["items"] == {"total": 10, "by_status": {"ok": 8, "empty": 2}}
    assert store.latest("source") == src_v
    assert not list(store.stage_dir("source").glob(".partial-*"))
    n_calls = len(CALLS)
    again = make(tmp_path).run("sum")
    assert [r.status for r in again] == ["up to date", "up to date"]
    assert len(CALLS) == n_calls


def test_param_change_versions_downstream_and_revert_finds_old(tmp_path: Path) -> None:
    base = make(tmp_path)
    base.run("sum")
    v_src, v_sum = base.resolve("source").version, base.resolve("sum").version
    changed = make(tmp_path, offset=2.0)
    assert changed.resolve("source").version == v_src
    assert changed.resolve("sum").version != v_sum
    res = changed.run("sum")
    assert [r.status for r in res] == ["up to date", "published"]
    upstream_changed = make(tmp_path, scale=2.0)
    assert upstream_changed.resolve("source").version != v_src
    assert upstream_changed.resolve("sum").version not in (v_sum, changed.resolve("sum").version)
    assert make(tmp_path, code=2).resolve("source").version != v_src  # CODE_VERSION is in the key
    reverted = make(tmp_path)
    assert [r.status for r in reverted.run("sum")] == ["up to date", "up to date"]
    assert reverted.store.latest("sum") == v_sum
    text = diff_versions(base.store, ("sum", v_sum), ("sum", changed.resolve("sum").version))
    assert "offset: 0.0 -> 2.0" in text and "sum: 45 -> 47   (delta +2)" in text


def test_crash_leaves_no_published_version_and_resume_equals_clean_run(tmp_path: Path) -> None:
    FAIL_AT["id"] = "000007"  # chunk 2 of [0-2], [3-5], [6-8], [9]
    pipe = make(tmp_path / "a")
    with pytest.raises(RuntimeError, match="simulated crash"):
        pipe.run("source")
    v = pipe.resolve("source").version
    assert not pipe.store.is_complete("source", v)
    assert (pipe.store.partial_dir("source", v) / "_chunks" / "00001.json").is_file()
    FAIL_AT.clear()
    CALLS.clear()
    assert make(tmp_path / "a").run("source")[0].status == "published"
    assert CALLS == ["000006", "000007", "000008", "000009"]  # finished chunks were not redone
    make(tmp_path / "b").run("source")
    a = tree_digest(pipe.store.version_dir("source", v))
    b = tree_digest(make(tmp_path / "b").store.version_dir("source", v))
    assert a == b and "items.parquet" in a


def test_shards_then_merge_equal_unsharded_run_bytewise(tmp_path: Path) -> None:
    sharded = make(tmp_path / "sharded")
    statuses = [sharded.run("source", RunOptions(shard=(i, 3)))[0].status for i in (0, 2)]
    assert statuses == ["incomplete", "incomplete"]
    v = sharded.resolve("source").version
    with pytest.raises(RuntimeError, match="chunks not done"):
        sharded.run("source", RunOptions(merge=True))
    assert sharded.run("source", RunOptions(shard=(1, 3)))[0].status == "published"  # last shard publishes
    plain = make(tmp_path / "plain")
    plain.run("source")
    assert tree_digest(sharded.store.version_dir("source", v)) == tree_digest(plain.store.version_dir("source", v))


def test_explicit_merge_publishes_finished_shards(tmp_path: Path) -> None:
    pipe = make(tmp_path)
    v = pipe.resolve("source").version
    # While another process holds the version (here: this test), no shard can publish ...
    with pipe.store.lock("source", v, shared=True):
        statuses = [pipe.run("source", RunOptions(shard=(i, 2), quiet=True))[0].status for i in range(2)]
    assert statuses == ["shard done", "shard done"]
    assert not pipe.store.is_complete("source", v)
    # ... and --merge publishes the union afterwards.
    n_calls = len(CALLS)
    assert pipe.run("source", RunOptions(merge=True))[0].status == "published"
    assert len(CALLS) == n_calls  # merging processes nothing again
    assert pipe.store.manifest("source", v)["items"]["total"] == 10


def test_workers_give_identical_bytes(tmp_path: Path) -> None:
    serial = make(tmp_path / "serial")
    serial.run("source")
    parallel = make(tmp_path / "parallel")
    assert parallel.run("source", RunOptions(workers=2))[0].status == "published"
    v = serial.resolve("source").version
    assert tree_digest(serial.store.version_dir("source", v)) == tree_digest(parallel.store.version_dir("source", v))


def _process_reporting_worker(ctx: StageContext, ids: list[str]) -> list[dict]:
    rows = _process(ctx, ids)
    for row in rows:
        row.update(pid=os.getpid(), probe=os.environ.get("DISPRCNN_TEST_PROBE", ""),
                   omp=os.environ.get("OMP_NUM_THREADS", ""))
    return rows


def _reporting(tmp_path: Path, scale: float) -> Pipeline:
    return make(tmp_path, n_items=6, scale=scale, process=_process_reporting_worker, chunk_size=1)


def _workers_seen(pipe: Pipeline) -> tuple[set[int], set[int], set[str], set[str]]:
    """The pool's worker pids after running ``pipe``'s source stage, and the pids, probe values and
    OMP_NUM_THREADS that its chunks reported (which workers took chunks is up to the scheduler)."""
    pipe.run("source", RunOptions(workers=2, quiet=True))
    table = pipe.artifact("source").table("items").to_pydict()
    return WORKER_POOL.worker_pids(), set(table["pid"]), set(table["probe"]), set(table["omp"])


def test_per_item_stages_share_workers_until_the_environment_changes_or_a_whole_stage_runs(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Spawned workers are kept from one per-item stage to the next (their start is mostly
    imports); a worker must still see the environment of the run it serves."""
    monkeypatch.setenv("DISPRCNN_TEST_PROBE", "a")
    pool, used, probe, omp = _workers_seen(_reporting(tmp_path / "one", 1.0))
    assert len(pool) == 2 and used <= pool and os.getpid() not in pool
    assert probe == {"a"} and omp == {"1"}
    again, used, _, _ = _workers_seen(_reporting(tmp_path / "two", 2.0))
    assert again == pool and used <= pool
    monkeypatch.setenv("DISPRCNN_TEST_PROBE", "b")
    fresh, used, probe, omp = _workers_seen(_reporting(tmp_path / "three", 3.0))
    assert probe == {"b"} and omp == {"1"} and used <= fresh and not fresh & pool
    # a whole-stage run (a training, in the DAG) gives the idle workers' memory back
    _reporting(tmp_path / "four", 4.0).run("sum", RunOptions(workers=2, quiet=True))
    assert WORKER_POOL.worker_pids() == set()
    last, used, _, _ = _workers_seen(_reporting(tmp_path / "four", 5.0))
    assert used <= last and not last & fresh


def test_lock_stops_a_second_writer(tmp_path: Path) -> None:
    pipe = make(tmp_path)
    v = pipe.resolve("source").version
    with pipe.store.lock("source", v):
        with pytest.raises(LockedError, match="being written by another run"):
            make(tmp_path).run("source")


def test_dag_rejects_cycles_duplicates_and_unknown_upstream() -> None:
    out = (Output("sum", "sum.txt", "text"),)
    a = Stage("a", "a", SumParams, 1, ("b",), outputs=out, run=_sum_run)
    b = Stage("b", "b", SumParams, 1, ("a",), outputs=out, run=_sum_run)
    with pytest.raises(ValueError, match="cycle"):
        check_dag([a, b], None)
    with pytest.raises(ValueError, match="duplicate"):
        check_dag([SUM, SUM, SOURCE], None)
    with pytest.raises(ValueError, match="unknown upstream 'source'"):
        check_dag([SUM], None)


def test_inspect_and_artifacts_listing(tmp_path: Path) -> None:
    pipe = make(tmp_path)
    pipe.run("sum")
    v = pipe.resolve("source").version
    text = inspect_version(pipe.artifact("source"))
    assert "table items.parquet: 10 rows" in text
    assert "value" in text and "min 0  mean 4.5  max 9" in text
    assert "status" in text and "ok: 8" in text
    listing = list_artifacts(pipe.store)
    assert "source" in listing and v in listing and "sum=45" in listing
    assert pipe.store.resolve(f"source@{v[:6]}") == ("source", v)
    with pytest.raises(FileNotFoundError, match="no version"):
        pipe.store.resolve("source@ffffff")


def test_unversioned_params_must_exist() -> None:
    with pytest.raises(ValueError, match=r"unversioned names unknown params \['chunks'\]"):
        Stage("x", "x", SourceParams, 1, (), outputs=SOURCE_OUTPUTS, items=_items, process=_process,
              finalize=_finalize, unversioned=("chunks",))


def test_a_failing_worker_stops_the_run_and_keeps_finished_chunks(tmp_path: Path) -> None:
    pipe = make(tmp_path, n_items=12)
    v = pipe.resolve("source").version
    bad = Stage("source", "source", SourceParams, 1, (), outputs=SOURCE_OUTPUTS, items=_items,
                process=_process_failing_on_9, finalize=_finalize, chunk_size=3)
    failing = Pipeline([bad, SUM], pipe.config, pipe.store)
    with pytest.raises(RuntimeError, match="item 000009 is broken"):
        failing.run("source", RunOptions(workers=2, quiet=True))
    assert not pipe.store.is_complete("source", v)
    markers = sorted(p.name for p in (pipe.store.partial_dir("source", v) / "_chunks").glob("*.json"))
    assert "00003.json" not in markers and len(markers) >= 1
    # The failure shut the shared workers down; the resumed run gets fresh ones.
    assert make(tmp_path, n_items=12).run("source", RunOptions(workers=2, quiet=True))[0].status == "published"


def _process_failing_on_9(ctx: StageContext, ids: list[str]) -> list[dict]:
    if "000009" in ids:
        raise RuntimeError("item 000009 is broken")
    return _process(ctx, ids)


def test_temp_files_of_killed_writers_are_not_published(tmp_path: Path) -> None:
    FAIL_AT["id"] = "000004"
    pipe = make(tmp_path)
    with pytest.raises(RuntimeError):
        pipe.run("source")
    v = pipe.resolve("source").version
    leftover = pipe.store.partial_dir("source", v) / "items" / ".000004.npz.1234.tmp"
    leftover.write_bytes(b"half a file")  # what a SIGKILL during an atomic write leaves behind
    FAIL_AT.clear()
    make(tmp_path).run("source")
    final = pipe.store.version_dir("source", v)
    assert not list(final.rglob("*.tmp")) and not (final / "_chunks").exists()
    entries = pipe.store.manifest("source", v)["files"]["entries"]
    assert sorted(e for e in entries if e.startswith("items/")) == [f"items/{i:06d}.npz" for i in range(10)]


def test_merge_without_any_shard_run_says_so(tmp_path: Path) -> None:
    pipe = make(tmp_path)
    with pytest.raises(RuntimeError, match="nothing to merge"):
        pipe.run("source", RunOptions(merge=True))
    assert not list(pipe.store.stage_dir("source").glob(".partial-*"))


# -- versions at the grain a stage reads (Stage.parts / reads_parts) -----------------------------
PARTS: dict[str, str] = {}  # the toy source's external input, one fingerprint per part


def _parts_stages(reader_parts: tuple[str, ...] = ("a",)) -> list[Stage]:
    source = Stage("source", "source", SourceParams, 1, (), outputs=SOURCE_OUTPUTS, items=_items, process=_process,
                   finalize=_finalize, parts=lambda params: dict(PARTS) if PARTS else None)
    part_reader = Stage("sum", "sum", SumParams, 1, ("source",), outputs=(Output("sum", "sum.txt", "text"),),
                        run=_sum_run, reads_parts={"source": reader_parts})
    whole_reader = Stage("whole", "sum", SumParams, 1, ("source",), outputs=(Output("sum", "sum.txt", "text"),),
                         run=_sum_run)
    return [source, part_reader, whole_reader]


def _parts_versions(tmp_path: Path, scale: float = 1.0, reader_parts: tuple[str, ...] = ("a",)) -> dict[str, str]:
    cfg = Config("test", {"source": SourceParams(4, scale), "sum": SumParams(0.0)})
    pipe = Pipeline(_parts_stages(reader_parts), cfg, Store(tmp_path / "artifacts"))
    return {name: pipe.resolve(name).version for name in ("source", "sum", "whole")}


def test_a_reader_of_some_parts_keeps_its_version_when_another_part_changes(tmp_path: Path) -> None:
    PARTS.update(a="1", b="1")
    before = _parts_versions(tmp_path)
    PARTS["b"] = "2"
    after_b = _parts_versions(tmp_path)
    assert after_b["source"] != before["source"] and after_b["whole"] != before["whole"]
    assert after_b["sum"] == before["sum"]  # reads part a only
    PARTS["a"] = "2"
    after_a = _parts_versions(tmp_path)
    assert after_a["sum"] != after_b["sum"]
    # The upstream's own params and code still count: they change what every part turns into.
    assert _parts_versions(tmp_path, scale=2.0)["sum"] != after_a["sum"]


def test_without_parts_a_reader_keys_on_the_upstream_version(tmp_path: Path) -> None:
    PARTS.clear()  # parts() gives None (the synthetic world): the whole version counts
    one, two = _parts_versions(tmp_path), _parts_versions(tmp_path, scale=2.0)
    assert one["sum"] != two["sum"]
    cfg = Config("test", {"source": SourceParams(4, 1.0), "sum": SumParams(0.0)})
    pipe = Pipeline(_parts_stages(), cfg, Store(tmp_path / "artifacts"))
    pipe.run("sum", RunOptions(quiet=True))
    manifest = pipe.artifact("sum").manifest
    assert manifest["read_parts"] == {} and manifest["inputs"] == {"source": pipe.resolve("source").version}


def test_parts_are_recorded_and_a_reused_reader_is_up_to_date(tmp_path: Path) -> None:
    PARTS.update(a="1", b="1")
    cfg = Config("test", {"source": SourceParams(4, 1.0), "sum": SumParams(0.0)})
    pipe = Pipeline(_parts_stages(), cfg, Store(tmp_path / "artifacts"))
    assert pipe.run("sum", RunOptions(quiet=True))[-1].status == "published"
    assert pipe.artifact("source").manifest["parts"] == {"a": "1", "b": "1"}
    assert pipe.artifact("sum").manifest["read_parts"] == {"source": ["a"]}
    PARTS["b"] = "2"
    pipe = Pipeline(_parts_stages(), cfg, Store(tmp_path / "artifacts"))
    results = pipe.run("sum", RunOptions(quiet=True))
    assert [r.status for r in results] == ["published", "up to date"]  # a new source, the same sum


def test_reads_parts_errors_name_the_stage_and_the_parts(tmp_path: Path) -> None:
    PARTS.update(a="1")
    with pytest.raises(ValueError, match=r"no parts \['z'\]; its parts: a"):
        _parts_versions(tmp_path, reader_parts=("z",))
    cfg = Config("test", {"source": SourceParams(4, 1.0), "sum": SumParams(0.0)})
    orphan = Stage("sum", "sum", SumParams, 1, (), outputs=(Output("sum", "sum.txt", "text"),), run=_sum_run,
                   reads_parts={"source": ("a",)})
    with pytest.raises(ValueError, match="not upstream of it"):
        Pipeline([_parts_stages()[0], orphan], cfg, Store(tmp_path / "artifacts")).resolve("sum")
    with pytest.raises(ValueError, match="fingerprint or parts"):
        Stage("x", "sum", SumParams, 1, (), outputs=(Output("sum", "sum.txt", "text"),), run=_sum_run,
              fingerprint=lambda p: "f", parts=lambda p: {"a": "1"})


def _offset_sum_run(ctx: StageContext) -> dict:
    """``sum`` that also adds the ``source`` section's scale it reads (a pinned section's test)."""
    values = ctx.inputs["source"].table("items")["value"].to_pylist()
    total = sum(values) + ctx.params.offset + 1000 * ctx.extra["source"].scale
    ctx.output("sum").write_text(f"{total}\n")
    return {"sum": total}


def test_a_family_member_reads_its_renamed_upstream_and_its_pinned_section(tmp_path: Path) -> None:
    """A stage reused under another name (the -vob family): ``inputs_as`` hands it a renamed
    upstream under its base's name; ``pinned`` replaces a section it reads, in its version too."""
    import dataclasses

    cfg = Config("test", {"source": SourceParams(4, 1.0), "sum": SumParams(0.5)})
    base = Stage("sum", "sum", SumParams, 1, ("source",), outputs=(Output("sum", "sum.txt", "text"),),
                 run=_offset_sum_run, reads=("source",))
    other_source = dataclasses.replace(SOURCE, name="source-b")  # same code and section: same items
    member = dataclasses.replace(base, name="sum-b", upstream=("source-b",), inputs_as={"source-b": "source"},
                                 pinned={"source": SourceParams(4, 3.0)})
    pipe = Pipeline([SOURCE, base, other_source, member], cfg, Store(tmp_path / "artifacts"))
    pipe.run("sum", RunOptions(quiet=True))
    pipe.run("sum-b", RunOptions(quiet=True))
    values = sum(int(i) * 1.0 for i in range(4))
    assert pipe.artifact("sum").summary["sum"] == values + 0.5 + 1000 * 1.0
    assert pipe.artifact("sum-b").summary["sum"] == values + 0.5 + 1000 * 3.0  # the pinned scale
    assert pipe.artifact("sum-b").manifest["inputs"] == {"source-b": pipe.resolve("source-b").version}
    assert pipe.resolve("sum-b").reads == {"source": {"n_items": 4, "scale": 3.0}}
    # The profile's section no longer moves the member's version; the pinned value does.
    cfg2 = Config("test", {"source": SourceParams(4, 2.0), "sum": SumParams(0.5)})
    pipe2 = Pipeline([SOURCE, base, other_source, member], cfg2, Store(tmp_path / "artifacts"))
    assert pipe2.resolve("sum").version != pipe.resolve("sum").version
    assert pipe2.resolve("sum-b").reads == pipe.resolve("sum-b").reads
    repinned = dataclasses.replace(member, pinned={"source": SourceParams(4, 4.0)})
    pipe3 = Pipeline([SOURCE, base, other_source, repinned], cfg, Store(tmp_path / "artifacts"))
    assert pipe3.resolve("sum-b").version != pipe.resolve("sum-b").version


def test_family_declarations_are_checked() -> None:
    import dataclasses

    base = Stage("sum", "sum", SumParams, 1, ("source",), outputs=(Output("sum", "sum.txt", "text"),),
                 run=_offset_sum_run, reads=("source",))
    with pytest.raises(ValueError, match="pins sections it does not read"):
        dataclasses.replace(base, pinned={"sum": SumParams(0.0)})
    with pytest.raises(ValueError, match="not upstream of it"):
        dataclasses.replace(base, inputs_as={"source-b": "source"})
    with pytest.raises(ValueError, match="two upstreams one name"):
        dataclasses.replace(base, upstream=("a", "b"), inputs_as={"a": "x", "b": "x"})
