"""``disprcnn report`` on the session's tiny DAG: every stage of the profile in the table with its
manifest's wall time, their total, each summary, and the evaluation's own report."""
from __future__ import annotations

import re
from pathlib import Path

from disprcnn.report import write_report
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
