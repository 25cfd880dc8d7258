"""Resolve stage versions from a profile and run the DAG, reusing every complete version.

The version of a stage is a hash of its params, its upstream versions, a fingerprint of its external
inputs and its code version (``store.version_id``), so it can be computed for the whole DAG before
anything runs. Running a target runs each missing ancestor first; complete versions cost nothing.
"""
from __future__ import annotations

import errno
import hashlib
import json
import multiprocessing
import os
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from tqdm import tqdm

from fileio.atomic import atomic_write_text
from fileio.lifetime import die_with_parent
from pipeline.catalog import Artifact, ArtifactError
from pipeline.config import Config, params_to_dict
from pipeline.machine import machine
from pipeline.stage import Stage, StageContext, check_dag, unversioned_removed
from pipeline.store import (
    CHUNKS_DIR,
    MANIFEST_SCHEMA,
    LockedError,
    Store,
    atomic_write_json,
    file_lock,
    now_iso,
    remove_temp_files,
    version_id,
)

# The profile section that holds each per-item stage's chunk size (by the stage's section name).
CHUNK_SIZE_SECTION = "chunk_size"


def part_fingerprint(obj: Any) -> str:
    """Short hash of a JSON-able object (canonical key order)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:16]


class OptionError(ValueError):
    """A run option the user gave is not valid (``--workers 0``, ``--shard 3/2``)."""


@dataclass(frozen=True)
class Resolved:
    stage: Stage
    version: str
    params: Any
    inputs: dict[str, str]  # upstream stage -> version
    reads: dict[str, Any]  # other sections this stage reads
    fingerprint: str | None
    # What the version hashes for each upstream: its version, or for an upstream whose parts this
    # stage reads (Stage.reads_parts), a key of that upstream's code, params and those parts.
    input_keys: dict[str, str] = field(default_factory=dict)
    parts: dict[str, str] | None = None  # this stage's own part fingerprints (Stage.parts)
    read_parts: dict[str, list[str]] = field(default_factory=dict)  # upstream -> parts it reads


@dataclass(frozen=True)
class RunOptions:
    workers: int = 1
    shard: tuple[int, int] | None = None  # (index, count)
    merge: bool = False  # only publish a version whose chunks are all done
    quiet: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise OptionError(f"--workers {self.workers!r}: give a number of processes >= 1")


@dataclass
class RunResult:
    stage: str
    version: str
    status: str  # "up to date" | "published" | "shard done" | "incomplete"
    path: Path
    message: str = ""
    summary: dict = field(default_factory=dict)


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` with 0 <= I < N."""
    try:
        index_s, count_s = text.split("/")
        index, count = int(index_s), int(count_s)
    except ValueError:
        raise OptionError(f"--shard {text!r}: expected I/N, e.g. 0/4") from None
    if count < 1 or not 0 <= index < count:
        raise OptionError(f"--shard {text!r}: shard I of N needs 0 <= I < N, e.g. 0/4 to 3/4")
    return index, count


def _run_chunk(process: Callable, ctx: StageContext, chunk_index: int, item_ids: list[str]) -> tuple[int, float]:
    """Process one chunk and record it; the marker is written last, so a killed chunk reruns."""
    start = time.perf_counter()
    rows = process(ctx, item_ids)
    if len(rows) != len(item_ids):
        raise RuntimeError(f"stage {ctx.stage}: process() returned {len(rows)} rows for {len(item_ids)} items")
    seconds = time.perf_counter() - start
    marker = ctx.workdir / CHUNKS_DIR / f"{chunk_index:05d}.json"
    atomic_write_json(marker, {"items": item_ids, "rows": rows, "seconds": seconds})
    return chunk_index, seconds


# Thread pools each worker process keeps to one thread: one process per core.
WORKER_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def _worker_init(parent_pid: int) -> None:
    # A kill -9 of the run ends its workers too: else they would finish their chunks and write
    # their markers into the work directory beside the rerun's.
    die_with_parent(parent_pid)
    # One process per core: keep each worker's BLAS/OpenCV single-threaded. OpenCV is the stages'
    # dependency, not the framework's: imported here, where it exists.
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover
        pass


