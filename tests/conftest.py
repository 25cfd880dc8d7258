"""Shared fixtures: one tiny-profile run of the data stages and one of the whole DAG, for the session."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from disprcnn.fixtures import FIXTURES_ENV, kitti_fixtures
from pipeline.config import load_config
from pipeline.runner import Pipeline, RunOptions
from pipeline.store import Store

FIXTURES = kitti_fixtures()

# The tests' many short trainings run in the test's process (and in the CLI processes it starts):
# a fresh child per training would add seconds of imports to each. tests/networks/test_launch.py
# covers the child (the default outside the tests).
os.environ.setdefault("DISPRCNN_TRAIN_PROCESS", "same")


def missing_fixtures(reason: str) -> None:
    """Skip a test whose real KITTI frames are absent; under CI (``CI=true``) fail instead, so a
    checkout without them cannot pass as green."""
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{reason} (CI=true: fixtures are required; set {FIXTURES_ENV})", pytrace=False)
    pytest.skip(reason)


def tiny_pipeline(artifacts: Path, overrides: tuple[str, ...] = ()) -> Pipeline:
    from stages import SCHEMA, STAGES

    return Pipeline(STAGES, load_config("tiny", overrides, SCHEMA), Store(artifacts))


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Pipeline:
    """The tiny profile's synth-data and dataset stages, run once (2 workers, as `make` does)."""
    pipe = tiny_pipeline(tmp_path_factory.mktemp("artifacts"))
    results = pipe.run("dataset", RunOptions(workers=2, quiet=True))
    assert [r.status for r in results] == ["published", "published"]
    return pipe


@pytest.fixture(scope="session")
def tiny_synth_root(tiny_run: Pipeline) -> Path:
    return tiny_run.store.version_dir("synth-data", tiny_run.resolve("synth-data").version)


@pytest.fixture(scope="session")
def kitti_fixtures() -> Path:
    if not (FIXTURES / "training").is_dir():
        missing_fixtures(f"real KITTI fixtures not found at {FIXTURES}")
    return FIXTURES


@pytest.fixture(scope="session")
def tiny_dag(tiny_run: Pipeline, tmp_path_factory: pytest.TempPathFactory) -> Pipeline:
    """The whole tiny DAG (synth-data to every sink, the profile's pob variant), run once for the
    session on a copy of ``tiny_run``'s store. Tests read it; a test that adds or changes versions
    works on a copy (``store_copy``, ``dag_copy``)."""
    root = tmp_path_factory.mktemp("dag") / "artifacts"
    shutil.copytree(tiny_run.store.root, root, symlinks=True)
    pipe = tiny_pipeline(root)
    from stages import STAGES

    upstream = {u for st in STAGES for u in st.upstream_for(pipe.config)}
    for sink in [st.name for st in STAGES if st.name not in upstream]:
        results = pipe.run(sink, RunOptions(workers=2, quiet=True))
        assert all(r.status in ("published", "up to date") for r in results), [r.message for r in results]
    return pipe


# Two ranks of one thread each: what the torchrun tests train with.
TORCHRUN_SETTINGS = ("training.nproc=2", "training.threads=1")


@pytest.fixture(scope="session")
def idisp_torchrun(tiny_dag: Pipeline, tmp_path_factory: pytest.TempPathFactory) -> Pipeline:
    """train-idisp trained again by the stage's own ``torchrun`` (``TORCHRUN_SETTINGS``) on a copy of
    the session's tiny DAG, once for the session: the torchrun test of train-idisp reads it, and the
    multinode job's test compares its external ranks' weights against it."""
    root = tmp_path_factory.mktemp("torchrun") / "artifacts"
    shutil.copytree(tiny_dag.store.root, root, symlinks=True)
    shutil.rmtree(root / "train-idisp")
    pipe = tiny_pipeline(root, TORCHRUN_SETTINGS)
    result = pipe.run("train-idisp", RunOptions(quiet=True))[-1]
    assert result.status == "published", result.message
    return pipe


@pytest.fixture(scope="module")
def store_copy(tiny_dag: Pipeline, tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest) -> Path:
    """A private copy of the session's tiny DAG store, so a test module's new versions stay in it."""
    root = tmp_path_factory.mktemp(request.module.__name__.rsplit(".", 1)[-1]) / "artifacts"
    shutil.copytree(tiny_dag.store.root, root, symlinks=True)
    return root


@pytest.fixture()
def dag_copy(tiny_dag: Pipeline, tmp_path: Path) -> Path:
    """A copy of the session's tiny DAG store for one test."""
    root = tmp_path / "artifacts"
    shutil.copytree(tiny_dag.store.root, root, symlinks=True)
    return root
