"""Human-readable views of the artifact store: ``artifacts``, ``inspect`` and ``diff``."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline.catalog import Artifact
from pipeline.store import Store


def _fmt(value: Any, precise: bool = False) -> str:
    if isinstance(value, float) and not precise:
        return f"{value:.4g}"
    if isinstance(value, (dict, list)):
        return json.dumps(value)
    return str(value)


def _headline(summary: dict, n: int = 4) -> str:
    scalars = [(k, v) for k, v in summary.items() if isinstance(v, (int, float, str)) and not isinstance(v, bool)]
    return " ".join(f"{k}={_fmt(v)}" for k, v in scalars[:n])


def list_artifacts(store: Store) -> str:
    lines = []
    for stage in store.stages():
        latest = store.latest(stage)
        versions = store.versions(stage)
        partials = sorted(p.name[len(".partial-"):] for p in store.stage_dir(stage).glob(".partial-*"))
        if not versions and not partials:
            continue
        lines.append(f"{stage}")
        for v in versions:
            m = store.manifest(stage, v)
            mark = "*" if v == latest else " "
            lines.append(f"  {mark} {v}  {m.get('status', '?'):<9} {m.get('created', '')}  "
                         f"{m.get('wall_seconds', 0):>8.1f} s  {_headline(m.get('summary', {}))}")
        for v in partials:
            lines.append(f"    {v}  partial   (interrupted or running; rerun the stage to resume)")
    return "\n".join(lines) if lines else f"no artifacts under {store.root}"


def table_summary(path: Path, root: Path) -> list[str]:
    table = pq.read_table(path)
    lines = [f"table {path.relative_to(root)}: {table.num_rows} rows"]
    for name, col in zip(table.column_names, table.columns):
        typ = col.type
        desc = f"    {name:<28} {str(typ):<14}"
        nulls = col.null_count
        if pa.types.is_integer(typ) or pa.types.is_floating(typ):
            valid = pc.drop_null(col)
            if len(valid):
                arr = valid.to_numpy().astype(float)
                finite = arr[np.isfinite(arr)]
                if len(finite):
                    desc += f" min {finite.min():.4g}  mean {finite.mean():.4g}  max {finite.max():.4g}"
                if len(finite) < len(arr):
                    desc += f"  non-finite {len(arr) - len(finite)}"
        elif pa.types.is_string(typ) or pa.types.is_large_string(typ) or pa.types.is_dictionary(typ):
            counts = pc.value_counts(col.combine_chunks().cast(pa.string()) if pa.types.is_dictionary(typ) else col)
            pairs = sorted(((c["values"].as_py(), c["counts"].as_py()) for c in counts), key=lambda t: -t[1])
            shown = ", ".join(f"{v}: {c}" for v, c in pairs[:5])
            desc += f" {len(pairs)} distinct ({shown}{', ...' if len(pairs) > 5 else ''})"
        if nulls:
            desc += f"  nulls {nulls}"
        lines.append(desc)
    return lines


def _file_groups(files: dict) -> tuple[dict[str, int], dict[str, dict[str, int]]]:
    """Top-level files with their sizes and folders with file counts and bytes, from a manifest's
    per-file entries."""
    top: dict[str, int] = {}
    dirs: dict[str, dict[str, int]] = {}
    for rel, entry in (files.get("entries") or {}).items():
        folder, _, name = rel.rpartition("/")
        if not folder:
            top[name] = entry["bytes"]
        else:
            d = dirs.setdefault(folder, {"files": 0, "bytes": 0})
            d["files"] += 1
            d["bytes"] += entry["bytes"]
    return top, dict(sorted(dirs.items()))


def inspect_version(artifact: Artifact) -> str:
    root, stage, version = artifact.root, artifact.stage, artifact.version
    m = artifact.manifest
    lines = [f"{stage}@{version}  ({m.get('status')}, created {m.get('created')}, profile {m.get('profile')})",
             f"  path: {root}",
             f"  wall {m.get('wall_seconds')} s, work {m.get('work_seconds')} s, code version {m.get('code_version')}"]
    if m.get("inputs"):
        lines.append("  inputs: " + ", ".join(f"{k}@{v}" for k, v in m["inputs"].items()))
    if m.get("fingerprint"):
        lines.append(f"  external input fingerprint: {m['fingerprint']}")
    lines.append("  params:")
    lines += [f"    {k} = {_fmt(v, precise=True)}" for k, v in m.get("params", {}).items()]
    for sec, values in (m.get("reads") or {}).items():
        lines += [f"    ({sec}) {k} = {_fmt(v)}" for k, v in values.items()]
    if m.get("items"):
        lines.append(f"  items: {m['items']['total']} ({_fmt(m['items']['by_status'])}), chunk size: {m.get('chunk_size')}")
    if m.get("summary"):
        lines.append("  summary:")
        lines += [f"    {k}: {_fmt(v)}" for k, v in m["summary"].items()]
    files = m.get("files", {})
    top, dirs = _file_groups(files)
    lines.append(f"  files: {files.get('total_bytes', 0) / 1e6:.1f} MB (sha256 of each in the manifest; "
                 f"`disprcnn verify {artifact.ref}` checks them)")
    for name, size in top.items():
        lines.append(f"    {name}  {size / 1e3:.1f} kB")
    for name, entry in dirs.items():
        lines.append(f"    {name}/  {entry['files']} files, {entry['bytes'] / 1e6:.1f} MB")
    for out in artifact.outputs_of.get(stage, ()):
        if out.per_item or out.folder or not artifact.has(out.name):
            continue
        if out.kind == "table":
            lines += ["  " + s for s in artifact.read(out.name, None, lambda p: table_summary(p, root))]
        elif out.kind == "npz":
            data = artifact.npz(out.name)
            lines.append(f"  arrays {out.pattern}: " + ", ".join(f"{k} {v.dtype}{list(v.shape)}" for k, v in data.items()))
    if any(o.name == "report_md" for o in artifact.outputs_of.get(stage, ())) and artifact.has("report_md"):
        lines += ["", artifact.text("report_md").rstrip()]  # a stage's report, shown as written
    return "\n".join(lines)


def write_preview(artifact: Artifact, png: Path, item: str | None = None, instance: str | None = None) -> Path:
    from stages import STAGES

    by_name = {st.name: st for st in STAGES}
    st = by_name.get(artifact.stage)
    if st is None or st.preview is None:
        raise ValueError(f"stage {artifact.stage!r} defines no PNG preview")
    png.parent.mkdir(parents=True, exist_ok=True)
    st.preview(artifact, png, item=item, instance=instance)
    return png


def _flat(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def diff_versions(store: Store, a: tuple[str, str], b: tuple[str, str]) -> str:
    ma, mb = store.manifest(*a), store.manifest(*b)
    lines = [f"--- {a[0]}@{a[1]}", f"+++ {b[0]}@{b[1]}"]

    def section(title: str, da: dict, db: dict, numeric: bool = False) -> None:
        precise = not numeric  # params exactly as written; metrics to 4 significant digits
        fa, fb = _flat(da or {}), _flat(db or {})
        changed = [k for k in sorted(set(fa) | set(fb)) if fa.get(k) != fb.get(k)]
        lines.append(f"{title}: {'no differences' if not changed else ''}".rstrip())
        for k in changed:
            va, vb = fa.get(k, "(absent)"), fb.get(k, "(absent)")
            extra = ""
            if numeric and isinstance(va, (int, float)) and isinstance(vb, (int, float)) and not isinstance(va, bool):
                extra = f"   (delta {vb - va:+.4g})"
            lines.append(f"  {k}: {_fmt(va, precise)} -> {_fmt(vb, precise)}{extra}")

    section("params", ma.get("params", {}), mb.get("params", {}))
    section("reads", ma.get("reads", {}), mb.get("reads", {}))
    section("inputs", ma.get("inputs", {}), mb.get("inputs", {}))
    section("code_version", {"code_version": ma.get("code_version")}, {"code_version": mb.get("code_version")})
    section("fingerprint", {"fingerprint": ma.get("fingerprint")}, {"fingerprint": mb.get("fingerprint")})
    section("summary", ma.get("summary", {}), mb.get("summary", {}), numeric=True)
    return "\n".join(lines)
