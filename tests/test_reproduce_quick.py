"""examples/reproduce_sim.py --quick end to end: data, stage one, one online preset, scoring, the report."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_lift.experiments.sim_comparison import SHIFTS, budget

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "reproduce_sim.py"


@pytest.mark.slow
def test_quick_run_of_lift_trains_logs_its_loss_scores_and_reports(tmp_path):
    out, results = tmp_path / "work", tmp_path / "results"
    cmd = [
        sys.executable,
        str(SCRIPT),
        "--quick",
        "--variants",
        "lift",
        "--out",
        str(out),
        "--results",
        str(results),
    ]
    subprocess.run(cmd, check=True, capture_output=True, timeout=1800)

    report = json.loads((results / "book_insertion_quick.json").read_text())
    b = budget(True)
    assert report["budget"] == b
    samples = [s for s, _ in report["curves"]["lift"]]
    assert samples[0] == 0 and samples[-1] >= b["online"]  # the stage-one point, then the online checkpoints
    assert set(report["generalisation"]) == {"in-distribution", *SHIFTS["book_insertion"]}
    assert all(len(r["reasons"]) == b["evals"] for r in report["scores"].values())
    assert (results / "book_insertion_quick_curves.png").exists()
    assert "| LIFT |" in (results / "book_insertion_quick_summary.md").read_text()
    # Even a 30-step stage one prints its training loss (lerobot-train's log line).
    assert "loss:" in (out / "logs" / "stage1.log").read_text(errors="replace")
