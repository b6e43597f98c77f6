"""examples/positive_control.py (lerobot_lift.experiments.positive_control): the report against numbers worked
by hand, resuming, and the --quick smoke run end to end."""

import dataclasses
import json
import math
import runpy
import subprocess
import sys
from pathlib import Path

import mujoco
import pytest
from lift_test_utils import run_script_in_process

from lerobot_lift.experiments import positive_control as pc

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "positive_control.py"


def _job(base: Path, task: str, mode: str, seed: int, reasons: list[str], **settings) -> None:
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
                **settings,
            }
        )
    )


def test_summary_pairs_modes_by_seed_with_a_t_interval(tmp_path):
    # reactive: 0.75, 0.50, 1.00; none: 0.25, 0.25, 0.50 -> paired gaps 0.50, 0.25, 0.50:
    # mean 5/12, sd = sqrt(((1/12)^2 * 2 + (2/12)^2) / 2) = sqrt(1/48), half width t(2) * sd / sqrt(3), where
    # t(2) = 4.302653 (Student t, two-sided 95%, df 2).
    s, f, c = "success", "excessive_force", "side_collision"
    pc.claim_settings(tmp_path, dataclasses.replace(pc.DEFAULT_BUDGET, evals=4), pc.PolicySettings())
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
    half = 4.302653 * sd / math.sqrt(3)
    assert gap["ci95"] == pytest.approx([5 / 12 - half, 5 / 12 + half])
    # Graded score: 1 for a success, 0.5 otherwise, so each seed's score gap is half its success gap.
    assert gap["score"]["diffs"] == pytest.approx([0.25, 0.125, 0.25])
    assert gap["score"]["mean"] == pytest.approx(5 / 24)
    assert gap["score"]["ci95"] == pytest.approx([5 / 24 - half / 2, 5 / 24 + half / 2])
    modes = summaries[0]["modes"]
    assert modes["reactive"]["score"] == pytest.approx([0.875, 0.75, 1.0])  # 0.5 + successes / 8
    assert modes["reactive"]["success_mean_sd"][0] == pytest.approx(0.75)
    assert modes["none"]["ended"] == {"excessive_force": 6, "success": 4, "side_collision": 2}
    md = (tmp_path / "results" / "positive_control.md").read_text()
    assert "| LIFT (reactive force) | 3 | 0.75 ± 0.25" in md
    lo, hi = 5 / 24 - half / 2, 5 / 24 + half / 2
    assert f"+0.21 graded score (sd {sd / 2:.2f}, 95% t interval [{lo:+.2f}, {hi:+.2f}]); same-episode" in md
    assert "scripted expert, force-blind | - | 0.25 | 1/4" in md
    # Same-episode pairs: reactive alone succeeds in 2 + 1 + 2 rollouts, none alone in 0: p = 2 / 2^5.
    assert gap["discordant"] == [5, 0]
    assert gap["sign_test_p"] == pytest.approx(2 / 32)
    assert modes["reactive"]["pooled"][:2] == [9, 12]
    assert (tmp_path / "results" / "positive_control.png").stat().st_size > 0
    saved = json.loads((tmp_path / "results" / "positive_control.json").read_text())
    assert len(saved["runs"]["book_insertion"]) == 6


def test_a_gap_over_one_seed_is_reported_without_a_spread(tmp_path):
    s, f = "success", "excessive_force"
    pc.claim_settings(tmp_path, dataclasses.replace(pc.DEFAULT_BUDGET, evals=2), pc.PolicySettings())
    _job(tmp_path, "book_insertion", "reactive", 0, [s, s])
    _job(tmp_path, "book_insertion", "none", 0, [s, f])
    pc.aggregate(tmp_path, tmp_path / "results", quick=False, tasks=("book_insertion",))
    md = (tmp_path / "results" / "positive_control.md").read_text()
    assert "vision only: +0.50 success (1 seed), +0.25 graded score; same-episode pairs: 1 won, 0 lost" in md
    assert "nan" not in md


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
            pc.PolicySettings(2, 5.0, 128),
            pc.budget(False, steps=77),
        )
    assert (seen["force_mode"], seen["latency_offset"], seen["force_lr_scale"], seen["steps"]) == (
        "reactive",
        2,
        5.0,
        77,
    )
    assert seen["force_hidden_dim"] == 128


def test_the_default_force_memory_width_is_left_to_the_policy(tmp_path, monkeypatch):
    seen = {}

    def train_policy(out, config, repo_id, root, **kwargs):
        seen.update(kwargs["policy"])
        raise RuntimeError("stop after the call")

    monkeypatch.setattr(pc, "collect_data", lambda task, base, b: tmp_path / "data")
    monkeypatch.setattr(pc.steps, "train_policy", train_policy)
    with pytest.raises(RuntimeError, match="stop after the call"):
        pc.run_job("hanoi_ring", "reactive", 0, tmp_path, False, tmp_path, pc.PolicySettings())
    assert "force_hidden_dim" not in seen  # the config's own default (half the expert's width) holds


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
    assert set(report["experts"]["hanoi_ring"]) == {"force", "blind", "mujoco"}
    assert "reactive-none" in report["summaries"][0]["gaps"]
    assert (results / "positive_control_quick.png").exists()
    # The cloth's contacts differ between MuJoCo releases: each run names the one it was simulated with.
    assert {r["mujoco"] for r in runs} == {mujoco.__version__} == {report["experts"]["hanoi_ring"]["mujoco"]}
    assert f"MuJoCo {mujoco.__version__}." in (results / "positive_control_quick.md").read_text()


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
    with pytest.raises(ValueError, match="force_hidden_dim=None, this run asks for force_hidden_dim=128"):
        pc.claim_settings(tmp_path, b, pc.PolicySettings(force_hidden_dim=128))
    with pytest.raises(ValueError, match="force_lr_scale must be positive and finite, got -1"):
        pc.PolicySettings(force_lr_scale=-1)
    for bad in (0, 2.5, True):
        with pytest.raises(
            ValueError, match=f"force_hidden_dim must be an integer >= 1 \\(or None\\), got {bad}"
        ):
            pc.PolicySettings(force_hidden_dim=bad)


