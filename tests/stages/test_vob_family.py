"""The -vob family on the session's tiny DAG (the tiny profile sets evaluate.vob_row): each member
runs its base stage's code on LiDAR fits whatever the profile's variant, so it must equal its base
stage run under ``pseudo_gt.variant = "vob"``, byte for byte, and differ from the pob chain."""
from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import torch
from conftest import tiny_pipeline
from testutil import run_to, tree_digest

from networks.training import latest_checkpoint_in, load_checkpoint

VOB_CHAIN = ("fit-shapes-vob", "render-pseudo-gt-vob", "train-idisp-vob", "predict-idisp-detected-vob",
             "train-box3d-vob", "predict-box3d-vob")


def _content(root: Path) -> dict:
    """A version's files: sha256 of each, but tables as their rows without timing columns."""
    out: dict = {rel: digest for rel, digest in tree_digest(root).items() if not rel.endswith(".parquet")}
    for table in sorted(root.rglob("*.parquet")):
        rows = pq.read_table(table).to_pylist()
        out[table.relative_to(root).as_posix()] = [{k: v for k, v in r.items() if "seconds" not in k} for r in rows]
    return out


def test_the_family_is_built_pinned_to_lidar_and_wired_to_its_own_upstreams(tiny_dag) -> None:
    assert tiny_dag.config["pseudo_gt"].variant == "pob"
    for name in VOB_CHAIN:
        manifest = tiny_dag.artifact(name).manifest
        assert manifest["status"] == "complete"
        if name in ("fit-shapes-vob", "render-pseudo-gt-vob"):
            assert manifest["reads"]["pseudo_gt"] == {"variant": "vob"}
            assert "init-disparity" not in manifest["inputs"]  # LiDAR points, no stereo map
    inputs = {name: tiny_dag.artifact(name).manifest["inputs"] for name in VOB_CHAIN}
    assert set(inputs["render-pseudo-gt-vob"]) == {"dataset", "shape-basis", "fit-shapes-vob"}
    assert set(inputs["train-idisp-vob"]) == {"dataset", "render-pseudo-gt-vob"}
    # init-disparity: the SGBM offset prior of the detected pairs, as for predict-idisp-detected
    assert set(inputs["predict-idisp-detected-vob"]) == {"dataset", "predict-2d", "train-idisp-vob", "init-disparity"}
    assert set(inputs["train-box3d-vob"]) == {"dataset", "predict-idisp-detected-vob"}
    assert set(inputs["predict-box3d-vob"]) == {"dataset", "predict-idisp-detected-vob", "train-box3d-vob"}
    assert tiny_dag.artifact("fit-shapes-vob").summary["variant"] == "vob"
    assert tiny_dag.artifact("fit-shapes").summary["variant"] == "pob"
    # Another point source gives other shapes, hence another pseudo-GT and other weights.
    for vob, pob in (("fit-shapes-vob", "fit-shapes"), ("render-pseudo-gt-vob", "render-pseudo-gt"),
                     ("predict-idisp-detected-vob", "predict-idisp-detected")):
        assert _content(tiny_dag.artifact(vob).root) != _content(tiny_dag.artifact(pob).root), vob


def test_members_equal_their_base_stages_under_the_vob_variant(tiny_dag, dag_copy: Path) -> None:
    vob_profile = tiny_pipeline(dag_copy, ("pseudo_gt.variant=vob",))
    for base, member in (("fit-shapes", "fit-shapes-vob"), ("render-pseudo-gt", "render-pseudo-gt-vob")):
        run_to(vob_profile, base)
        assert _content(vob_profile.artifact(base).root) == _content(tiny_dag.artifact(member).root), member
    run_to(vob_profile, "train-idisp")
    weights = [load_checkpoint(latest_checkpoint_in(art.folder("checkpoints")))["model"]
               for art in (vob_profile.artifact("train-idisp"), tiny_dag.artifact("train-idisp-vob"))]
    assert weights[0].keys() == weights[1].keys()
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
