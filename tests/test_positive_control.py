"""examples/positive_control.py (lerobot_lift.experiments.positive_control): the report against numbers worked
by hand, resuming, and the --quick smoke run end to end."""

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_lift.experiments import positive_control as pc

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "positive_control.py"


def _job(base: Path, task: str, mode: str, seed: int, reasons: list[str]) -> None:
    out = pc.job_dir(base, task, mode, seed)
    out.mkdir(parents=True)
    success = sum(r == "success" for r in reasons) / len(reasons)
    scores = [1.0 if r == "success" else 0.5 for r in reasons]
    (out / "eval.json").write_text(
        json.dumps(
            {
                "task": task,
                "mode": mode,
                "seed": seed,
                "mean_score": sum(scores) / len(scores),
                "success_rate": success,
                "reasons": reasons,
                "scores": scores,
            }
        )
    )


def test_summary_pairs_modes_by_seed_with_a_t_interval(tmp_path):
    # reactive: 0.75, 0.50, 1.00; none: 0.25, 0.25, 0.50 -> paired gaps 0.50, 0.25, 0.50:
    # mean 5/12, sd = sqrt(((1/12)^2 * 2 + (2/12)^2) / 2) = sqrt(1/48), half width 4.303 * sd / sqrt(3).
    s, f, c = "success", "excessive_force", "side_collision"
    for seed, (r, n) in enumerate(
        [([s, s, s, f], [s, f, f, c]), ([s, s, f, f], [s, f, f, f]), ([s, s, s, s], [s, s, f, c])]
    ):
        _job(tmp_path, "book_insertion", "reactive", seed, r)
        _job(tmp_path, "book_insertion", "none", seed, n)
    (tmp_path / "book_insertion" / "experts.json").write_text(
        json.dumps(
            {
                "force": {"successes": 4, "n": 4, "mean_score": 1.0},
                "blind": {"successes": 1, "n": 4, "mean_score": 0.6},
            }
        )
    )
    summaries = pc.aggregate(tmp_path, tmp_path / "results", quick=False, tasks=("book_insertion",))
    gap = summaries[0]["gaps"]["reactive-none"]
    assert gap["diffs"] == pytest.approx([0.5, 0.25, 0.5])
    assert gap["mean"] == pytest.approx(5 / 12)
    sd = math.sqrt(1 / 48)
    assert gap["sd"] == pytest.approx(sd)
    half = 4.303 * sd / math.sqrt(3)
    assert gap["ci95"] == pytest.approx([5 / 12 - half, 5 / 12 + half])
    modes = summaries[0]["modes"]
    assert modes["reactive"]["success_mean_sd"][0] == pytest.approx(0.75)
    assert modes["none"]["ended"] == {"excessive_force": 6, "success": 4, "side_collision": 2}
    md = (tmp_path / "results" / "positive_control.md").read_text()
    assert "| LIFT (reactive force) | 3 | 0.75 ± 0.25" in md
    assert "scripted expert, force-blind | - | 0.25 | 1/4" in md
    # Same-episode pairs: reactive alone succeeds in 2 + 1 + 2 rollouts, none alone in 0: p = 2 / 2^5.
    assert gap["discordant"] == [5, 0]
    assert gap["sign_test_p"] == pytest.approx(2 / 32)
    assert modes["reactive"]["pooled"][:2] == [9, 12]
    assert (tmp_path / "results" / "positive_control.png").stat().st_size > 0
    saved = json.loads((tmp_path / "results" / "positive_control.json").read_text())
    assert len(saved["runs"]["book_insertion"]) == 6


def test_a_finished_job_is_not_rerun(tmp_path):
    _job(tmp_path, "hanoi_ring", "none", 0, ["success"])
    # No data, no configs: a job that tried to train would fail; the kept result is returned instead.
    result = pc.run_job("hanoi_ring", "none", 0, tmp_path, quick=True, configs=tmp_path / "missing")
    assert result["success_rate"] == 1.0


def test_a_job_trains_with_the_studys_policy_settings(tmp_path, monkeypatch):
    seen = {}

    def train_policy(out, config, repo_id, root, **kwargs):
        seen.update(kwargs["policy"], steps=kwargs["steps"])
        raise RuntimeError("stop after the call")

    monkeypatch.setattr(pc, "collect_data", lambda task, base, b: tmp_path / "data")
    monkeypatch.setattr(pc.steps, "train_policy", train_policy)
    with pytest.raises(RuntimeError, match="stop after the call"):
        pc.run_job(
            "hanoi_ring",
            "reactive",
            0,
            tmp_path,
            False,
            tmp_path,
            pc.PolicySettings(2, 5.0),
            pc.budget(False, steps=77),
        )
    assert (seen["force_mode"], seen["latency_offset"], seen["force_lr_scale"], seen["steps"]) == (
        "reactive",
        2,
        5.0,
        77,
    )


def test_an_unknown_mode_is_refused_by_name(tmp_path):
    with pytest.raises(ValueError, match="mode must be one of"):
        pc.run_job("hanoi_ring", "sometimes", 0, tmp_path, quick=True, configs=tmp_path)


@pytest.mark.slow
def test_quick_run_trains_scores_and_reports(tmp_path):
    out, results = tmp_path / "work", tmp_path / "results"
    cmd = [sys.executable, str(SCRIPT), "--quick", "--task", "hanoi_ring", "--modes", "reactive", "none"]
    cmd += ["--seeds", "0", "--out", str(out), "--results", str(results)]
    subprocess.run(cmd, check=True, capture_output=True, timeout=1800)
    report = json.loads((results / "positive_control_quick.json").read_text())
    runs = report["runs"]["hanoi_ring"]
    assert sorted(r["mode"] for r in runs) == ["none", "reactive"]
    assert all(len(r["reasons"]) == pc.budget(True).evals for r in runs)
    assert set(report["experts"]["hanoi_ring"]) == {"force", "blind"}
    assert "reactive-none" in report["summaries"][0]["gaps"]
    assert (results / "positive_control_quick.png").exists()