def test_a_settings_record_is_created_whole_once_and_a_bad_one_is_named(tmp_path, monkeypatch):
    import errno
    import pathlib

    b = pc.budget(False)
    real_write = pathlib.Path.write_text

    def half_then_full(self, text, *args, **kwargs):  # the disk fills mid-write
        real_write(self, text[: len(text) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pathlib.Path, "write_text", half_then_full)
    with pytest.raises(OSError, match="No space"):
        pc.claim_settings(tmp_path, b, pc.PolicySettings())
    monkeypatch.undo()
    assert list(tmp_path.iterdir()) == []  # no half record that would refuse every later run
    pc.claim_settings(tmp_path, b, pc.PolicySettings())
    assert pc.recorded(tmp_path, quick=False) == (b, pc.PolicySettings())
    # The second of two creators reads the first's record instead of writing its own.
    assert not pc.create_text_beside(tmp_path / pc.SETTINGS, "{}")
    assert pc.recorded(tmp_path, quick=False) == (b, pc.PolicySettings())

    (tmp_path / pc.SETTINGS).write_text('{"episodes": 1')  # cut short from outside
    with pytest.raises(ValueError, match=r"settings\.json is not a settings record"):
        pc.claim_settings(tmp_path, b, pc.PolicySettings())


def test_a_record_from_before_a_setting_existed_holds_its_default(tmp_path):
    old = {**dataclasses.asdict(pc.DEFAULT_BUDGET), "latency_offset": 0}  # no force_lr_scale
    (tmp_path / pc.SETTINGS).write_text(json.dumps(old))
    assert pc.recorded(tmp_path, quick=False) == (pc.DEFAULT_BUDGET, pc.PolicySettings())
    pc.claim_settings(tmp_path, pc.DEFAULT_BUDGET, pc.PolicySettings())  # the same study resumes
    with pytest.raises(ValueError, match=r"force_lr_scale=1\.0, this run asks for force_lr_scale=5\.0"):
        pc.claim_settings(tmp_path, pc.DEFAULT_BUDGET, pc.PolicySettings(force_lr_scale=5.0))


def test_a_named_study_reports_under_its_own_name_with_its_recorded_settings(tmp_path):
    b = dataclasses.replace(pc.budget(False, episodes=300, steps=4000), evals=2)
    pc.claim_settings(tmp_path, b, pc.PolicySettings(2, 3.0))
    _job(
        tmp_path,
        "hanoi_ring",
        "reactive",
        0,
        ["success", "ring_dropped"],
        latency_offset=2,
        force_lr_scale=3.0,
    )
    pc.aggregate(tmp_path, tmp_path / "results", quick=False, tasks=("hanoi_ring",), name="e300")
    md = (tmp_path / "results" / "positive_control_e300.md").read_text()
    assert "Behaviour cloning on 300 robot demonstrations, 4000 steps (batch 16)" in md
    assert "latency offset 2, force-path learning rate x3;" in md
    saved = json.loads((tmp_path / "results" / "positive_control_e300.json").read_text())
    assert saved["budget"]["episodes"] == 300 and saved["latency_offset"] == 2
    assert saved["force_lr_scale"] == 3.0
    assert not (tmp_path / "results" / "positive_control.md").exists()  # the main report is untouched


def _script(monkeypatch, capsys, *argv: str) -> tuple[int, str, str]:
    """The script in this process (``lift_test_utils.run_script_in_process``), no study started; it runs as a
    process in the refusal test and the --quick run."""
    return run_script_in_process(monkeypatch, capsys, SCRIPT, argv, [(pc, "collect_data"), (pc, "run_job")])


def _refused(monkeypatch, capsys, *argv: str) -> str:
    """The script refuses ``argv`` with argparse's exit code 2 before any study starts; its stderr."""
    code, _, err = _script(monkeypatch, capsys, *argv)
    assert code == 2, err
    return err


def test_the_script_refuses_a_bad_name_or_a_mismatched_directory_by_name(tmp_path, monkeypatch, capsys):
    pc.claim_settings(tmp_path, pc.budget(True), pc.PolicySettings())
    cmd = ["--quick", "--out", str(tmp_path), "--results", str(tmp_path / "r")]
    # Once as a process (the script's own entry point), then in this one: the same parser, seconds faster.
    bad = subprocess.run(
        [sys.executable, str(SCRIPT), *cmd, "--name", "../x"], capture_output=True, text=True, timeout=300
    )
    assert bad.returncode == 2 and "--name must be letters" in bad.stderr
    assert "steps=30, this run asks for steps=7" in _refused(
        monkeypatch, capsys, *cmd, "--steps", "7", "--name", "s7"
    )
    assert "--episodes make another study: give it a --name" in _refused(
        monkeypatch, capsys, *cmd, "--episodes", "9"
    )
    assert "--force_lr_scale make another study" in _refused(
        monkeypatch, capsys, *cmd, "--force_lr_scale", "5"
    )
    assert "--force_hidden_dim make another study" in _refused(
        monkeypatch, capsys, *cmd, "--force_hidden_dim", "128"
    )
    assert "--force_lr_scale must be positive and finite, got 0.0" in _refused(
        monkeypatch, capsys, *cmd, "--force_lr_scale", "0", "--name", "z"
    )
    assert "--force_hidden_dim must be an integer >= 1 (or None), got 0" in _refused(
        monkeypatch, capsys, *cmd, "--force_hidden_dim", "0", "--name", "z"
    )
    assert "drop --steps" in _refused(monkeypatch, capsys, *cmd, "--aggregate", "--steps", "7")
    assert not (tmp_path / "book_insertion").exists() and not (tmp_path / "r").exists()  # nothing started


def test_a_directory_with_work_but_no_record_holds_the_defaults(tmp_path):
    _job(tmp_path, "hanoi_ring", "reactive", 0, ["success"])  # finished before settings were recorded
    with pytest.raises(ValueError, match="episodes=100, this run asks for episodes=300"):
        pc.claim_settings(tmp_path, pc.budget(False, episodes=300), pc.PolicySettings())
    assert not (tmp_path / pc.SETTINGS).exists()
    assert (
        pc.claim_settings(tmp_path, pc.budget(False), pc.PolicySettings())["episodes"] == 100
    )  # the defaults: recorded
    assert json.loads((tmp_path / pc.SETTINGS).read_text())["steps"] == pc.DEFAULT_BUDGET.steps


EVALS2 = dataclasses.replace(pc.DEFAULT_BUDGET, evals=2)


def _report(results: Path, runs: dict, tag: str = "positive_control", b=EVALS2, **extra) -> Path:
    path = results / f"{tag}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"budget": dataclasses.asdict(b), "latency_offset": 0, "image_size": 64}
    path.write_text(json.dumps({**payload, "runs": runs, "experts": {}, **extra}))
    return path


def _run(mode: str, seed: int, reasons: list[str]) -> dict:
    success = sum(r == "success" for r in reasons) / len(reasons)
    return {"mode": mode, "seed": seed, "mean_score": success, "success_rate": success, "reasons": reasons}


def test_a_report_keeps_its_runs_when_the_work_directory_is_gone(tmp_path):
    # Seeds 0-1 exist only in the committed report (their work directory was lost); seed 2 is new here,
    # and this directory's seed 1 of `none` replaces the report's.
    s, f = "success", "ring_dropped"
    results = tmp_path / "results"
    _report(
        results,
        {
            "hanoi_ring": [_run("reactive", 0, [s, f]), _run("reactive", 1, [s, s]), _run("none", 1, [f, f])],
            "book_insertion": [_run("none", 0, [s, f])],
        },
    )
    work = tmp_path / "work"
    pc.published(results, "positive_control", EVALS2, pc.PolicySettings())  # the run's check
    pc.claim_settings(work, EVALS2, pc.PolicySettings())
    _job(work, "hanoi_ring", "reactive", 2, [f, f], mujoco="4.1.0")
    _job(work, "hanoi_ring", "none", 1, [s, f])
    _job(work, "book_insertion", "reactive", 0, [s, s])  # a task not reported this time: not pooled
    summaries = pc.aggregate(work, results, quick=False, tasks=("hanoi_ring",))
    hanoi = next(x for x in summaries if x["task"] == "hanoi_ring")
    assert hanoi["modes"]["reactive"]["seeds"] == [0, 1, 2]
    assert hanoi["modes"]["reactive"]["success"] == [0.5, 1.0, 0.0]
    assert hanoi["modes"]["none"]["success"] == [0.5]  # the work directory's run, not the report's 0.0
    saved = json.loads((results / "positive_control.json").read_text())
    assert [(r["mode"], r["seed"]) for r in saved["runs"]["hanoi_ring"]] == [
        ("reactive", 0),
        ("reactive", 1),
        ("reactive", 2),
        ("none", 1),
    ]
    assert saved["runs"]["book_insertion"] == [_run("none", 0, [s, f])]  # the report's other task stays
    # A run's MuJoCo release is kept; runs from before it was recorded say so.
    assert saved["runs"]["hanoi_ring"][2]["mujoco"] == "4.1.0"
    assert hanoi["mujoco"] == ["4.1.0", "unrecorded"]
    # Aggregated again from no work directory at all: the report reproduces itself.
    again = pc.aggregate(tmp_path / "gone", results, quick=False)
    assert json.dumps(again) == json.dumps(summaries)  # via JSON: a one-seed sd is NaN


def test_a_report_alone_is_reported_under_its_own_settings(tmp_path):
    b = dataclasses.replace(pc.budget(False, steps=5000), evals=2)
    _report(tmp_path, {"hanoi_ring": [_run("reactive", 0, ["success", "x"])]}, "positive_control_s5000", b)
    pc.aggregate(tmp_path / "no_work_dir", tmp_path, quick=False, name="s5000")
    md = (tmp_path / "positive_control_s5000.md").read_text()
    assert "100 robot demonstrations, 5000 steps (batch 16)" in md
    assert json.loads((tmp_path / "positive_control_s5000.json").read_text())["budget"]["steps"] == 5000


def test_a_wider_force_memory_is_a_study_setting_kept_by_its_report(tmp_path):
    wide = pc.PolicySettings(force_hidden_dim=128)
    pc.claim_settings(tmp_path / "work", EVALS2, wide)
    _job(tmp_path / "work", "hanoi_ring", "reactive", 0, ["success", "x"], force_hidden_dim=128)
    pc.aggregate(tmp_path / "work", tmp_path / "r", quick=False, tasks=("hanoi_ring",), name="fh128")
    assert (
        "latency offset 0, force memory width 128;"
        in (tmp_path / "r" / "positive_control_fh128.md").read_text()
    )
    report = pc.published(tmp_path / "r", "positive_control_fh128", EVALS2, wide)
    assert report["policy"] == wide
    with pytest.raises(ValueError, match="force_hidden_dim=128, this one has force_hidden_dim=None"):
        pc.published(tmp_path / "r", "positive_control_fh128", EVALS2, pc.PolicySettings())
    # A job trained at the default width is not pooled into the wide study.
    _job(tmp_path / "work", "hanoi_ring", "none", 0, ["x", "x"])
    with pytest.raises(
        ValueError, match="run with force_hidden_dim=None, the study with force_hidden_dim=128"
    ):
        pc.aggregate(tmp_path / "work", tmp_path / "r", quick=False, tasks=("hanoi_ring",), name="fh128")


def test_a_report_run_with_other_settings_is_refused_before_any_job(tmp_path, monkeypatch, capsys):
    results = tmp_path / "results"
    _report(results, {}, "positive_control_s5000", pc.DEFAULT_BUDGET, force_lr_scale=1.0)
    b = pc.budget(False, steps=5000)
    with pytest.raises(ValueError, match=r"steps=2500, this one has steps=5000: give another --name"):
        pc.published(results, "positive_control_s5000", b, pc.PolicySettings())
    pc.claim_settings(tmp_path / "work", b, pc.PolicySettings())
    with pytest.raises(ValueError, match="steps=2500, this one has steps=5000"):
        pc.aggregate(tmp_path / "work", results, quick=False, name="s5000")
    cmd = ["--name", "s5000", "--steps", "5000", "--task", "hanoi_ring"]
    cmd += ["--out", str(tmp_path / "w2"), "--results", str(results)]
    assert "steps=2500, this one has steps=5000" in _refused(monkeypatch, capsys, *cmd)
    assert not (tmp_path / "w2").exists()  # refused before the directory was claimed or data collected


def test_runs_of_two_mujoco_releases_are_not_pooled(tmp_path):
    pc.claim_settings(tmp_path, EVALS2, pc.PolicySettings())
    _job(tmp_path, "towel_fold", "reactive", 0, ["success", "x"], mujoco="4.1.0")
    _job(tmp_path, "towel_fold", "none", 0, ["x", "x"], mujoco="4.2.0")
    with pytest.raises(ValueError, match=r"towel_fold: the runs were simulated with MuJoCo 4.1.0 and 4.2.0"):
        pc.aggregate(tmp_path, tmp_path / "results", quick=False)


def _experts(base: Path, task: str, **extra) -> Path:
    path = base / task / "experts.json"
    one = {"successes": 1, "n": 2, "mean_score": 0.5}
    path.write_text(json.dumps({"force": one, "blind": one, **extra}))
    return path


def test_an_experts_reference_of_another_mujoco_release_is_not_pooled(tmp_path):
    pc.claim_settings(tmp_path, EVALS2, pc.PolicySettings())
    _job(tmp_path, "towel_fold", "reactive", 0, ["success", "x"], mujoco="4.1.0")
    _experts(tmp_path, "towel_fold", mujoco="4.2.0")
    with pytest.raises(
        ValueError, match=r"towel_fold: the experts' reference was simulated with MuJoCo 4.2.0, "
    ):
        pc.aggregate(tmp_path, tmp_path / "results", quick=False)
    _experts(tmp_path, "towel_fold", mujoco="4.1.0")  # the same release, or one unrecorded, is pooled
    pc.aggregate(tmp_path, tmp_path / "results", quick=False)
    _experts(tmp_path, "towel_fold")
    pc.aggregate(tmp_path, tmp_path / "results", quick=False)
    saved = json.loads((tmp_path / "results" / "positive_control.json").read_text())
    assert saved["experts"]["towel_fold"]["force"] == {"successes": 1, "n": 2, "mean_score": 0.5}
    # A reference measured on other rollouts is not "the same episodes" either.
    (tmp_path / "towel_fold" / "experts.json").write_text(
        json.dumps({w: {"successes": 1, "n": 3, "mean_score": 0.5} for w in ("force", "blind")})
    )
    with pytest.raises(
        ValueError, match=r"towel_fold: the experts' reference has \[3\] rollouts, the study 2"
    ):
        pc.aggregate(tmp_path, tmp_path / "results", quick=False)


def test_a_reports_experts_of_another_release_are_refused_naming_the_report(tmp_path):
    one = {"successes": 1, "n": 2, "mean_score": 0.5}
    runs = {"towel_fold": [{**_run("reactive", 0, OK2), "mujoco": "4.1.0"}]}
    _report(tmp_path, runs, experts={"towel_fold": {"force": one, "blind": one, "mujoco": "4.2.0"}})
    with pytest.raises(ValueError, match=r"positive_control.json experts.towel_fold \(rerun the study in a"):
        pc.aggregate(tmp_path / "no_work_dir", tmp_path, quick=False)


@pytest.mark.parametrize(
    ("write", "message"),
    [
        (lambda p: p.write_text("{not json"), r"experts.json: not a readable experts' reference"),
        (
            lambda p: _experts(p.parents[1], "towel_fold", mujoco=4.1),
            r"experts.json: mujoco: expected a",
        ),
        (lambda p: p.write_text('{"force": {"n": 2}}'), r"experts.json: force: expected integers"),
    ],
)
def test_a_malformed_experts_reference_is_refused_by_file_and_field(tmp_path, write, message):
    pc.claim_settings(tmp_path, EVALS2, pc.PolicySettings())
    _job(tmp_path, "towel_fold", "reactive", 0, ["success", "x"])
    write(tmp_path / "towel_fold" / "experts.json")
    with pytest.raises(ValueError, match=message):
        pc.aggregate(tmp_path, tmp_path / "results", quick=False)
    with pytest.raises(ValueError, match=message):
        pc.expert_reference("towel_fold", tmp_path, quick=False)


def test_a_job_run_with_other_settings_is_refused_by_file(tmp_path):
    pc.claim_settings(tmp_path, EVALS2, pc.PolicySettings())
    _job(tmp_path, "hanoi_ring", "reactive", 0, ["success", "x"], force_lr_scale=5.0)
    with pytest.raises(ValueError, match=r"reactive_s0/eval.json: run with force_lr_scale=5.0, the study"):
        pc.aggregate(tmp_path, tmp_path / "results", quick=False)
    (pc.job_dir(tmp_path, "hanoi_ring", "reactive", 0) / "eval.json").unlink()
    _job(tmp_path, "hanoi_ring", "reactive", 1, ["success", "x"], force_hidden_dim=128)
    with pytest.raises(ValueError, match=r"reactive_s1/eval.json: run with force_hidden_dim=128, the study"):
        pc.aggregate(tmp_path, tmp_path / "results", quick=False)
    (pc.job_dir(tmp_path, "hanoi_ring", "reactive", 1) / "eval.json").unlink()
    _job(tmp_path, "hanoi_ring", "none", 0, ["success"])  # 1 rollout in a study of 2
    with pytest.raises(ValueError, match=r"none_s0/eval.json.reasons: expected a list of 2 strings"):
        pc.aggregate(tmp_path, tmp_path / "results", quick=False)


OK2 = ["success", "x"]
OK_EXPERT = {"successes": 1, "n": 2, "mean_score": 0.5}


@pytest.mark.parametrize(
    ("runs", "message"),
    [
        ({"hanoi_ring": [{"mode": "reactive"}]}, r"runs\.hanoi_ring\[0\]: missing seed, mean_score"),
        ({"hanoi_ring": [{**_run("reactive", 0, OK2), "mode": "x"}]}, r"\[0\]\.mode: expected one"),
        ({"hanoi_ring": [_run("none", -1, OK2)]}, r"\.seed: expected an integer >= 0, got -1"),
        ({"hanoi_ring": [{**_run("none", 0, OK2), "seed": True}]}, r"\.seed: expected an integer"),
        ({"hanoi_ring": [{**_run("none", 0, OK2), "success_rate": 2}]}, r"success_rate: expected"),
        ({"hanoi_ring": [{**_run("none", 0, OK2), "success_rate": 0.0}]}, "disagrees with its"),
        ({"hanoi_ring": [_run("none", 0, ["success"] * 3)]}, r"\.reasons: expected a list of 2 strings"),
        ({"hanoi_ring": [_run("none", 0, OK2), _run("none", 0, OK2)]}, r"\[1\]: a second none run of seed 0"),
        ({"mars": []}, r"runs\.mars: expected a list of runs"),
        ({"hanoi_ring": [{**_run("none", 0, OK2), "mujoco": 4.1}]}, r"\[0\]\.mujoco: expected a version"),
    ],
)
def test_a_malformed_report_is_refused_by_field(tmp_path, runs, message):
    _report(tmp_path, runs)
    with pytest.raises(ValueError, match=message):
        pc.aggregate(tmp_path / "work", tmp_path, quick=False)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            {"budget": {**dataclasses.asdict(EVALS2), "steps": "2500"}},
            r"budget\.steps: expected an integer >= 1",
        ),
        ({"budget": {"steps": 5}}, "budget: expected the fields episodes, steps"),
        ({"latency_offset": 1.7}, r"latency_offset: expected an integer >= 0, got 1.7"),
        ({"force_lr_scale": 0}, "force_lr_scale must be positive and finite"),
        ({"force_hidden_dim": 0}, r"force_hidden_dim: expected an integer >= 1, got 0"),
        ({"force_hidden_dim": "128"}, r"force_hidden_dim: expected an integer >= 1, got '128'"),
        (
            {"experts": {"hanoi_ring": {"force": {"successes": 5, "n": 4, "mean_score": 1}}}},
            r"experts\.hanoi_ring\.force",
        ),
        (
            {"experts": {"hanoi_ring": {"force": {"successes": True, "n": 4, "mean_score": 1}}}},
            r"integers successes",
        ),
        (
            {"experts": {"hanoi_ring": {"force": OK_EXPERT, "blind": OK_EXPERT, "mujoco": ""}}},
            r"experts\.hanoi_ring\.mujoco: expected a version string",
        ),
    ],
)
def test_a_report_with_bad_settings_is_refused_by_field(tmp_path, change, message):
    _report(tmp_path, {}, **change)
    with pytest.raises(ValueError, match=message):
        pc.published(tmp_path, "positive_control")


