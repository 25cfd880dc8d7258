"""``disprcnn compare-stores A B``: are two artifact stores the same, stage by stage?

For a refactor that must not change behaviour: every file of each stage's latest version is compared
by sha256 (manifests aside, they hold times); a Parquet table that differs is compared again without
its timing columns (no two runs share them), and an absolute path recorded in ``dataset.json`` is
reported as such. Version ids may differ between the stores: the stages are matched by name.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from pipeline.catalog import hash_files
from pipeline.store import Store

TIMING_COLUMNS = ("seconds", "fit_seconds", "wall_seconds", "seconds_per_item", "samples_per_second")
# Recorded with each version but not content: the upstream version ids a table names.
ID_COLUMNS = ("version",)
# What a checkpoint records of its run rather than of its weights.
CHECKPOINT_RUN_KEYS = ("seconds", "log")


@dataclass
class StageComparison:
    stage: str
    versions: tuple[str, str]
    files: int = 0
    identical: int = 0
    only_in_one: list[str] = field(default_factory=list)
    notes: dict[str, str] = field(default_factory=dict)  # file -> how it differs

    @property
    def equal(self) -> bool:
        """Identical but for timing columns and recorded absolute paths."""
        return not self.only_in_one and all(n.startswith("equal") for n in self.notes.values())


def _digests(root: Path) -> dict[str, str]:
    return {rel: entry["sha256"] for rel, entry in hash_files(root).items()}


def _tables_equal(ta: pa.Table, tb: pa.Table) -> bool:
    """Column by column, NaN equal to NaN (a validation column is NaN on steps without one)."""
    if ta.schema != tb.schema:
        return False
    for name in ta.column_names:
        x, y = ta[name], tb[name]
        if pa.types.is_floating(x.type):
            if not np.array_equal(x.to_numpy(zero_copy_only=False), y.to_numpy(zero_copy_only=False), equal_nan=True):
                return False
        elif x.to_pylist() != y.to_pylist():
            return False
    return True


def _equal(x: Any, y: Any) -> bool:
    if torch.is_tensor(x) or torch.is_tensor(y):
        return torch.is_tensor(x) and torch.is_tensor(y) and torch.equal(x, y)
    if isinstance(x, dict) and isinstance(y, dict):
        return x.keys() == y.keys() and all(_equal(x[k], y[k]) for k in x)
    if isinstance(x, (list, tuple)) and isinstance(y, (list, tuple)):
        return len(x) == len(y) and all(_equal(u, v) for u, v in zip(x, y))
    return x == y


def _why(a: Path, b: Path, rel: str) -> str:
    if rel.endswith(".parquet"):
        ta, tb = pq.read_table(a), pq.read_table(b)
        # (and any *_seconds column: predict-2d times each part of its network)
        skip = [c for c in ta.column_names if c in TIMING_COLUMNS + ID_COLUMNS or c.endswith("_seconds")]
        if _tables_equal(ta.drop(skip), tb.drop(skip) if set(skip) <= set(tb.column_names) else tb):
            return f"equal without {', '.join(skip)}" if skip else "equal (NaN = NaN)"
        return "differs"
    if rel.endswith(".pt"):
        ca, cb = (torch.load(p, map_location="cpu", weights_only=False) for p in (a, b))
        keep = lambda c: {k: v for k, v in c.items() if k not in CHECKPOINT_RUN_KEYS}  # noqa: E731
        if isinstance(ca, dict) and isinstance(cb, dict) and _equal(keep(ca), keep(cb)):
            return "equal but its run's timings (" + ", ".join(k for k in CHECKPOINT_RUN_KEYS if k in ca) + ")"
        return "differs"
    if rel == "dataset.json":
        ja, jb = json.loads(a.read_text()), json.loads(b.read_text())
        if {k: v for k, v in ja.items() if k != "root"} == {k: v for k, v in jb.items() if k != "root"}:
            return "equal but the absolute root path"
    return "differs"


def compare_stores(a: Store, b: Store) -> list[StageComparison]:
    """Each stage both stores hold, its latest version in each compared file by file."""
    out = []
    for stage in sorted(set(a.stages()) & set(b.stages())):
        va, vb = a.latest(stage), b.latest(stage)
        if va is None or vb is None or not a.is_complete(stage, va) or not b.is_complete(stage, vb):
            continue
        ra, rb = a.version_dir(stage, va), b.version_dir(stage, vb)
        da, db = _digests(ra), _digests(rb)
        cmp = StageComparison(stage, (va, vb), files=len(da))
        cmp.only_in_one = sorted(set(da) ^ set(db))
        for rel in sorted(set(da) & set(db)):
            if da[rel] == db[rel]:
                cmp.identical += 1
            else:
                cmp.notes[rel] = _why(ra / rel, rb / rel, rel)
        out.append(cmp)
    return out


def format_comparison(results: list[StageComparison]) -> str:
    lines = []
    for c in results:
        verdict = "same" if c.equal else "DIFFERENT"
        lines.append(f"{c.stage} ({c.versions[0]} ~ {c.versions[1]}): {verdict}, {c.identical} of {c.files} files "
                     "byte-identical")
        lines += [f"    {rel}: {why}" for rel, why in c.notes.items()]
        lines += [f"    only in one store: {rel}" for rel in c.only_in_one[:10]]
    return "\n".join(lines)