def test_a_work_directory_refuses_settings_it_was_not_run_with(tmp_path):
    b = pc.budget(False, episodes=300)
    assert (b.episodes, b.steps) == (300, pc.DEFAULT_BUDGET.steps)
    pc.claim_settings(tmp_path, b, pc.PolicySettings())
    pc.claim_settings(tmp_path, b, pc.PolicySettings())  # the same study resumes
    with pytest.raises(ValueError, match="episodes=300, this run asks for episodes=100"):
        pc.claim_settings(tmp_path, pc.budget(False), pc.PolicySettings())
    with pytest.raises(ValueError, match="latency_offset=0, this run asks for latency_offset=3"):
        pc.claim_settings(tmp_path, b, pc.PolicySettings(latency_offset=3))
    with pytest.raises(ValueError, match=r"force_lr_scale=1\.0, this run asks for force_lr_scale=10\.0"):
        pc.claim_settings(tmp_path, b, pc.PolicySettings(force_lr_scale=10.0))
    with pytest.raises(ValueError, match="steps must be >= 1, got 0"):
        pc.budget(False, steps=0)
    with pytest.raises(ValueError, match="force_lr_scale must be positive and finite, got -1"):
        pc.PolicySettings(force_lr_scale=-1)


def test_a_record_from_before_a_setting_existed_holds_its_default(tmp_path):
    old = {**dataclasses.asdict(pc.DEFAULT_BUDGET), "latency_offset": 0}  # no force_lr_scale
    (tmp_path / pc.SETTINGS).write_text(json.dumps(old))
    assert pc.recorded(tmp_path, quick=False) == (pc.DEFAULT_BUDGET, pc.PolicySettings())
    pc.claim_settings(tmp_path, pc.DEFAULT_BUDGET, pc.PolicySettings())  # the same study resumes
    with pytest.raises(ValueError, match=r"force_lr_scale=1\.0, this run asks for force_lr_scale=5\.0"):
        pc.claim_settings(tmp_path, pc.DEFAULT_BUDGET, pc.PolicySettings(force_lr_scale=5.0))


def test_a_named_study_reports_under_its_own_name_with_its_recorded_settings(tmp_path):
    pc.claim_settings(tmp_path, pc.budget(False, episodes=300, steps=4000), pc.PolicySettings(2, 3.0))
    _job(tmp_path, "hanoi_ring", "reactive", 0, ["success", "ring_dropped"])
    pc.aggregate(tmp_path, tmp_path / "results", quick=False, tasks=("hanoi_ring",), name="e300")
    md = (tmp_path / "results" / "positive_control_e300.md").read_text()
    assert "Behaviour cloning on 300 robot demonstrations, 4000 steps (batch 16)" in md
    assert "latency offset 2, force-path learning rate x3;" in md
    saved = json.loads((tmp_path / "results" / "positive_control_e300.json").read_text())
    assert saved["budget"]["episodes"] == 300 and saved["latency_offset"] == 2
    assert saved["force_lr_scale"] == 3.0
    assert not (tmp_path / "results" / "positive_control.md").exists()  # the main report is untouched


def test_the_script_refuses_a_bad_name_or_a_mismatched_directory_by_name(tmp_path):
    pc.claim_settings(tmp_path, pc.budget(True), pc.PolicySettings())
    cmd = [sys.executable, str(SCRIPT), "--quick", "--out", str(tmp_path), "--results", str(tmp_path / "r")]
    bad = subprocess.run([*cmd, "--name", "../x"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "--name must be letters" in bad.stderr
    other = subprocess.run(
        [*cmd, "--steps", "7", "--name", "s7"], capture_output=True, text=True, timeout=300
    )
    assert other.returncode == 2 and "steps=30, this run asks for steps=7" in other.stderr
    unnamed = subprocess.run([*cmd, "--episodes", "9"], capture_output=True, text=True, timeout=300)
    assert unnamed.returncode == 2 and "--episodes make another study: give it a --name" in unnamed.stderr
    lr = subprocess.run([*cmd, "--force_lr_scale", "5"], capture_output=True, text=True, timeout=300)
    assert lr.returncode == 2 and "--force_lr_scale make another study" in lr.stderr
    zero = subprocess.run(
        [*cmd, "--force_lr_scale", "0", "--name", "z"], capture_output=True, text=True, timeout=300
    )
    assert zero.returncode == 2 and "--force_lr_scale must be positive and finite, got 0.0" in zero.stderr
    report = subprocess.run(
        [*cmd, "--aggregate", "--steps", "7"], capture_output=True, text=True, timeout=300
    )
    assert report.returncode == 2 and "drop --steps" in report.stderr


def test_a_directory_with_work_but_no_record_holds_the_defaults(tmp_path):
    _job(tmp_path, "hanoi_ring", "reactive", 0, ["success"])  # finished before settings were recorded
    with pytest.raises(ValueError, match="episodes=100, this run asks for episodes=300"):
        pc.claim_settings(tmp_path, pc.budget(False, episodes=300), pc.PolicySettings())
    assert not (tmp_path / pc.SETTINGS).exists()
    assert (
        pc.claim_settings(tmp_path, pc.budget(False), pc.PolicySettings())["episodes"] == 100
    )  # the defaults: recorded
    assert json.loads((tmp_path / pc.SETTINGS).read_text())["steps"] == pc.DEFAULT_BUDGET.steps