def test_an_unreadable_report_is_refused(tmp_path):
    (tmp_path / "positive_control.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"not a readable report .*move it aside"):
        pc.published(tmp_path, "positive_control")


def test_two_studies_compare_by_seed_and_episode(tmp_path):
    s, f = "success", "x"
    b4 = dataclasses.replace(pc.DEFAULT_BUDGET, evals=4)
    steps5000 = dataclasses.replace(b4, steps=5000)
    _report(
        tmp_path, {"hanoi_ring": [_run("reactive", 0, [f, f, f, f]), _run("reactive", 1, [s, f, f, f])]}, b=b4
    )
    longer = [
        _run("reactive", 0, [s, s, f, f]),
        _run("reactive", 1, [s, s, s, f]),
        _run("reactive", 2, [s] * 4),
    ]
    _report(tmp_path, {"hanoi_ring": longer}, "positive_control_s5000", steps5000)
    line = pc.compare(tmp_path, "hanoi_ring", ("s5000", "reactive"), (None, "reactive"))
    # Seeds 0 and 1 only: 0.50 - 0 and 0.75 - 0.25; pairs: 2 won on seed 0, 2 on seed 1, none lost;
    # sign test 2 * 0.5**4 = 0.125.
    assert "+0.50 success (paired over 2 seeds [0, 1], per seed +0.50, +0.50, sd 0.00)" in line
    assert "4 won, 0 lost, exact sign test p = 0.12" in line
    assert "t interval" not in line  # two seeds: no interval shown
    with pytest.raises(ValueError, match=r"no none run of hanoi_ring"):
        pc.compare(tmp_path, "hanoi_ring", ("s5000", "reactive"), (None, "none"))
    _report(tmp_path, {"hanoi_ring": [_run("reactive", 0, OK2)]}, "positive_control_e2", EVALS2)
    with pytest.raises(
        ValueError, match=r"scored with evals=2, positive_control with evals=4: their rollouts"
    ):
        pc.compare(tmp_path, "hanoi_ring", ("e2", "reactive"), (None, "reactive"))
    mj = [{**_run("reactive", 0, [s, f, f, f]), "mujoco": "4.2.0"}]
    _report(tmp_path, {"hanoi_ring": mj}, "positive_control_mj", b4)
    _report(tmp_path, {"hanoi_ring": [{**_run("reactive", 0, [f] * 4), "mujoco": "4.1.0"}]}, b=b4)
    with pytest.raises(
        ValueError, match=r"positive_control_mj MuJoCo 4.2.0; positive_control MuJoCo 4.1.0: the"
    ):
        pc.compare(tmp_path, "hanoi_ring", ("mj", "reactive"), (None, "reactive"))
    _report(tmp_path, {"hanoi_ring": [_run("reactive", 0, [f] * 4)]}, "positive_control_short", b4)
    _report(tmp_path, {"hanoi_ring": [_run("none", 5, [f] * 4)]}, "positive_control_s5", b4)
    with pytest.raises(ValueError, match=r"have no hanoi_ring seed in common"):
        pc.compare(tmp_path, "hanoi_ring", ("short", "reactive"), ("s5", "none"))
    b9 = dataclasses.replace(b4, max_steps=9)
    _report(tmp_path, {"hanoi_ring": [_run("none", 0, [f] * 4)]}, "positive_control_m", b9)
    with pytest.raises(
        ValueError, match=r"positive_control_short scored with max_steps=200, positive_control_m"
    ):
        pc.compare(tmp_path, "hanoi_ring", ("short", "reactive"), ("m", "none"))


def test_a_comparison_over_three_seeds_shows_the_t_interval_and_one_seed_none(tmp_path):
    s, f = "success", "x"
    b4 = dataclasses.replace(pc.DEFAULT_BUDGET, evals=4)
    base = [_run("none", k, [f] * 4) for k in range(3)]
    _report(tmp_path, {"hanoi_ring": base}, b=b4)
    lift = [
        _run("reactive", 0, [s, s, f, f]),
        _run("reactive", 1, [s, f, f, f]),
        _run("reactive", 2, [s, s, s, f]),
    ]
    _report(tmp_path, {"hanoi_ring": lift}, "positive_control_l", b4)
    line = pc.compare(tmp_path, "hanoi_ring", ("l", "reactive"), (None, "none"))
    # Diffs 0.50, 0.25, 0.75: mean 0.50, sd 0.25; t(2) = 4.303, half width 4.303 * 0.25 / sqrt(3) = 0.62.
    assert "+0.50 success (paired over 3 seeds [0, 1, 2], per seed +0.50, +0.25, +0.75, sd 0.25, " in line
    # The graded score of these runs is their success: the same figures again.
    assert (
        "95% t interval [-0.12, +1.12]), +0.50 graded score (per seed +0.50, +0.25, +0.75, sd 0.25," in line
    )
    assert "95% t interval [-0.12, +1.12]); same-episode pairs: 6 won, 0 lost" in line
    _report(tmp_path, {"hanoi_ring": lift[:1]}, "positive_control_one", b4)
    line = pc.compare(tmp_path, "hanoi_ring", ("one", "reactive"), (None, "none"))
    assert "+0.50 success (1 seed, seed 0), +0.50 graded score; same-episode pairs: 2 won, 0 lost" in line


def test_a_comparison_gives_the_graded_score_gap_apart_from_success(tmp_path):
    s, f = "success", "x"
    b4 = dataclasses.replace(pc.DEFAULT_BUDGET, evals=4)
    # Graded scores apart from success: 0.30 and 0.20 against 0.10 and 0.10; successes 1/4 each seed.
    base = [{**_run("none", k, [s, f, f, f]), "mean_score": 0.10} for k in range(2)]
    other = [{**_run("reactive", k, [s, f, f, f]), "mean_score": m} for k, m in ((0, 0.30), (1, 0.20))]
    _report(tmp_path, {"hanoi_ring": base}, b=b4)
    _report(tmp_path, {"hanoi_ring": other}, "positive_control_g", b4)
    line = pc.compare(tmp_path, "hanoi_ring", ("g", "reactive"), (None, "none"))
    # Score diffs 0.20, 0.10: mean 0.15, sd |0.20 - 0.10| / sqrt(2) = 0.07; no interval from two seeds.
    assert "+0.00 success (paired over 2 seeds [0, 1], per seed +0.00, +0.00, sd 0.00), " in line
    assert "+0.15 graded score (per seed +0.20, +0.10, sd 0.07); same-episode pairs: 0 won, 0 lost" in line


@pytest.mark.parametrize("content", ["{half", "[1, 2]"])
def test_an_unreadable_job_result_is_refused_naming_it(tmp_path, content):
    pc.claim_settings(tmp_path, EVALS2, pc.PolicySettings())
    bad = pc.job_dir(tmp_path, "hanoi_ring", "none", 0) / "eval.json"
    bad.parent.mkdir(parents=True)
    bad.write_text(content)
    with pytest.raises(ValueError, match=rf"{bad}: (not a readable job result|expected an object)"):
        pc.aggregate(tmp_path, tmp_path / "results", quick=False)
    with pytest.raises(ValueError, match=rf"{bad}: (not a readable job result|expected an object)"):
        pc.run_job("hanoi_ring", "none", 0, tmp_path, quick=True, configs=tmp_path / "missing")


def test_the_script_compares_two_studies(tmp_path, monkeypatch, capsys):
    b4 = dataclasses.replace(pc.DEFAULT_BUDGET, evals=4)
    _report(tmp_path, {"hanoi_ring": [_run("none", 0, ["success", "x", "x", "x"])]}, b=b4)
    _report(tmp_path, {"hanoi_ring": [_run("reactive", 0, ["success"] * 4)]}, "positive_control_l3", b4)
    cmd = ["--task", "hanoi_ring", "--results", str(tmp_path)]
    code, out, err = _script(monkeypatch, capsys, *cmd, "--compare", "l3:reactive", "none")
    assert code == 0, err
    assert "positive_control_l3 reactive − positive_control none: +0.75 success" in out
    assert "3 won, 0 lost" in out
    assert "l3: mode must be one of" in _refused(monkeypatch, capsys, *cmd, "--compare", "l3:fast", "none")
    assert "drop --quick" in _refused(
        monkeypatch, capsys, *cmd, "--compare", "l3:reactive", "none", "--quick"
    )


def _collected(base: Path, task: str, episodes, frames) -> Path:
    root = pc.data_root(base, task)
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"total_episodes": episodes, "total_frames": frames}))
    pc.steps.collected_marker(root).write_text("{}")
    return root