# Variables that do not make a pool's workers differ: the thread counts are set for every worker,
# and pytest renames the current test in the environment at every phase of every test.
_NOT_INHERITED = frozenset(WORKER_THREAD_VARS) | {"PYTEST_CURRENT_TEST"}


class _SharedPool:
    """The worker processes, kept from one per-item stage to the next in this process.

    A spawned worker spends most of its start importing the stages' libraries (7 to 9 s on a slow
    2-core machine, torch and torchvision above all), more than many stages' own work. Workers hold
    no state between chunks beyond those imports and pure caches, so one pool serves every stage a
    process runs, until a whole-stage run (a training) releases them. What a spawned process
    inherits at its start (the environment, ``sys.path``, the working directory) is part of the
    pool's key: a run under another of them gets fresh workers.
    """

    def __init__(self) -> None:
        self._pool: ProcessPoolExecutor | None = None
        self._key: tuple | None = None

    @staticmethod
    def _inherited(workers: int) -> tuple:
        env = tuple(sorted((k, v) for k, v in os.environ.items() if k not in _NOT_INHERITED))
        return workers, env, tuple(sys.path), os.getcwd()

    def get(self, workers: int) -> ProcessPoolExecutor:
        key = self._inherited(workers)
        if self._pool is not None and (key != self._key or getattr(self._pool, "_broken", False)):
            self.shutdown()
        if self._pool is None:
            mp = multiprocessing.get_context("spawn")
            self._pool = ProcessPoolExecutor(workers, mp_context=mp, initializer=_worker_init,
                                             initargs=(os.getpid(),))
            self._key = key
        return self._pool

    def worker_pids(self) -> set[int]:
        """The process ids of the current pool's workers (none without a pool)."""
        return set(getattr(self._pool, "_processes", None) or {})

    def shutdown(self, cancel: bool = False) -> None:
        pool, self._pool, self._key = self._pool, None, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=cancel)


WORKER_POOL = _SharedPool()


