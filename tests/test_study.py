"""`spacecl noise-study` on a short version: the pipeline, its files and the threshold table (the committed
200 s study is docs/noise)."""

from __future__ import annotations

import csv
import json

from spacecl.runtime.cli import main as cli


def test_noise_study_writes_runs_tables_and_checks(tmp_path, capsys):
    out = tmp_path / "noise"
    assert cli(["noise-study", "--out", str(out), "--seeds", "2", "--duration", "1", "--levels", "none", "nominal",
                "--estimators", "reduced/information", "derivative/concurrent", "--prioritizations", "pinv",
                "--jobs", "2", "--quiet"]) == 0
    with open(out / "runs.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 2 * 2 and {r["status"] for r in rows} == {"ok"}
    assert "error_final_max [1]" in rows[0] and "t_1pct [s]" in rows[0]
    study = json.loads((out / "study.json").read_text())
    none = next(c for c in study["threshold_checks"] if c["level"] == "none" and c["what"].startswith("below 1 %"))
    assert none["holds"] and none["worst"] <= 1.0          # noise-free: 1 % within the first second
    report = (out / "report.md").read_text()
    assert "| nominal | reduced/information | pinv |" in report and (out / "final_error.png").stat().st_size > 0
    assert "report:" in capsys.readouterr().out