def test_the_report_names_the_demonstrations_the_jobs_trained_on(tmp_path):
    # The operator succeeded in 93 of the 100 episodes: the report says 93, from the dataset itself, and
    # keeps saying it when aggregated again without the work directory or without the task.
    work, results = tmp_path / "work", tmp_path / "results"
    pc.claim_settings(work, EVALS2, pc.PolicySettings())
    _job(work, "towel_fold", "reactive", 0, ["success", "x"])
    _collected(work, "towel_fold", 93, 8367)
    pc.aggregate(work, results, quick=False)
    said = (
        "Behaviour cloning on 93 robot demonstrations (8367 frames; the scripted operator succeeded in 93 "
        "of 100 episodes), 2500 steps"
    )
    assert said in (results / "positive_control.md").read_text()
    report = json.loads((results / "positive_control.json").read_text())
    assert report["demonstrations"] == {"towel_fold": {"episodes": 93, "frames": 8367}}
    pc.aggregate(tmp_path / "elsewhere", results, quick=False)
    assert said in (results / "positive_control.md").read_text()
    pc.aggregate(work, results, quick=False, tasks=("book_insertion",))
    assert said in (results / "positive_control.md").read_text()
    # This directory's data differs from what the report's runs trained on: refused, naming both.
    (work / "towel_fold" / "data_robot" / "meta" / "info.json").write_text(
        json.dumps({"total_episodes": 90, "total_frames": 8000})
    )
    with pytest.raises(
        ValueError,
        match=r"towel_fold: .*data_robot holds 90 demonstrations, 8000 frames; .*positive_control.json "
        r"demonstrations.towel_fold 93, 8367: the runs trained on other data",
    ):
        pc.aggregate(work, results, quick=False)
    # Every episode kept: only the frames are added; none recorded: the budget's count.
    other = tmp_path / "other"
    pc.claim_settings(other, EVALS2, pc.PolicySettings())
    _job(other, "book_insertion", "reactive", 0, ["success", "x"])
    _collected(other, "book_insertion", 100, 6416)
    pc.aggregate(other, tmp_path / "r2", quick=False)
    assert (
        "on 100 robot demonstrations (6416 frames), 2500"
        in (tmp_path / "r2" / "positive_control.md").read_text()
    )
    pc.steps.collected_marker(pc.data_root(other, "book_insertion")).unlink()  # not collected here
    pc.aggregate(other, tmp_path / "r3", quick=False)
    assert "on 100 robot demonstrations, 2500" in (tmp_path / "r3" / "positive_control.md").read_text()
    assert json.loads((tmp_path / "r3" / "positive_control.json").read_text())["demonstrations"] == {}


