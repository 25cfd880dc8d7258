"""The import graph points one way: each package imports only the layers below it, and no stage
module imports another (checked by parsing every module). Module-level imports are the rule, but
stages and readers import torch and the network modules inside the functions that compute with
them, so that the CLI and the data stages start without torch (tests/disprcnn/test_cli.py)."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Each package and the project packages it may import (itself always).
ALLOWED = {
    "fileio": set(),
    "kitti": {"fileio"},
    "synthetic": {"fileio", "kitti"},
    "shape_prior": {"fileio", "kitti", "synthetic"},
    "networks": {"fileio", "kitti"},
    "viz": {"fileio", "kitti", "synthetic", "shape_prior"},
    "pipeline": {"fileio"},
    "readers": {"fileio", "kitti", "synthetic", "shape_prior", "networks", "viz", "pipeline"},
    "stages": {"fileio", "kitti", "synthetic", "shape_prior", "networks", "viz", "pipeline", "readers"},
    "disprcnn": {"fileio", "kitti", "synthetic", "shape_prior", "networks", "viz", "pipeline", "readers", "stages"},
}
# Stage modules share through declared outputs and the readers package; only the registry
# (stages/__init__.py) names stage modules.


def _modules() -> list[Path]:
    return sorted(p for pkg in ALLOWED for p in (ROOT / pkg).rglob("*.py"))


def _imports(path: Path, project_only: bool = True) -> list[tuple[str, bool]]:
    """(imported module, at module level) for every project import in ``path`` (every import with
    ``project_only=False``)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    top = {id(node) for node in tree.body}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, id(node) in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [f"{node.module}.{a.name}" for a in node.names]
            found += [(n, id(node) in top) for n in names]
    return [(name, level) for name, level in found if not project_only or name.split(".")[0] in ALLOWED]


@pytest.mark.parametrize("path", _modules(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_imports_point_down(path: Path) -> None:
    package = path.relative_to(ROOT).parts[0]
    for name, _ in _imports(path):
        target = name.split(".")[0]
        assert target == package or target in ALLOWED[package], f"{path}: {package} must not import {name}"


@pytest.mark.parametrize("path", sorted((ROOT / "stages").glob("*.py")), ids=lambda p: p.name)
def test_no_stage_module_imports_another(path: Path) -> None:
    if path.stem == "__init__":
        return
    for name, _ in _imports(path):
        assert name.split(".")[0] != "stages", f"{path.name} imports {name}"


def test_the_checker_sees_a_violation(tmp_path: Path) -> None:
    bad = tmp_path / "m.py"
    bad.write_text("from stages.fit_shapes import STAGE\n\ndef f():\n    import kitti.formats\n")
    assert _imports(bad) == [("stages.fit_shapes.STAGE", True), ("kitti.formats", False)]


def _module_level_closure(module: str) -> tuple[set[str], set[str]]:
    """(project modules, other top-level packages) that importing ``module`` runs: its module-level
    imports, followed through the project's modules (and their packages' ``__init__``)."""
    seen, others, todo = set(), set(), [module]
    while todo:
        name = todo.pop()
        parts = name.split(".")
        # "pkg.mod.Symbol" names the module "pkg.mod": the longest prefix that is a module or a package
        for k in range(len(parts), 0, -1):
            path = ROOT.joinpath(*parts[:k]).with_suffix(".py")
            if not path.is_file():
                path = ROOT.joinpath(*parts[:k], "__init__.py")
            if path.is_file():
                break
        else:
            continue
        mod = ".".join(parts[:k])
        if mod in seen:
            continue
        seen.add(mod)
        todo.extend(".".join(parts[:j]) for j in range(1, k))  # importing pkg.mod runs pkg/__init__ first
        for n, at_module_level in _imports(path, project_only=False):
            if not at_module_level:
                continue
            if n.split(".")[0] in ALLOWED:
                todo.append(n)
            else:
                others.add(n.split(".")[0])
    return seen, others


def test_training_ranks_start_without_torchvision() -> None:
    """A torchrun rank or passive child runs ``python -m networks.tasks``: importing it must not
    import torchvision at module level (about 3 s of each start on 2 cores, torch._dynamo through
    torchvision.ops); the stereo detector's modules are imported where its task needs them."""
    modules, others = _module_level_closure("networks.tasks")
    assert {"networks.tasks", "networks.idispnet", "networks.roi_align", "networks.box3d"} <= modules
    assert "torch" in others and "torchvision" not in others, sorted(modules)
    # the checker sees torchvision where it is imported at module level
    assert "torchvision" in _module_level_closure("networks.smrcnn")[1]
