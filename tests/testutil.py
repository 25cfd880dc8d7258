"""Small helpers shared by tests (importable because pytest puts tests/ on sys.path)."""
from __future__ import annotations

import hashlib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def tree_digest(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root`` except manifests (which hold times)."""
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != "manifest.json"}


def run_to(pipe, target: str, **options) -> None:
    """Run ``target`` and what it needs (quietly); every stage must end published or up to date."""
    from pipeline.runner import RunOptions

    for r in pipe.run(target, RunOptions(quiet=True, **options)):
        assert r.status in ("published", "up to date"), r.message