@pytest.mark.parametrize(
    ("demos", "message"),
    [
        (
            {"towel_fold": {"episodes": 101, "frames": 500}},
            r"demonstrations.towel_fold.episodes: 101, more than the 100 the budget attempts",
        ),
        (
            {"towel_fold": {"episodes": 5}},
            r"demonstrations.towel_fold: expected an object with episodes, frames",
        ),
        (
            {"towel_fold": {"episodes": 5, "frames": 4}},
            r"demonstrations.towel_fold.frames: expected an integer >= 5",
        ),
        ({"laundry": {"episodes": 5, "frames": 5}}, r"demonstrations.laundry: not a task, expected one of"),
        ([], r"demonstrations: expected an object by task, got list"),
    ],
)
def test_a_reports_malformed_demonstrations_are_refused_by_field(tmp_path, demos, message):
    _report(tmp_path, {"towel_fold": [_run("reactive", 0, OK2)]}, demonstrations=demos)
    with pytest.raises(ValueError, match=rf"positive_control.json: {message}"):
        pc.aggregate(tmp_path / "no_work_dir", tmp_path, quick=False)


def test_a_reports_demonstrations_keep_their_fields_only(tmp_path):
    demos = {"towel_fold": {"episodes": 93, "frames": 8367, "later": "field"}}
    _report(tmp_path, {"towel_fold": [_run("reactive", 0, OK2)]}, demonstrations=demos)
    pc.aggregate(tmp_path / "no_work_dir", tmp_path, quick=False)
    saved = json.loads((tmp_path / "positive_control.json").read_text())
    assert saved["demonstrations"] == {"towel_fold": {"episodes": 93, "frames": 8367}}


