"""The cluster job files (cluster/): the Slurm submission's per-task command lines run here as
concurrent shard processes against one store, and the Kubernetes manifests against the schema."""
from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import TORCHRUN_SETTINGS, tiny_pipeline
from testutil import REPO, tree_digest

SLURM = REPO / "cluster" / "slurm"
K8S = REPO / "cluster" / "k8s"
DISPRCNN = str(Path(sys.executable).parent / "disprcnn")
STAGE = "init-disparity"
SHARDS = 3
SET = "chunk_size.init_disparity=2"  # scheduling only (in no version id): 5 frames in 3 chunks

FAKE_SBATCH = """#!/usr/bin/env python3
import json, os, sys
log = os.environ["FAKE_SBATCH_LOG"]
n = sum(1 for _ in open(log)) if os.path.exists(log) else 0
keep = ("STAGE", "STORE", "PROFILE", "SET", "REPO", "DISPRCNN")
with open(log, "a") as f:
    f.write(json.dumps({"argv": sys.argv[1:], "env": {k: os.environ.get(k) for k in keep}}) + "\\n")
print(1000 + n)
"""


def _option(argv: list[str], name: str) -> str | None:
    return next((a.split("=", 1)[1] for a in argv if a.startswith(f"--{name}=")), None)


@pytest.fixture()
def submitted(tmp_path: Path) -> list[dict]:
    """submit_stage.sh run against a fake sbatch that records each submission."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    fake = bin_dir / "sbatch"
    fake.write_text(FAKE_SBATCH)
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    log = tmp_path / "sbatch.jsonl"
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", "FAKE_SBATCH_LOG": str(log),
           "STORE": str(tmp_path / "store"), "PROFILE": "tiny", "SET": SET, "REPO": str(REPO), "DISPRCNN": DISPRCNN}
    done = subprocess.run(["bash", str(SLURM / "submit_stage.sh"), STAGE, str(SHARDS), "--partition=cpu"], env=env,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"upstream 1000, shards 1001 (0-{SHARDS - 1}), merge 1002"
    return [json.loads(line) for line in log.read_text().splitlines()]


def test_the_submission_chains_upstream_shards_and_merge(submitted: list[dict]) -> None:
    upstream, array, merge = (s["argv"] for s in submitted)
    assert _option(array, "array") == f"0-{SHARDS - 1}" and _option(array, "dependency") == "afterok:1000"
    assert _option(merge, "dependency") == "afterok:1001" and array[-1] == str(SLURM / "stage_array.sbatch")
    assert all("--partition=cpu" in argv for argv in (upstream, array, merge))
    assert f"upstream {STAGE}" in _option(upstream, "wrap") and "--merge" in _option(merge, "wrap")
    assert submitted[1]["env"]["STAGE"] == STAGE and submitted[1]["env"]["SET"] == SET


@pytest.mark.slow
def test_the_slurm_tasks_run_as_concurrent_shards_equal_one_process(submitted: list[dict], tiny_run,
                                                                     tmp_path: Path) -> None:
    """The three jobs' command lines, as Slurm would run them: the upstream job, then the array's
    tasks all at once (SLURM_ARRAY_TASK_* set as Slurm sets them, ids from 1 here), then the merge.
    The published version is byte for byte the one a single process makes."""
    store = tmp_path / "store"
    shutil.copytree(tiny_run.store.root, store, symlinks=True)
    one = tmp_path / "one-process"
    shutil.copytree(tiny_run.store.root, one, symlinks=True)
    job_env = {**os.environ, **{k: v for k, v in submitted[1]["env"].items() if v is not None}}

    def wrap(i: int) -> None:
        done = subprocess.run(["bash", "-c", _option(submitted[i]["argv"], "wrap")], env=job_env,
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]

    wrap(0)
    tasks = [subprocess.Popen(["bash", str(SLURM / "stage_array.sbatch")], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True,
                              env={**job_env, "SLURM_ARRAY_TASK_ID": str(i + 1), "SLURM_ARRAY_TASK_MIN": "1",
                                   "SLURM_ARRAY_TASK_COUNT": str(SHARDS), "SLURM_CPUS_PER_TASK": "1"})
             for i in range(SHARDS)]
    outputs = [t.communicate(timeout=300) for t in tasks]
    assert all(t.returncode == 0 for t in tasks), [o[1][-1500:] for o in outputs]
    # The last shard to finish publishes the union; the merge job then finds it up to date.
    assert sum(": published" in o[0] for o in outputs) == 1, [o[0][-500:] for o in outputs]
    wrap(2)

    pipe = tiny_pipeline(store, (SET,))
    single = tiny_pipeline(one, (SET,))
    assert single.run(STAGE)[-1].status == "published"
    version = pipe.resolve(STAGE).version
    assert version == single.resolve(STAGE).version and pipe.store.is_complete(STAGE, version)
    # Every file byte for byte, but the per-frame table's seconds (a clock, in no run the same)
    sharded, plain = (tree_digest(p.store.version_dir(STAGE, version)) for p in (pipe, single))
    assert sharded.pop("frames.parquet") and plain.pop("frames.parquet") and sharded == plain

    def rows(p) -> list[dict]:
        return [{k: v for k, v in r.items() if k != "seconds"} for r in p.artifact(STAGE).rows("frames")]

    assert rows(pipe) == rows(single) and all(r["status"] == "ok" for r in rows(pipe))
    assert len(pipe.artifact(STAGE).items("disparity")) == 5


def test_the_scripts_parse_and_refuse_to_run_without_their_settings(tmp_path: Path) -> None:
    for script in SLURM.iterdir():
        assert subprocess.run(["bash", "-n", str(script)]).returncode == 0, script
    env = {k: v for k, v in os.environ.items() if k not in ("STAGE", "STORE")}
    done = subprocess.run(["bash", str(SLURM / "stage_array.sbatch")], env=env, capture_output=True, text=True)
    assert done.returncode != 0 and "STAGE" in done.stderr


def test_the_kubernetes_manifests_pass_the_schema_and_agree_on_the_shard_count() -> None:
    import kubernetes_validate
    import yaml

    docs = {p.name: yaml.safe_load(p.read_text()) for p in sorted(K8S.glob("*.yaml"))}
    assert set(docs) == {"store-pvc.yaml", "upstream-job.yaml", "stage-indexed-job.yaml", "merge-job.yaml"}
    for name, doc in docs.items():
        kubernetes_validate.validate(doc, "1.30.0", strict=True)
    job = docs["stage-indexed-job.yaml"]["spec"]
    assert job["completionMode"] == "Indexed" and job["completions"] == job["parallelism"]
    assert f'--shard "${{JOB_COMPLETION_INDEX}}/{job["completions"]}"' in job["template"]["spec"]["containers"][0]["args"][0]
    broken = json.loads(json.dumps(docs["merge-job.yaml"]))
    broken["spec"]["template"]["spec"]["containers"][0]["volumeMount"] = []  # a misspelt field
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(broken, "1.30.0", strict=True)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_the_multinode_script_trains_through_external_ranks_as_torchrun_would(store_copy: Path, idisp_torchrun,
                                                                             tmp_path: Path) -> None:
    """train_multinode.sbatch with one node of two ranks, its launcher (srun) replaced by a plain
    command: the stage prepares the payload and waits, the script's torchrun trains, the stage
    publishes; the weights equal those of the stage starting torchrun itself (the session's
    ``idisp_torchrun``, trained with the same settings)."""
    from networks.training import latest_checkpoint_in, load_checkpoint

    store = tmp_path / "store"
    shutil.copytree(store_copy, store, symlinks=True)
    env = {**os.environ, "STAGE": "train-idisp", "STORE": str(store), "PROFILE": "tiny", "REPO": str(REPO),
           "DISPRCNN": DISPRCNN, "PYTHON": sys.executable, "NPROC_PER_NODE": "2", "SLURM_CPUS_PER_TASK": "2",
           "LAUNCH_RANKS": "", "MASTER_ADDR": "127.0.0.1", "RDZV_PORT": str(_free_port()), "SLURM_JOB_ID": "77"}
    for name in ("SLURM_NNODES", "RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_PORT"):
        env.pop(name, None)
    pipe = tiny_pipeline(store, TORCHRUN_SETTINGS)
    shutil.rmtree(store / "train-idisp", ignore_errors=True)
    done = subprocess.run(["bash", str(SLURM / "train_multinode.sbatch")], env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "waiting for 2 ranks started elsewhere" in done.stderr
    version = pipe.resolve("train-idisp").version
    assert pipe.store.is_complete("train-idisp", version)
    art = pipe.artifact("train-idisp")
    assert art.manifest["params"]["steps"] == art.manifest["summary"]["steps"]
    assert not (store / ".launch" / "77.spec").exists() and not (art.root / "payload.pt").exists()
    external = load_checkpoint(latest_checkpoint_in(art.folder("checkpoints")))["model"]

    assert idisp_torchrun.resolve("train-idisp").version == version
    own = idisp_torchrun.artifact("train-idisp")
    internal = load_checkpoint(latest_checkpoint_in(own.folder("checkpoints")))["model"]
    assert external.keys() == internal.keys()
    assert all(torch.equal(external[k], internal[k]) for k in external)
