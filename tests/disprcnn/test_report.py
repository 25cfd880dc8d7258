"""``disprcnn report`` on the session's tiny DAG: every stage of the profile in the table with its
manifest's wall time, their total, each summary, and the evaluation's own report."""
from __future__ import annotations

import re
from pathlib import Path

from disprcnn.report import stage_table, write_report
from pipeline.machine import machine_label


def test_report_lists_every_stage_with_its_manifest_and_the_total(tiny_dag, tmp_path: Path) -> None:
    text = write_report(tiny_dag, tmp_path / "results.md").read_text()
    rows = {}
    for line in text.split("## Stages", 1)[1].split("\n## ", 1)[0].splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and cells[0] != "stage":
            rows[cells[0]] = cells
    names = [n for n in rows if not n.startswith("total")]
    legend = dict(re.findall(r"^- ([A-Z]): (.+)$", text, flags=re.M))  # the machines under the table
    assert names == list(tiny_dag.order)  # the tiny profile builds every stage, the -vob family too
    walls = []
    for name in names:
        manifest = tiny_dag.artifact(name).manifest
        assert rows[name][1] == tiny_dag.resolve(name).version and rows[name][2] == manifest["status"]
        assert float(rows[name][4]) == round(float(manifest["wall_seconds"]), 1)
        assert legend[rows[name][5]] == machine_label(manifest["machine"])
        walls.append(float(manifest["wall_seconds"]))
    total = rows[f"total ({len(names)} stages)"][4]
    seconds, minutes = re.fullmatch(r"(\d+) \(([\d.]+) min\)", total).groups()
    assert int(seconds) == round(sum(walls)) and float(minutes) == round(sum(walls) / 60, 1)
    evaluation = tiny_dag.artifact("evaluate")
    assert f"## evaluate (`{evaluation.version}`)" in text
    assert "### The evaluation report" in text and "Ours (vob)" in text


def test_stages_from_two_machines_get_two_keys_and_a_legend_each() -> None:
    """A store built on two VMs: each machine one key, reused for its later stages, the unrecorded
    (older) manifest a third; a stage not run has no key and no share of the total."""
    epyc = {"cpu": "AMD EPYC 7B12", "cpu_family": 23, "cpus": 2, "usable_cpus": 2, "cpu_flags": ["avx2"]}
    xeon = {"cpu": "Intel Xeon", "cpu_family": 6, "cpus": 4, "usable_cpus": 2, "cpu_flags": ["avx2", "avx512f"]}
    manifest = lambda machine, wall: {"status": "complete", "wall_seconds": wall, "machine": machine}  # noqa: E731
    lines = stage_table([("a", "v1", manifest(epyc, 10.0)), ("b", "v2", manifest(xeon, 20.0)),
                         ("c", "v3", None), ("d", "v4", manifest(epyc, 30.0)), ("e", "v5", manifest(None, 5.0))])
    rows = {cells[0]: cells for cells in ([c.strip() for c in ln.strip("|").split("|")] for ln in lines if ln.startswith("| "))}
    assert [rows[n][5] for n in "abcde"] == ["A", "B", "", "A", "C"]
    legend = dict(re.findall(r"^- ([A-Z]): (.+)$", "\n".join(lines), flags=re.M))
    assert legend == {"A": machine_label(epyc), "B": machine_label(xeon), "C": "not recorded"}
    assert legend["B"] == "Intel Xeon (family 6), 2 of 4 CPUs, avx2, avx512f"
    assert rows["c"][2] == "not run" and rows["total (4 stages)"][4] == "65 (1.1 min)"
