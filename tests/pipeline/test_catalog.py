"""The artifact catalog: declared outputs, content hashes, verification, read handles that name files."""
from __future__ import annotations

import hashlib
import os
import stat
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from fileio.arrays import save_npz, write_table
from pipeline import store as store_module
from pipeline.catalog import ArtifactError, MissingArtifactError, Output, check_outputs, conformance_errors
from pipeline.config import Config
from pipeline.runner import OptionError, Pipeline, RunOptions, parse_shard
from pipeline.stage import Stage, StageContext
from pipeline.store import Store


@dataclass(frozen=True)
class P:
    n: int
    extra_file: bool = False


def _items(ctx: StageContext) -> list[str]:
    return [f"{i:06d}" for i in range(ctx.params.n)]


def _process(ctx: StageContext, ids: list[str]) -> list[dict]:
    for i in ids:
        save_npz(ctx.output("array", i), a=np.arange(1000, dtype=np.float64) * int(i))
    return [{"image_id": i, "status": "ok"} for i in ids]


def _finalize(ctx: StageContext, rows: list[dict]) -> dict:
    write_table(ctx.output("rows"), [dict(r, value=float(k)) for k, r in enumerate(rows)])
    if ctx.params.extra_file:
        (ctx.workdir / "notes.txt").write_text("not declared\n")
    return {}


def _consume(ctx: StageContext) -> dict:
    total = sum(float(ctx.inputs["src"].npz("array", i)["a"].sum()) for i in ctx.inputs["src"].items("array"))
    ctx.output("total").write_text(f"{total}\n")
    return {"total": total}


SRC_OUT = (Output("array", "arrays/{item}.npz", "npz", required=False), Output("rows", "rows.parquet", "table"))


def pipeline(root: Path, n: int = 4, extra_file: bool = False) -> Pipeline:
    src = Stage("src", "src", P, 1, (), outputs=SRC_OUT, items=_items, process=_process, finalize=_finalize)
    dst = Stage("dst", "dst", P, 1, ("src",), outputs=(Output("total", "total.txt", "text"),), run=_consume)
    return Pipeline([src, dst], Config("t", {"src": P(n, extra_file), "dst": P(0)}), Store(root))


def test_output_patterns_match_their_files_only() -> None:
    per_item = Output("pgt", "pseudo_gt/{item}.npz", "npz")
    assert per_item.matches("pseudo_gt/000001.npz") and per_item.item_of("pseudo_gt/000001.npz") == "000001"
    assert not per_item.matches("pseudo_gt/a/b.npz") and not per_item.matches("pseudo_gt/000001.png")
    assert per_item.relpath("000003") == "pseudo_gt/000003.npz"
    with pytest.raises(ValueError, match="give an item id"):
        per_item.relpath(None)
    with pytest.raises(ValueError, match="give an item id"):
        per_item.relpath("../x")
    folder = Output("ck", "checkpoints/", "checkpoints")
    assert folder.matches("checkpoints/step_1.pt") and not folder.matches("checkpoints")
    with pytest.raises(ValueError, match="kind"):
        Output("x", "x.bin", "pickle")
    with pytest.raises(ValueError, match="relative path"):
        Output("x", "../x.txt", "text")
    with pytest.raises(ValueError, match="declared twice"):
        check_outputs("s", (Output("a", "a.txt", "text"), Output("a", "b.txt", "text")))
    with pytest.raises(ValueError, match="both claim"):
        check_outputs("s", (Output("a", "d/x.txt", "text"), Output("b", "d/{item}.txt", "text")))


def test_conformance_names_undeclared_and_missing_files() -> None:
    errors = conformance_errors(SRC_OUT, ["arrays/000000.npz", "stray.bin"])
    assert errors == ["undeclared file stray.bin", "missing declared output 'rows' (rows.parquet)"]


def test_a_stage_must_declare_outputs() -> None:
    with pytest.raises(ValueError, match="declare its outputs"):
        Stage("s", "s", P, 1, (), run=_consume)


