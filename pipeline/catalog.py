"""The artifact catalog: what each stage declares it writes, and read handles on published versions.

A stage declares its outputs (``Output``): a name, a path pattern inside its version directory and
a kind. A pattern holding ``{item}`` is a file per item (an image id, a model id); a pattern ending
in ``/`` is a folder whose files the stage manages itself (a checkpoint folder). The runner refuses
to publish a version holding an undeclared file or missing a required output, and records a sha256
per file in the manifest.

Downstream code never builds a path from a version directory: it reads through an ``Artifact``
(``ctx.inputs["fit-shapes"].rows("instances")``, ``.npz("pseudo_gt", image_id)``), which names the
file in every error, and reaches the versions it was made from with ``.input("dataset")``.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence, TypeVar

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

OUTPUT_KINDS = ("table", "npz", "png", "json", "text", "kitti", "binary", "mesh", "checkpoints")
ITEM = "{item}"
HASH_CHUNK = 1 << 20

T = TypeVar("T")


class ArtifactError(RuntimeError):
    """An artifact file could not be read, or does not hold what its manifest recorded."""


class MissingArtifactError(ArtifactError, FileNotFoundError):
    """A declared output that this version does not hold (e.g. a frame whose status says why)."""


@dataclass(frozen=True)
class Output:
    """One declared output of a stage.

    ``pattern``: a path relative to the version directory; ``{item}`` stands for one path
    component (a file per item), a trailing ``/`` for a folder the stage fills as it likes.
    ``required``: a whole-stage output that every published version holds.
    """

    name: str
    pattern: str
    kind: str
    required: bool = True
    description: str = ""

    def __post_init__(self) -> None:
        if self.kind not in OUTPUT_KINDS:
            raise ValueError(f"output {self.name!r}: kind {self.kind!r} is not one of {', '.join(OUTPUT_KINDS)}")
        if self.pattern.startswith("/") or ".." in Path(self.pattern).parts or not self.pattern.strip("/"):
            raise ValueError(f"output {self.name!r}: pattern {self.pattern!r} must be a relative path inside the version")
        if self.pattern.count(ITEM) > 1 or (self.per_item and self.folder):
            raise ValueError(f"output {self.name!r}: pattern {self.pattern!r} may hold one {ITEM} and no trailing /")

    @property
    def per_item(self) -> bool:
        return ITEM in self.pattern

    @property
    def folder(self) -> bool:
        return self.pattern.endswith("/")

    @functools.cached_property
    def _regex(self) -> re.Pattern:
        if self.folder:
            return re.compile(re.escape(self.pattern) + r".+")
        head, _, tail = self.pattern.partition(ITEM)
        return re.compile(re.escape(head) + (r"(?P<item>[^/]+)" + re.escape(tail) if self.per_item else ""))

    def matches(self, relpath: str) -> bool:
        return self._regex.fullmatch(relpath) is not None

    def item_of(self, relpath: str) -> str | None:
        m = self._regex.fullmatch(relpath)
        return m.group("item") if m and self.per_item else None

    def relpath(self, item: str | None = None) -> str:
        if self.per_item:
            if not item or "/" in item or item in (".", ".."):
                raise ValueError(f"output {self.name!r} is a file per item: give an item id, got {item!r}")
            return self.pattern.replace(ITEM, item)
        if item is not None:
            raise ValueError(f"output {self.name!r} is one file, not a file per item")
        return self.pattern.rstrip("/")


def check_outputs(stage: str, outputs: Sequence[Output]) -> None:
    """Names unique, and no file claimed by two outputs' fixed paths."""
    names = [o.name for o in outputs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"stage {stage}: outputs declared twice: {dup}")
    fixed = [o for o in outputs if not o.per_item and not o.folder]
    for o in fixed:
        for other in outputs:
            if other is not o and other.matches(o.pattern):
                raise ValueError(f"stage {stage}: outputs {o.name!r} and {other.name!r} both claim {o.pattern}")


def sha256_file(path: Path) -> str:
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def walk_files(root: Path, skip: Iterable[str] = ()) -> list[str]:
    """Every file below ``root`` as a sorted POSIX relative path; top-level names in ``skip`` and
    the manifest are left out."""
    skip = set(skip) | {"manifest.json"}
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        rel = Path(dirpath).relative_to(root)
        if rel == Path("."):
            dirnames[:] = [d for d in dirnames if d not in skip]
            filenames = [f for f in filenames if f not in skip]
        found += [(rel / f).as_posix() for f in filenames]
    return sorted(found)


def hash_files(root: Path, relpaths: Iterable[str] | None = None) -> dict[str, dict[str, Any]]:
    """``{relpath: {"bytes": n, "sha256": hex}}`` for ``relpaths`` below ``root`` (default: every file
    ``walk_files`` lists)."""
    rels = walk_files(root) if relpaths is None else relpaths
    return {rel: {"bytes": (root / rel).stat().st_size, "sha256": sha256_file(root / rel)} for rel in rels}


def conformance_errors(outputs: Sequence[Output], relpaths: Iterable[str]) -> list[str]:
    """What keeps a work directory from publishing: undeclared files, missing required outputs."""
    relpaths = list(relpaths)
    errors = [f"undeclared file {rel}" for rel in relpaths if not any(o.matches(rel) for o in outputs)]
    for o in outputs:
        if o.required and not o.per_item and not any(o.matches(rel) for rel in relpaths):
            errors.append(f"missing declared output {o.name!r} ({o.pattern})")
    return errors


