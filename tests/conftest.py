"""Shared fixtures: one tiny-profile run of the data stages for the whole session."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from disprcnn.fixtures import FIXTURES_ENV, kitti_fixtures
from pipeline.config import load_config
from pipeline.runner import Pipeline
from pipeline.store import Store

FIXTURES = kitti_fixtures()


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
    from pipeline.runner import RunOptions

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


@pytest.fixture(scope="module")
def store_copy(tiny_run: Pipeline, tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest) -> Path:
    """A private copy of the session's store (synth-data + dataset), so a test module's versions stay
    in it."""
    import shutil

    root = tmp_path_factory.mktemp(request.module.__name__.rsplit(".", 1)[-1]) / "artifacts"
    shutil.copytree(tiny_run.store.root, root, symlinks=True)
    return root