def test_manifest_records_the_sha256_of_every_file(tmp_path: Path) -> None:
    pipe = pipeline(tmp_path)
    pipe.run("src", RunOptions(quiet=True))
    art = pipe.artifact("src")
    entries = art.manifest["files"]["entries"]
    assert sorted(entries) == ["arrays/000000.npz", "arrays/000001.npz", "arrays/000002.npz", "arrays/000003.npz",
                               "rows.parquet"]
    for rel, entry in entries.items():
        data = (art.root / rel).read_bytes()
        assert entry == {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    assert art.manifest["outputs"]["array"] == {"pattern": "arrays/{item}.npz", "kind": "npz"}
    assert art.verify() == []
    assert art.items("array") == ["000000", "000001", "000002", "000003"]


def test_an_undeclared_file_is_not_published(tmp_path: Path) -> None:
    pipe = pipeline(tmp_path, extra_file=True)
    with pytest.raises(RuntimeError, match="undeclared file notes.txt"):
        pipe.run("src", RunOptions(quiet=True))
    assert not pipe.store.is_complete("src", pipe.resolve("src").version)


def test_verify_catches_a_truncated_npz_and_an_edited_parquet(tmp_path: Path) -> None:
    pipe = pipeline(tmp_path)
    pipe.run("src", RunOptions(quiet=True))
    art = pipe.artifact("src")
    npz = art.path("array", "000002")
    npz.write_bytes(npz.read_bytes()[:200])
    parquet = art.path("rows")
    data = bytearray(parquet.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, one byte flipped
    parquet.write_bytes(bytes(data))
    problems = art.verify()
    assert problems == [f"{npz}: 200 bytes, the manifest recorded {art.manifest['files']['entries']['arrays/000002.npz']['bytes']}",
                        f"{parquet}: content differs from the manifest's sha256"]
    (art.root / "arrays" / "000003.npz").unlink()
    (art.root / "arrays" / "000009.npz").write_bytes(b"x")
    problems = art.verify()
    assert f"{art.root / 'arrays' / '000003.npz'}: missing" in problems
    assert f"{art.root / 'arrays' / '000009.npz'}: not in the manifest" in problems


def test_reads_of_damaged_files_name_the_file(tmp_path: Path) -> None:
    pipe = pipeline(tmp_path)
    pipe.run("src", RunOptions(quiet=True))
    art = pipe.artifact("src")
    npz = art.path("array", "000001")
    raw = bytearray(npz.read_bytes())
    raw[60] ^= 0x01  # inside the compressed array: a CRC error when read
    npz.write_bytes(bytes(raw))
    with pytest.raises(ArtifactError, match=rf"^{npz}: unreadable \(.*\); `disprcnn verify src@"):
        art.npz("array", "000001")
    parquet = art.path("rows")
    parquet.write_bytes(parquet.read_bytes()[:-40])
    with pytest.raises(ArtifactError, match=rf"^{parquet}: unreadable"):
        art.rows("rows")
    with pytest.raises(MissingArtifactError, match="no such file") as err:
        art.npz("array", "000077")
    assert isinstance(err.value, FileNotFoundError)
    with pytest.raises(KeyError, match="declares no output 'nope'"):
        art.path("nope")


def test_a_stage_refuses_a_damaged_input_and_names_the_file(tmp_path: Path) -> None:
    pipe = pipeline(tmp_path)
    pipe.run("src", RunOptions(quiet=True))
    npz = pipe.artifact("src").path("array", "000000")
    npz.write_bytes(npz.read_bytes()[:-1])
    with pytest.raises(ArtifactError, match=rf"dst: its input src@\w+ is damaged, refusing to run on it:\n  {npz}: "):
        pipeline(tmp_path).run("dst", RunOptions(quiet=True))
    assert not pipe.store.is_complete("dst", pipe.resolve("dst").version)


def test_an_up_to_date_run_writes_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pipeline(tmp_path).run("dst", RunOptions(quiet=True))

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied (read-only store)")

    monkeypatch.setattr(store_module, "atomic_write_text", refuse)
    monkeypatch.setattr(store_module.shutil, "rmtree", refuse)
    results = pipeline(tmp_path).run("dst", RunOptions(quiet=True))
    assert [r.status for r in results] == ["up to date", "up to date"]
    # A read-only store whose latest points elsewhere still answers (latest stays as it was).
    latest = tmp_path / "src" / "latest"
    latest.write_text("000000000000\n")
    assert pipeline(tmp_path).run("src", RunOptions(quiet=True))[0].status == "up to date"
    assert latest.read_text() == "000000000000\n"


def test_published_files_are_readable_by_the_group_and_others(tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        pipeline(tmp_path).run("dst", RunOptions(quiet=True))
    finally:
        os.umask(old)
    files = [p for p in tmp_path.rglob("*") if p.is_file() and not p.name.startswith(".lock")]
    assert any(p.name == "latest" for p in files) and any(p.suffix == ".npz" for p in files)
    for path in files:
        assert stat.S_IMODE(path.stat().st_mode) == 0o644, path


def test_run_options_are_user_errors() -> None:
    for bad in (0, -3):
        with pytest.raises(OptionError, match=rf"--workers {bad}: give a number of processes >= 1"):
            RunOptions(workers=bad)
    with pytest.raises(OptionError, match=r"--shard '3/2': shard I of N needs 0 <= I < N"):
        parse_shard("3/2")
    with pytest.raises(OptionError, match="expected I/N"):
        parse_shard("two")


def test_items_of_per_item_outputs_at_any_depth(tmp_path: Path) -> None:
    from pipeline.catalog import Artifact

    outputs = {"s": (Output("top", "frame_{item}.txt", "text", required=False),
                     Output("deep", "a/b/{item}.npz", "npz", required=False))}
    art = Artifact("s", "v1", tmp_path, outputs)
    (art.root / "a" / "b" / "c").mkdir(parents=True)
    for name in ("frame_000001.txt", "frame_000003.txt", "other.txt", "a/b/x.npz", "a/b/y.npz", "a/b/c/z.npz"):
        (art.root / name).write_text("")
    assert art.items("top") == ["000001", "000003"]
    assert art.items("deep") == ["x", "y"]
    with pytest.raises(ValueError, match="not a file per item"):
        Artifact("s", "v1", tmp_path, {"s": (Output("one", "one.txt", "text"),)}).items("one")
