"""Helper processes end with the process that started them (``fileio.lifetime``): a tied command,
and the runner's worker pool under a ``kill -9`` of the run, which then resumes."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from fileio.arrays import write_table
from fileio.lifetime import tied_command
from pipeline.catalog import Output
from pipeline.config import Config
from pipeline.runner import Pipeline, RunOptions
from pipeline.stage import Stage, StageContext
from pipeline.store import Store

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")


def _alive(pid: int) -> bool:
    """Running, not a zombie (an orphan's zombie waits for whoever reaps it, which may be slow)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _wait_gone(pids: list[int], seconds: float) -> list[int]:
    deadline = time.monotonic() + seconds
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    return [p for p in pids if _alive(p)]


_PARENT = """
import subprocess, sys, time
from fileio.lifetime import tied_command
tied = subprocess.Popen(tied_command(["sleep", "120"]))
plain = subprocess.Popen(["sleep", "120"])
print(tied.pid, plain.pid, flush=True)
time.sleep(120)
"""


def test_a_tied_command_dies_with_its_parent_and_an_untied_one_does_not() -> None:
    parent = subprocess.Popen([sys.executable, "-c", _PARENT], stdout=subprocess.PIPE, text=True)
    tied, plain = map(int, parent.stdout.readline().split())
    try:
        deadline = time.monotonic() + 30  # the tied one execs sleep after Python's start
        while b"sleep" not in Path(f"/proc/{tied}/cmdline").read_bytes()[:5] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _alive(tied) and _alive(plain)
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=30)
        assert _wait_gone([tied], 10) == [], "the tied command outlived its parent"
        assert _alive(plain)  # the control: without the tie a child lives on
    finally:
        for pid in (tied, plain):
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        if parent.poll() is None:
            parent.kill()
        parent.wait()


def test_a_tied_command_whose_parent_is_already_gone_does_not_start(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    # the pid named is not this launcher's parent: as if the parent died before the tie took effect
    cmd = [sys.executable, "-m", "fileio.lifetime", str(os.getpid() + 10 ** 6), "--", "touch", str(marker)]
    assert subprocess.run(cmd).returncode == 1 and not marker.exists()
    assert subprocess.run(tied_command(["touch", str(marker)])[:3] + ["x"], capture_output=True).returncode != 0
    assert subprocess.run(tied_command(["touch", str(marker)])).returncode == 0 and marker.exists()


# ---- the runner's worker pool under kill -9 -----------------------------------------------------

@dataclass(frozen=True)
class SlowParams:
    n_items: int


def _items(ctx: StageContext) -> list[str]:
    return [f"{i:06d}" for i in range(ctx.params.n_items)]


def _process(ctx: StageContext, ids: list[str]) -> list[dict]:
    """Each chunk leaves its worker's pid, then waits while the test's hold file exists."""
    hold = Path(os.environ["LIFETIME_TEST_DIR"]) / "hold"
    (hold.parent / f"worker-{os.getpid()}").touch()
    while hold.exists():
        time.sleep(0.05)
    return [{"image_id": i, "status": "ok", "pid": os.getpid()} for i in ids]


def _finalize(ctx: StageContext, rows: list[dict]) -> dict:
    write_table(ctx.output("items"), rows)
    return {"items": len(rows)}


def _pipeline(store: Path) -> Pipeline:
    stage = Stage("slow", "slow", SlowParams, 1, (), outputs=(Output("items", "items.parquet", "table"),),
                  items=_items, process=_process, finalize=_finalize, chunk_size=1)
    return Pipeline([stage], Config("test", {"slow": SlowParams(4)}), Store(store))


def test_kill_9_of_a_run_ends_its_workers_and_the_rerun_publishes(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LIFETIME_TEST_DIR", str(tmp_path))
    (tmp_path / "hold").touch()
    run = subprocess.Popen([sys.executable, __file__, str(tmp_path / "artifacts")], stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while len(list(tmp_path.glob("worker-*"))) < 2:  # both workers hold a chunk
            assert run.poll() is None, run.communicate()[1].decode()[-2000:]
            assert time.monotonic() < deadline, "the workers did not start in time"
            time.sleep(0.05)
        workers = [int(p.name.split("-")[1]) for p in tmp_path.glob("worker-*")]
        run.send_signal(signal.SIGKILL)
        run.wait(timeout=30)
        assert _wait_gone(workers, 10) == [], "the run's workers outlived it"
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
        (tmp_path / "hold").unlink(missing_ok=True)
    assert run.returncode == -signal.SIGKILL
    pipe = _pipeline(tmp_path / "artifacts")
    assert [r.status for r in pipe.run("slow", RunOptions(quiet=True))] == ["published"]
    assert pipe.store.manifest("slow", pipe.resolve("slow").version)["summary"]["items"] == 4


if __name__ == "__main__":
    _pipeline(Path(sys.argv[1])).run("slow", RunOptions(workers=2, quiet=True))