@pytest.mark.parametrize(
    ("info", "message"),
    [
        (
            {"total_episodes": 93, "total_frames": "many"},
            r"info.json: total_frames: expected an integer >= 93",
        ),
        ({"total_episodes": 300, "total_frames": 9000}, r"info.json: total_episodes: 300, more than the 100"),
        ({"total_frames": 9000}, r"info.json: total_episodes: expected an integer >= 1, got None"),
        ([1], r"info.json: expected an object with total_episodes, total_frames"),
        (
            None,
            r"info.json: not a readable dataset info .*; delete .*data_robot and .*data_robot.collected.json",
        ),
    ],
)
def test_a_malformed_dataset_info_is_refused_naming_the_file(tmp_path, info, message):
    pc.claim_settings(tmp_path, EVALS2, pc.PolicySettings())
    _job(tmp_path, "towel_fold", "reactive", 0, ["success", "x"])
    root = _collected(tmp_path, "towel_fold", 93, 8367)
    if info is None:
        (root / "meta" / "info.json").unlink()
    else:
        (root / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=rf"data_robot/meta/{message}"):
        pc.aggregate(tmp_path, tmp_path / "results", quick=False)


# ----- evaluation episodes drawn per seed (--per_seed_episodes) --------------------------------------------
PER_SEED = pc.PolicySettings(per_seed_episodes=True)


