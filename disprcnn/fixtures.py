"""Where the real KITTI frames for tests and benchmarks are: one place for the path.

``$DISPRCNN_KITTI_FIXTURES`` when set, else ``../shared/fixtures/kitti`` beside the checkout (the
team's layout).
"""
from __future__ import annotations

import os
from pathlib import Path

FIXTURES_ENV = "DISPRCNN_KITTI_FIXTURES"
REPO_ROOT = Path(__file__).resolve().parent.parent


def kitti_fixtures() -> Path:
    """The real KITTI object root used by the tests and ``bench real-pseudo-gt`` (may not exist)."""
    env = os.environ.get(FIXTURES_ENV)
    return Path(env).resolve() if env else REPO_ROOT.parent / "shared" / "fixtures" / "kitti"