class Pipeline:
    def __init__(self, stages: Sequence[Stage], config: Config, store: Store) -> None:
        self.stages = {st.name: st for st in stages}
        self.config = config
        self.store = store
        self.order = check_dag(list(stages), config)
        self.outputs_of = {st.name: tuple(st.outputs) for st in stages}
        self._resolved: dict[str, Resolved] = {}
        self._verified: set[tuple[str, str]] = set()

    def stage(self, name: str) -> Stage:
        if name not in self.stages:
            raise KeyError(f"unknown stage {name!r}; stages: {', '.join(self.order)}")
        return self.stages[name]

    def resolve(self, name: str) -> Resolved:
        if name in self._resolved:
            return self._resolved[name]
        st = self.stage(name)
        params = self.config[st.section]
        inputs = {up: self.resolve(up).version for up in st.upstream_for(self.config)}
        reads = {sec: self._versioned_section(sec, st.section_value(sec, self.config)) for sec in st.reads}
        parts = st.parts(params) if st.parts else None
        if parts is not None:
            fingerprint: str | None = part_fingerprint(parts)
        else:
            fingerprint = st.fingerprint(params) if st.fingerprint else None
        input_keys, read_parts = dict(inputs), {}
        for up, names in st.reads_parts.items():
            if up not in inputs:
                raise ValueError(f"stage {name}: reads_parts names {up!r}, which is not upstream of it")
            key = self._parts_key(up, names)
            if key is not None:
                input_keys[up], read_parts[up] = key, sorted(names)
        version = version_id(st.name, st.versioned_keys(params), input_keys, fingerprint, st.code_version, reads)
        res = Resolved(st, version, params, inputs, reads, fingerprint, input_keys, parts, read_parts)
        self._resolved[name] = res
        return res

    def _parts_key(self, up: str, names: Sequence[str]) -> str | None:
        """The key that stands for ``up`` in a reader of its parts ``names`` only: ``up``'s
        code version, versioned params, own input keys and those parts' fingerprints. None where
        ``up`` has no parts for this profile (a synthetic root): the reader keys on its version."""
        res = self.resolve(up)
        if res.parts is None:
            return None
        unknown = sorted(set(names) - set(res.parts))
        if unknown:
            raise ValueError(f"stage {up} has no parts {unknown}; its parts: {', '.join(sorted(res.parts))}")
        key = {"code_version": res.stage.code_version, "params": res.stage.versioned_keys(res.params),
               "inputs": res.input_keys, "reads": res.reads, "parts": {n: res.parts[n] for n in sorted(names)}}
        return "parts:" + part_fingerprint(key)

    def _versioned_section(self, section: str, value: Any) -> dict:
        """A section's value (the profile's, or a stage's pinned one) as a stage reading it sees it:
        without its owner's unversioned keys."""
        owners = [st for st in self.stages.values() if st.section == section]
        return unversioned_removed(value, owners[0].unversioned if owners else ())

    def chunk_size(self, st: Stage) -> int:
        """Items per chunk of a per-item stage: the profile's ``[chunk_size]`` entry for its section
        (scheduling only, in no version id), else the stage's declared default."""
        sizes = self.config.sections.get(CHUNK_SIZE_SECTION)
        return int(getattr(sizes, st.section, st.chunk_size) if sizes is not None else st.chunk_size)

    def ancestors(self, name: str) -> list[str]:
        """``name`` and everything upstream of it, in run order."""
        needed: set[str] = set()

        def visit(n: str) -> None:
            if n in needed:
                return
            needed.add(n)
            for up in self.stage(n).upstream_for(self.config):
                visit(up)

        visit(name)
        return [n for n in self.order if n in needed]

    def artifact(self, stage: str, version: str | None = None) -> Artifact:
        """A read handle on a published version: ``version`` (a unique prefix is enough), or the
        one this profile resolves to."""
        if version is None:
            version = self.resolve(stage).version
        else:
            stage, version = self.store.resolve(f"{stage}@{version}")
        return self.store.artifact(stage, version, self.outputs_of)

    def context(self, name: str, workdir: Path | None = None) -> StageContext:
        res = self.resolve(name)
        st = res.stage
        inputs = {st.inputs_as.get(up, up): self.store.artifact(up, v, self.outputs_of) for up, v in res.inputs.items()}
        extra = {sec: st.section_value(sec, self.config) for sec in st.reads}
        wd = workdir if workdir is not None else self.store.partial_dir(name, res.version)
        return StageContext(name, res.version, res.params, inputs, wd, extra, tuple(res.stage.outputs))

    def verify_upstream(self, name: str) -> None:
        """Re-hash every version ``name`` is made from (once per process each) and refuse to run on
        one whose files differ from its manifest: a damaged input would otherwise publish under the
        same version id as a clean run, with other content."""
        todo = [(up, v) for up, v in self.resolve(name).inputs.items()]
        while todo:
            stage, version = todo.pop()
            if (stage, version) in self._verified:
                continue
            art = self.store.artifact(stage, version, self.outputs_of)
            try:
                problems = art.verify()
            except ArtifactError:
                problems = []  # published before manifests held hashes: nothing to check against
            if problems:
                shown = "\n  ".join(problems[:10]) + (f"\n  ... {len(problems) - 10} more" if len(problems) > 10 else "")
                raise ArtifactError(f"{name}: its input {art.ref} is damaged, refusing to run on it:\n  {shown}\n"
                                    f"remove {art.root} and rerun to rebuild it")
            self._verified.add((stage, version))
            todo += list((art.manifest.get("inputs") or {}).items())

    def run(self, target: str, options: RunOptions = RunOptions(), upstream: bool = True) -> list[RunResult]:
        """Run ``target`` (and, with ``upstream``, its missing ancestors). Execution options
        (workers, shard, merge) apply to ``target`` only; ancestors run unsharded."""
        results = []
        if options.shard is not None or options.merge:
            # Shards of one fan-out start together: none of them may build upstream stages, or
            # they would race for them. Run the upstream stages once, before the fan-out.
            upstream = False
        names = self.ancestors(target) if upstream else [target]
        for name in names:
            opts = options if name == target else RunOptions(workers=options.workers, quiet=options.quiet)
            result = self.run_one(name, opts)
            results.append(result)
            if result.status not in ("up to date", "published"):
                break
        return results

    def run_one(self, name: str, options: RunOptions) -> RunResult:
        res = self.resolve(name)
        st = res.stage
        final = self.store.version_dir(name, res.version)
        if self.store.is_complete(name, res.version):
            self._note_up_to_date(name, res.version)
            return self._up_to_date(res)
        for up, v in res.inputs.items():
            if not self.store.is_complete(up, v):
                raise RuntimeError(f"{name}: upstream {up}@{v} is not published; run `disprcnn {up}` "
                                   "with the same profile and --set values first")
        self.verify_upstream(name)
        if st.per_item:
            return self._run_items(res, options)
        if options.shard is not None or options.merge:
            raise ValueError(f"stage {name} is not a per-item stage: --shard and --merge do not apply")
        # Idle workers keep their memory (about 1 GB each after the tiny DAG): give it back to a
        # training rather than keep it for the next per-item stage.
        WORKER_POOL.shutdown()
        with self.store.lock(name, res.version):
            if self.store.is_complete(name, res.version):
                return self._up_to_date(res)
            ctx = self.context(name)
            ctx.workdir.mkdir(parents=True, exist_ok=True)
            start = time.perf_counter()
            summary = st.run(ctx) or {}
            wall = time.perf_counter() - start
            self._publish(res, summary, wall, wall, None)
        return RunResult(name, res.version, "published", final, self._done_line(res, summary, wall), summary)

    def _note_up_to_date(self, name: str, version: str) -> None:
        """Tidy a version a kill left chunk markers in and point ``latest`` at it, where the store
        is writable: an up-to-date run on a read-only store must still succeed."""
        try:
            self.store.tidy(name, version)
            self.store.set_latest(name, version)
        except PermissionError:
            pass
        except OSError as err:
            if err.errno != errno.EROFS:
                raise

    def _up_to_date(self, res: Resolved) -> RunResult:
        name = res.stage.name
        return RunResult(name, res.version, "up to date", self.store.version_dir(name, res.version),
                         f"{name}@{res.version}: up to date")

    # -- per-item stages -------------------------------------------------------------------------

    def _chunks(self, ctx: StageContext, st: Stage) -> list[list[str]]:
        items = st.items(ctx)
        if len(set(items)) != len(items):
            raise RuntimeError(f"stage {st.name}: items() returned duplicate ids")
        size = self.chunk_size(st)
        return [items[i : i + size] for i in range(0, len(items), size)]

    def _done_chunks(self, ctx: StageContext, chunks: list[list[str]]) -> set[int]:
        done = set()
        cdir = ctx.workdir / CHUNKS_DIR
        for i, chunk in enumerate(chunks):
            marker = cdir / f"{i:05d}.json"
            if marker.is_file():
                try:
                    if json.loads(marker.read_text())["items"] == chunk:
                        done.add(i)
                except (json.JSONDecodeError, KeyError):
                    pass  # a marker from an interrupted write: redo the chunk
        return done

    def _run_items(self, res: Resolved, options: RunOptions) -> RunResult:
        name, st = res.stage.name, res.stage
        ctx = self.context(name)
        final = self.store.version_dir(name, res.version)
        start = time.perf_counter()
        if options.merge:
            return self._try_finalize(res, ctx, start, require=True)
        shard_tag = f"-shard-{options.shard[0]}-of-{options.shard[1]}" if options.shard else ""
        # Whole runs hold the version lock exclusively; shards share it and lock their own slice.
        # A shard waits out another shard's brief exclusive hold (its check whether to publish).
        sharded = options.shard is not None
        with self.store.lock(name, res.version, shared=sharded, wait=60.0 if sharded else 0.0):
            with self.store.lock(name, res.version, name=shard_tag) if shard_tag else nullcontext():
                if self.store.is_complete(name, res.version):  # another run published meanwhile
                    return self._up_to_date(res)
                ctx.workdir.mkdir(parents=True, exist_ok=True)
                chunks = self._chunks(ctx, st)
                done = self._done_chunks(ctx, chunks)
                todo = [
                    i
                    for i in range(len(chunks))
                    if i not in done and (options.shard is None or i % options.shard[1] == options.shard[0])
                ]
                n_items = sum(len(chunks[i]) for i in todo)
                resumed = f", resuming: {len(done)}/{len(chunks)} chunks already done" if done else ""
                if not options.quiet:
                    print(f"{name}@{res.version}: {n_items} items in {len(todo)} chunks{resumed}", file=sys.stderr)
                self._process_chunks(st, ctx, chunks, todo, options)
        if options.shard is not None:
            try:
                return self._try_finalize(res, ctx, start, require=False)
            except LockedError:
                return RunResult(name, res.version, "shard done", final,
                                 f"{name}@{res.version}: shard {options.shard[0]}/{options.shard[1]} done; "
                                 "another shard is still running and will publish")
        return self._try_finalize(res, ctx, start, require=True)

    def _process_chunks(self, st: Stage, ctx: StageContext, chunks: list[list[str]], todo: list[int],
                        options: RunOptions) -> None:
        bar = tqdm(total=sum(len(chunks[i]) for i in todo), desc=st.name, unit="item",
                   disable=options.quiet or not todo, file=sys.stderr)
        try:
            if options.workers <= 1 or len(todo) <= 1:
                for i in todo:
                    _run_chunk(st.process, ctx, i, chunks[i])
                    bar.update(len(chunks[i]))
                return
            # Workers spawned now (a pool starts them on demand) see single-threaded BLAS.
            saved = {k: os.environ.get(k) for k in WORKER_THREAD_VARS}
            pool = WORKER_POOL.get(options.workers)
            os.environ.update({k: "1" for k in saved})
            try:
                futures = {pool.submit(_run_chunk, st.process, ctx, i, chunks[i]): i for i in todo}
                try:
                    for fut in as_completed(futures):
                        fut.result()  # re-raise a worker's error here
                        bar.update(len(chunks[futures[fut]]))
                except BaseException:
                    # Finished chunks stay recorded; drop the queued ones and let running ones end.
                    WORKER_POOL.shutdown(cancel=True)
                    raise
            finally:
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v
        finally:
            bar.close()

    def _try_finalize(self, res: Resolved, ctx: StageContext, start: float, require: bool) -> RunResult:
        name = res.stage.name
        final = self.store.version_dir(name, res.version)
        with self.store.lock(name, res.version):
            if self.store.is_complete(name, res.version):
                return self._up_to_date(res)
            if not ctx.workdir.is_dir():
                raise RuntimeError(f"{name}@{res.version}: nothing to merge (no shard has run for this version)")
            chunks = self._chunks(ctx, res.stage)
            done = self._done_chunks(ctx, chunks)
            missing = [i for i in range(len(chunks)) if i not in done]
            if missing:
                msg = f"{name}@{res.version}: {len(missing)} of {len(chunks)} chunks not done yet (e.g. {missing[:5]})"
                if require:
                    raise RuntimeError(msg)
                return RunResult(name, res.version, "incomplete", final, msg)
            rows, work = _collect_rows(ctx, len(chunks))
            t0 = time.perf_counter()
            summary = res.stage.finalize(ctx, rows) or {}
            work += time.perf_counter() - t0
            wall = time.perf_counter() - start
            counts: dict[str, int] = {}
            for row in rows:
                status = str(row.get("status", "ok"))
                counts[status] = counts.get(status, 0) + 1
            self._publish(res, summary, wall, work, {"total": len(rows), "by_status": counts})
        return RunResult(name, res.version, "published", final, self._done_line(res, summary, wall, counts), summary)

    def _publish(self, res: Resolved, summary: dict, wall: float, work: float, items: dict | None) -> None:
        manifest = {
            "schema": MANIFEST_SCHEMA,
            "stage": res.stage.name,
            "version": res.version,
            "code_version": res.stage.code_version,
            "profile": self.config.profile,
            "params": params_to_dict(res.params),
            "inputs": res.inputs,
            "reads": res.reads,
            "fingerprint": res.fingerprint,
            "parts": res.parts,
            "read_parts": res.read_parts,
            "created": now_iso(),
            "wall_seconds": round(wall, 3),
            "work_seconds": round(work, 3),
            "machine": machine(),
            "items": items,
            "chunk_size": self.chunk_size(res.stage) if res.stage.per_item else None,
            "summary": summary,
            "status": "complete",
            "outputs": {o.name: {"pattern": o.pattern, "kind": o.kind} for o in res.stage.outputs},
        }
        self.store.publish(res.stage.name, res.version, manifest, res.stage.outputs)

    @staticmethod
    def _done_line(res: Resolved, summary: dict, wall: float, counts: dict | None = None) -> str:
        parts = [f"{res.stage.name}@{res.version}: published in {wall:.1f} s"]
        if counts:
            parts.append(", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
        headline = [f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                    for k, v in list(summary.items())[:4] if isinstance(v, (int, float, str))]
        if headline:
            parts.append(" ".join(headline))
        return "; ".join(parts)


def _collect_rows(ctx: StageContext, n_chunks: int) -> tuple[list[dict], float]:
    """The rows of every finished chunk in chunk order, and the seconds they took."""
    rows: list[dict] = []
    work = 0.0
    for i in range(n_chunks):
        record = json.loads((ctx.workdir / CHUNKS_DIR / f"{i:05d}.json").read_text())
        rows.extend(record["rows"])
        work += float(record.get("seconds", 0.0))
    return rows, work


def run_standalone(pipe: Pipeline, name: str, out_dir: Path, workers: int = 1) -> dict:
    """Run a per-item stage into ``out_dir`` outside the artifact store (e.g. ``synth-data --out``).

    ``out_dir`` must be empty, or hold an interrupted run of the same version (its chunk markers
    and ``_chunks/VERSION``), which is resumed; anything else is refused rather than mixed in.
    The markers are removed once the output is complete.
    """
    st = pipe.stage(name)
    if not st.per_item:
        raise ValueError(f"stage {name} cannot run standalone")
    version = pipe.resolve(name).version
    stamp = out_dir / CHUNKS_DIR / "VERSION"
    if out_dir.exists() and any(out_dir.iterdir()):
        found = stamp.read_text().strip() if stamp.is_file() else None
        if found != version:
            why = (f"holds an interrupted run with other parameters ({name}@{found})" if found
                   else "is not empty")
            raise RuntimeError(f"{out_dir} {why}; choose an empty folder or remove it first")
    with file_lock(out_dir / CHUNKS_DIR / ".lock", what=str(out_dir)):
        atomic_write_text(stamp, version + "\n")
        ctx = pipe.context(name, workdir=out_dir)
        chunks = pipe._chunks(ctx, st)
        done = pipe._done_chunks(ctx, chunks)
        todo = [i for i in range(len(chunks)) if i not in done]
        pipe._process_chunks(st, ctx, chunks, todo, RunOptions(workers=workers))
        rows, _ = _collect_rows(ctx, len(chunks))
        summary = st.finalize(ctx, rows) or {}
        remove_temp_files(out_dir)
    shutil.rmtree(out_dir / CHUNKS_DIR, ignore_errors=True)
    return summary