def test_a_per_seed_study_scores_seed_s_from_10000_plus_1000_s_and_records_it(tmp_path, monkeypatch):
    seen = []

    def evaluate_checkpoint(ckpt, task, env, n_rollouts, max_steps, seed):
        seen.append(seed)
        from lerobot_lift.online.evaluate import EvalResult

        return EvalResult(0.5, 0.0, [0.5] * n_rollouts, ["x"] * n_rollouts, [3] * n_rollouts, 0.0)

    monkeypatch.setattr(pc, "collect_data", lambda task, base, b: tmp_path / "data")
    monkeypatch.setattr(pc.steps, "train_policy", lambda out, *a, **k: out.mkdir(parents=True) or out / "m")
    monkeypatch.setattr(pc.steps, "evaluate_checkpoint", evaluate_checkpoint)
    b = pc.budget(True)
    # Seed 3 on its own episodes: 10000 + 1000 * 3 = 13000; under the default every seed from 10000.
    result = pc.run_job("hanoi_ring", "none", 3, tmp_path / "own", True, tmp_path, PER_SEED, b)
    pc.run_job("hanoi_ring", "none", 3, tmp_path / "shared", True, tmp_path, pc.PolicySettings(), b)
    assert seen == [13_000, 10_000]
    assert (result["per_seed_episodes"], result["eval_seed"]) == (True, 13_000)
    kept = json.loads((pc.job_dir(tmp_path / "shared", "hanoi_ring", "none", 3) / "eval.json").read_text())
    assert (kept["per_seed_episodes"], kept["eval_seed"]) == (False, 10_000)


