"""The artifact store: ``artifacts/<stage>/<version>/`` directories with manifests.

Layout of one stage::

    artifacts/<stage>/
        <version>/manifest.json     a published, complete version (never modified afterwards)
        .partial-<version>/         work in progress; renamed to <version>/ when complete
            _chunks/00012.json      per-item stages: the rows of a finished chunk
        .lock-<version>             flock target; held while a run writes that version
        latest                      text file: the version the last run resolved to

A version directory exists only when complete (the rename is the commit), so a half-written
output can never pass as done.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

from fileio.atomic import atomic_write_text
from pipeline.catalog import Artifact, Output, conformance_errors, hash_files, walk_files

MANIFEST_SCHEMA = "disprcnn-manifest/2"
CHUNKS_DIR = "_chunks"


class LockedError(RuntimeError):
    """Another process is writing the same stage version."""


def version_id(
    stage: str,
    params: Mapping[str, Any],
    inputs: Mapping[str, str],
    fingerprint: str | None,
    code_version: int,
    extra: Mapping[str, Any] | None = None,
) -> str:
    """Short content hash of everything that determines a stage's output."""
    key = {
        "stage": stage,
        "params": params,
        "inputs": dict(sorted(inputs.items())),
        "fingerprint": fingerprint,
        "code_version": code_version,
    }
    if extra:
        key["reads"] = dict(sorted(extra.items()))
    canonical = json.dumps(key, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()[:12]


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


@dataclass(frozen=True)
class Store:
    root: Path

    def stage_dir(self, stage: str) -> Path:
        return self.root / stage

    def version_dir(self, stage: str, version: str) -> Path:
        return self.stage_dir(stage) / version  # as Artifact.root

    def partial_dir(self, stage: str, version: str) -> Path:
        return self.stage_dir(stage) / f".partial-{version}"

    def is_complete(self, stage: str, version: str) -> bool:
        return (self.version_dir(stage, version) / "manifest.json").is_file()

    def manifest(self, stage: str, version: str) -> dict:
        path = self.version_dir(stage, version) / "manifest.json"
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"{stage}@{version}: no published manifest at {path}") from None

    def latest(self, stage: str) -> str | None:
        path = self.stage_dir(stage) / "latest"
        return path.read_text().strip() if path.is_file() else None

    def set_latest(self, stage: str, version: str) -> None:
        """Point ``latest`` at ``version``; a no-op when it already does, so reading a complete
        store needs no write access."""
        if self.latest(stage) != version:
            atomic_write_text(self.stage_dir(stage) / "latest", version + "\n")

    def artifact(self, stage: str, version: str, outputs_of: Mapping[str, tuple[Output, ...]]) -> Artifact:
        """A read handle on a published version (``outputs_of``: every stage's declared outputs)."""
        if not self.is_complete(stage, version):
            raise FileNotFoundError(f"{stage}@{version}: no published version under {self.root}")
        return Artifact(stage, version, self.root, outputs_of)

    def stages(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and not p.name.startswith("."))

    def versions(self, stage: str) -> list[str]:
        """Published versions, oldest first."""
        sdir = self.stage_dir(stage)
        if not sdir.is_dir():
            return []
        found = [p for p in sdir.iterdir() if p.is_dir() and (p / "manifest.json").is_file()]
        return [p.name for p in sorted(found, key=lambda p: self.manifest(stage, p.name).get("created", ""))]

    def resolve(self, ref: str) -> tuple[str, str]:
        """``STAGE`` (its latest) or ``STAGE@VERSION`` (a unique prefix is enough)."""
        stage, _, version = ref.partition("@")
        if not version:
            latest = self.latest(stage)
            if latest is None:
                raise FileNotFoundError(f"stage {stage!r} has no published version under {self.root}")
            return stage, latest
        matches = [v for v in self.versions(stage) if v.startswith(version)]
        if len(matches) != 1:
            known = ", ".join(self.versions(stage)) or "none"
            what = "no" if not matches else "an ambiguous"
            raise FileNotFoundError(f"{what} version {version!r} of stage {stage!r} (published: {known})")
        return stage, matches[0]

    @contextlib.contextmanager
    def lock(self, stage: str, version: str, shared: bool = False, name: str = "",
             wait: float = 0.0) -> Iterator[None]:
        """flock on a per-version lock file; the kernel releases it if the process is killed.

        ``wait`` seconds are spent retrying before giving up (shards wait out another shard's
        brief exclusive hold while it checks whether it can publish).
        """
        path = self.stage_dir(stage) / f".lock-{version}{name}"
        with file_lock(path, shared=shared, wait=wait, what=f"{stage}@{version}"):
            yield

    def publish(self, stage: str, version: str, manifest: dict, outputs: Sequence[Output]) -> Path:
        """Check the partial directory against the stage's declared ``outputs``, record every
        file's sha256 in the manifest, and rename the directory into place.

        Temp files of writers killed mid-write (``.<name>.*.tmp``) are removed first, so they never
        become part of a version. An undeclared file or a missing required output refuses the
        publish (the partial stays, for a look). Chunk markers are removed only after the rename,
        so a kill at any point either leaves a resumable partial or a complete version.
        """
        partial = self.partial_dir(stage, version)
        remove_temp_files(partial)
        relpaths = walk_files(partial, skip=(CHUNKS_DIR,))
        errors = conformance_errors(outputs, relpaths)
        if errors:
            shown = "; ".join(errors[:8]) + (f"; ... {len(errors) - 8} more" if len(errors) > 8 else "")
            raise RuntimeError(f"{stage}@{version}: not published, its files do not match the stage's declared "
                               f"outputs: {shown} (in {partial})")
        manifest = dict(manifest)
        entries = hash_files(partial, relpaths)
        manifest["files"] = {"total_bytes": sum(e["bytes"] for e in entries.values()), "entries": entries}
        atomic_write_json(partial / "manifest.json", manifest)
        final = self.version_dir(stage, version)
        os.replace(partial, final)
        shutil.rmtree(final / CHUNKS_DIR, ignore_errors=True)
        self.set_latest(stage, version)
        return final

    def tidy(self, stage: str, version: str) -> None:
        """Remove chunk markers a kill right after publishing left in a complete version."""
        shutil.rmtree(self.version_dir(stage, version) / CHUNKS_DIR, ignore_errors=True)


@contextlib.contextmanager
def file_lock(path: Path, shared: bool = False, wait: float = 0.0, what: str = "") -> Iterator[None]:
    """flock on ``path``, retried for ``wait`` seconds; LockedError naming ``what`` if it stays taken."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as fh:
        mode = fcntl.LOCK_SH if shared else fcntl.LOCK_EX
        deadline = time.monotonic() + wait
        while True:
            try:
                fcntl.flock(fh.fileno(), mode | fcntl.LOCK_NB)
                break
            except OSError as err:
                if err.errno not in (errno.EAGAIN, errno.EACCES):
                    raise
                if time.monotonic() >= deadline:
                    raise LockedError(f"{what or path} is being written by another run (lock {path}); "
                                      "wait for it or stop it") from None
                time.sleep(0.05)
        yield


def remove_temp_files(root: Path) -> int:
    """Delete atomic-writer leftovers (``.<name>.<...>.tmp``) below ``root``; returns how many."""
    n = 0
    for path in root.rglob(".*.tmp"):
        if path.is_file():
            path.unlink()
            n += 1
    return n


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")