def verify_files(root: Path, recorded: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Each file that differs from the manifest's record: changed, missing or not recorded."""
    problems = []
    present = set(walk_files(root))
    for rel, entry in sorted(recorded.items()):
        path = root / rel
        if rel not in present:
            problems.append(f"{path}: missing")
        elif path.stat().st_size != entry["bytes"]:
            problems.append(f"{path}: {path.stat().st_size} bytes, the manifest recorded {entry['bytes']}")
        elif sha256_file(path) != entry["sha256"]:
            problems.append(f"{path}: content differs from the manifest's sha256")
    problems += [f"{root / rel}: not in the manifest" for rel in sorted(present - set(recorded))]
    return problems


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


# What a damaged file raises while it is parsed (zip CRC, Parquet pages, JSON, PNG decoding).
READ_ERRORS = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error, pa.ArrowException,
               json.JSONDecodeError)


@dataclass(frozen=True)
class Artifact:
    """A read handle on one published stage version: its declared outputs, nothing else.

    ``outputs_of`` maps every stage to its declared outputs, so ``input()`` can hand out handles on
    the versions this one was made from. Picklable (per-item stages ship it to worker processes).
    """

    stage: str
    version: str
    store_root: Path
    outputs_of: Mapping[str, tuple[Output, ...]]

    @property
    def root(self) -> Path:
        """The version directory (``<store>/<stage>/<version>``, the store's layout)."""
        return self.store_root / self.stage / self.version

    @property
    def ref(self) -> str:
        return f"{self.stage}@{self.version}"

    @functools.cached_property
    def manifest(self) -> dict:
        return self._parse(self.root / "manifest.json", "manifest", lambda p: json.loads(p.read_text()))

    @property
    def summary(self) -> dict:
        return self.manifest.get("summary") or {}

    def output(self, name: str) -> Output:
        for o in self.outputs_of.get(self.stage, ()):
            if o.name == name:
                return o
        known = ", ".join(o.name for o in self.outputs_of.get(self.stage, ())) or "none"
        raise KeyError(f"stage {self.stage} declares no output {name!r} (declared: {known})")

    def path(self, name: str, item: str | None = None) -> Path:
        """Where a declared output lives (it may be absent: see ``has``)."""
        return self.root / self.output(name).relpath(item)

    def has(self, name: str, item: str | None = None) -> bool:
        return self.path(name, item).exists()

    def items(self, name: str) -> list[str]:
        """The item ids a per-item output holds, sorted."""
        out = self.output(name)
        if not out.per_item:
            raise ValueError(f"output {name!r} of {self.stage} is not a file per item")
        base = self.root / out.pattern.partition(ITEM)[0].rpartition("/")[0]  # the folder the items are in
        rels = [(p.relative_to(self.root)).as_posix() for p in base.rglob("*") if p.is_file()] if base.is_dir() else []
        return sorted(i for i in (out.item_of(r) for r in rels) if i is not None)

    def input(self, stage: str) -> "Artifact":
        """The version of ``stage`` this one was made from (an upstream of it)."""
        inputs = self.manifest.get("inputs") or {}
        if stage not in inputs:
            raise KeyError(f"{self.ref} was not made from stage {stage!r} (its inputs: {', '.join(inputs) or 'none'})")
        return Artifact(stage, inputs[stage], self.store_root, self.outputs_of)

    # -- readers: each names the file it failed on ------------------------------------------------

    def read(self, name: str, item: str | None, reader: Callable[[Path], T]) -> T:
        """``reader(path)`` on a declared output, with any failure turned into an ArtifactError
        (MissingArtifactError when the file is absent) that names the file."""
        return self._parse(self.path(name, item), name, reader)

    def _parse(self, path: Path, what: str, reader: Callable[[Path], T]) -> T:
        if not path.exists():
            raise MissingArtifactError(f"{path}: no such file ({what} of {self.ref})")
        try:
            return reader(path)
        except READ_ERRORS as err:
            raise ArtifactError(f"{path}: unreadable ({type(err).__name__}: {err}); "
                                f"`disprcnn verify {self.ref}` checks the version's files") from err

    def table(self, name: str, columns: Sequence[str] | None = None, filters: Any = None) -> pa.Table:
        return self.read(name, None, lambda p: pq.read_table(p, columns=columns, filters=filters))

    def rows(self, name: str, columns: Sequence[str] | None = None, filters: Any = None) -> list[dict]:
        return self.table(name, columns, filters).to_pylist()

    def npz(self, name: str, item: str | None = None) -> dict[str, np.ndarray]:
        """Every array of an NPZ output, loaded (so a bad CRC surfaces here, not later)."""
        return self.read(name, item, _read_npz)

    def json(self, name: str) -> Any:
        return self.read(name, None, lambda p: json.loads(p.read_text()))

    def text(self, name: str, item: str | None = None) -> str:
        return self.read(name, item, lambda p: p.read_text())

    def folder(self, name: str) -> Path:
        """A folder output, for readers that take a directory (checkpoints, a KITTI layout)."""
        if not self.output(name).folder:
            raise ValueError(f"output {name!r} of {self.stage} is not a folder")
        return self.path(name)

    def kitti_root(self) -> Path:
        """The version directory, for a stage whose outputs (kind ``kitti``) form a KITTI object
        layout rooted there: KITTI readers take that root."""
        if not any(o.kind == "kitti" for o in self.outputs_of.get(self.stage, ())):
            raise ValueError(f"stage {self.stage} writes no KITTI layout")
        return self.root

    def verify(self) -> list[str]:
        """Each file of this version that differs from its manifest (empty: intact)."""
        files = self.manifest.get("files") or {}
        if "entries" not in files:
            raise ArtifactError(f"{self.ref}: its manifest records no file hashes (published by an older "
                                "version of the pipeline); rerun the stage in a fresh store to verify it")
        return verify_files(self.root, files["entries"])