def test_a_work_directory_refuses_the_other_choice_of_episodes_by_name_and_an_old_one_holds_shared(tmp_path):
    b = pc.budget(False)
    pc.claim_settings(tmp_path / "own", b, PER_SEED)
    with pytest.raises(ValueError, match="per_seed_episodes=True, this run asks for per_seed_episodes=False"):
        pc.claim_settings(tmp_path / "own", b, pc.PolicySettings())
    assert pc.recorded(tmp_path / "own", quick=False) == (b, PER_SEED)
    # A record from before the option: the shared episodes.
    (tmp_path / "old").mkdir()
    old = {**dataclasses.asdict(pc.DEFAULT_BUDGET), "latency_offset": 0, "force_lr_scale": 1.0}
    (tmp_path / "old" / pc.SETTINGS).write_text(json.dumps(old))
    with pytest.raises(ValueError, match="per_seed_episodes=False, this run asks for per_seed_episodes=True"):
        pc.claim_settings(tmp_path / "old", b, PER_SEED)
    assert pc.recorded(tmp_path / "old", quick=False) == (b, pc.PolicySettings())
    with pytest.raises(ValueError, match="per_seed_episodes must be true or false, got 1"):
        pc.PolicySettings(per_seed_episodes=1)


def test_a_report_refuses_the_other_choice_of_episodes_and_an_old_one_holds_shared(tmp_path):
    _report(tmp_path, {"hanoi_ring": [_run("none", 0, OK2)]})  # from before the option
    assert (
        pc.published(tmp_path, "positive_control", EVALS2, pc.PolicySettings())["policy"]
        == pc.PolicySettings()
    )
    with pytest.raises(ValueError, match="per_seed_episodes=False, this one has per_seed_episodes=True"):
        pc.published(tmp_path, "positive_control", EVALS2, PER_SEED)
    _report(tmp_path, {}, "positive_control_v3", per_seed_episodes=True)
    with pytest.raises(ValueError, match="per_seed_episodes=True, this one has per_seed_episodes=False"):
        pc.published(tmp_path, "positive_control_v3", EVALS2, pc.PolicySettings())
    _report(tmp_path, {}, "positive_control_bad", per_seed_episodes="yes")
    with pytest.raises(ValueError, match="per_seed_episodes: expected true or false, got 'yes'"):
        pc.published(tmp_path, "positive_control_bad")


def test_a_per_seed_report_says_which_episodes_each_seed_and_the_experts_were_scored_on(tmp_path):
    s, f = "success", "x"
    for name, policy in (("own", PER_SEED), ("shared", pc.PolicySettings())):
        work = tmp_path / name
        pc.claim_settings(work, EVALS2, policy)
        for seed in (0, 1):
            for mode, reasons in (("reactive", [s, f]), ("none", [f, f])):
                extra = (
                    {"per_seed_episodes": True, "eval_seed": 10_000 + 1000 * seed} if name == "own" else {}
                )
                _job(work, "hanoi_ring", mode, seed, reasons, **extra)
        _experts(work, "hanoi_ring")
        pc.aggregate(work, tmp_path / "r", quick=False, tasks=("hanoi_ring",), name=name)
    own = (tmp_path / "r" / "positive_control_own.md").read_text()
    assert "2 evaluation rollouts per seed, each seed on its own episodes (seed s from 10000 + 1000 s)" in own
    assert "The scripted experts are scored on the shared episodes (from 10000, seed 0's)" in own
    assert json.loads((tmp_path / "r" / "positive_control_own.json").read_text())["per_seed_episodes"] is True
    shared = (tmp_path / "r" / "positive_control_shared.md").read_text()
    assert "2 evaluation rollouts per seed, every seed on the same episodes (from 10000)" in shared
    assert "scripted experts are scored on the shared" not in shared
    # The gaps stay paired: same seed, same episodes (+0.5 in each seed).
    assert "+0.50 success (paired over 2 seeds, sd 0.00" in own
    # A job scored on the shared episodes is not pooled into the per-seed study, nor one of another seed's.
    _job(tmp_path / "own", "hanoi_ring", "newest_frame", 0, [s, f])
    with pytest.raises(
        ValueError, match="run with per_seed_episodes=None, the study with per_seed_episodes=True"
    ):
        pc.aggregate(tmp_path / "own", tmp_path / "r", quick=False, tasks=("hanoi_ring",), name="own")
    (pc.job_dir(tmp_path / "own", "hanoi_ring", "newest_frame", 0) / "eval.json").unlink()
    _job(tmp_path / "own", "hanoi_ring", "newest_frame", 1, [s, f], per_seed_episodes=True, eval_seed=10_000)
    with pytest.raises(ValueError, match="episodes from 10000, the study's seed 1 on those from 11000"):
        pc.aggregate(tmp_path / "own", tmp_path / "r", quick=False, tasks=("hanoi_ring",), name="own")


def test_studies_scored_on_other_episodes_do_not_compare(tmp_path):
    runs = {"hanoi_ring": [_run("reactive", 0, OK2)]}
    _report(tmp_path, runs)
    _report(tmp_path, runs, "positive_control_v3", per_seed_episodes=True)
    with pytest.raises(
        ValueError, match="per_seed_episodes=True, positive_control with per_seed_episodes=False"
    ):
        pc.compare(tmp_path, "hanoi_ring", ("v3", "reactive"), (None, "reactive"))


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--per_seed_episodes"], "--per_seed_episodes make another study: give it a --name"),
        (["--aggregate", "--per_seed_episodes", "--name", "v3"], "drop --per_seed_episodes"),
        (["--compare", "reactive", "none", "--per_seed_episodes"], "drop --per_seed_episodes"),
    ],
)
def test_the_script_takes_per_seed_episodes_as_a_named_study_setting(
    tmp_path, monkeypatch, capsys, argv, message
):

    monkeypatch.setattr(sys, "argv", [str(SCRIPT), "--out", str(tmp_path), "--results", str(tmp_path), *argv])
    with pytest.raises(SystemExit) as exit_:
        runpy.run_path(str(SCRIPT), run_name="__main__")
    assert exit_.value.code == 2 and message in capsys.readouterr().err
