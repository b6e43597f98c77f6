"""The run's figures (issue 15): computed once from the files, the same in the live line and the summary.

The resumed run is the real actor (lift_dagger on LeRobot's sim robot: its loop, D_f, log and summary) on
the tiny stage one, with an operator that always takes over, and no learner; the "kill" is the first actor
stopping after two rollouts, the second resuming on the same workdir.
"""

from __future__ import annotations

import json
import re

import pytest
from lift_test_utils import paths_only_config, run_stand_in_actor

from lerobot_lift.online.config import DAggerConfig
from lerobot_lift.online.rollout_log import BUDGET_REASON, read_jsonl
from lerobot_lift.online.status import RunStatus, run_status, summary_lines

STEPS = 10  # per rollout


def _cfg(workdir, stage1="stage1", **actor) -> DAggerConfig:
    return DAggerConfig.from_dict(
        {
            "name": "t",
            "task": "book_insertion",
            "workdir": str(workdir),
            "offline": {"repo_id": "local/dv", "root": str(workdir / "dv")},
            "initial_policy": str(workdir / stage1),
            "env": {"image_size": 32},
            "actor": {"max_steps": STEPS, **actor},
        }
    )


@pytest.fixture(scope="module")
def resumed(tmp_path_factory, book_stage_one):
    """Two rollouts (20 samples), then a resumed actor with a budget of 35: one more whole rollout, one
    cut at the budget."""
    workdir = tmp_path_factory.mktemp("resumed") / "run"
    stage1 = book_stage_one["stage1"]
    first = _cfg(workdir, stage1, max_rollouts=2, max_online_samples=None)
    run_stand_in_actor(first)
    second = _cfg(workdir, stage1, max_online_samples=35)
    run_stand_in_actor(second)
    return second


def test_the_resumed_actor_stops_at_the_sample_budget_and_says_so(resumed):
    rollouts = read_jsonl(resumed.actor_dir / "rollouts.jsonl")
    assert [r["rollout"] for r in rollouts] == [0, 1, 2, 3]
    assert [r["online_samples"] for r in rollouts] == [10, 20, 30, 35]
    assert rollouts[-1]["reason"] == BUDGET_REASON
    info = json.loads((resumed.online_root / "meta" / "info.json").read_text())
    assert info["total_frames"] == 35  # not a frame past the budget
    assert summary_lines(resumed)[0] == (
        "actor: 4 rollouts, 35 online samples: the budget of 35 reached (the last rollout cut at the budget)"
    )


def test_after_a_resume_mean_rollout_and_samples_are_the_same_in_status_summary_and_actor_summary(resumed):
    rollouts = read_jsonl(resumed.actor_dir / "rollouts.jsonl")
    mean_s = sum(r["duration_s"] for r in rollouts) / len(rollouts)  # all four, not this run's two
    actor_summary = json.loads((resumed.actor_dir / "actor_summary.json").read_text())
    assert actor_summary["mean_rollout_s"] == pytest.approx(mean_s)
    assert actor_summary["online_samples"] == 35
    lines = summary_lines(resumed)
    assert f"mean rollout {mean_s:.2f} s over all 4" in lines[1]
    swap = actor_summary["mean_load_s"] / mean_s
    assert f"= {swap:.1%} of a mean rollout" in lines[2]
    status = run_status(resumed)
    assert status.online_samples == 35 and status.rollouts == 4
    assert "online samples 35 " in status.line() and "35 online samples" in lines[0]


def test_summary_of_a_run_without_rollouts_prints_no_fractions(tmp_path):
    lines = summary_lines(_cfg(tmp_path / "run"))
    assert lines == ["actor: no rollout finished; D_f holds 0 samples"]


def test_live_score_shows_the_autonomous_score_beside_the_rescued_one(tmp_path):
    cfg = _cfg(tmp_path / "run")
    cfg.actor_dir.mkdir(parents=True)
    records = [  # the last five: two without intervention (0.2, 0.4), three rescued (1.0); a cut one
        {"score": 0.9, "interventions": 0},
        {"score": 0.2, "interventions": 0},
        {"score": 1.0, "interventions": 7},
        {"score": 0.4, "interventions": 0},
        {"score": 1.0, "interventions": 3},
        {"score": 1.0, "interventions": 9},
        {"score": 0.0, "interventions": 2, "reason": BUDGET_REASON},
    ]
    lines = [
        json.dumps({"rollout": i, "checkpoint_step": 0, "online_samples": 10 * i, **r})
        for i, r in enumerate(records)
    ]
    (cfg.actor_dir / "rollouts.jsonl").write_text("\n".join(lines) + "\n")
    status = run_status(cfg)
    assert isinstance(status, RunStatus)
    assert status.recent_score == pytest.approx(0.72) and status.recent_autonomous == pytest.approx(0.3)
    assert re.search(r"score\(last 5\) 0\.72 with rescues, 0\.30 autonomous \(2 of them\)", status.line())


def _write_json(path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def test_a_run_is_finished_only_with_d_fs_own_count_at_the_budget_and_the_actors_summary(tmp_path):
    from lerobot_lift.online.status import ACTOR_SUMMARY, finished

    cfg = _cfg(tmp_path / "run", max_online_samples=60)
    assert finished(cfg) is None  # nothing yet
    # The rollout log says 60, but D_f's metadata is missing or cut: not finished (the log is no D_f).
    _write_json(cfg.actor_dir / "rollouts.jsonl", {"online_samples": 60})
    assert finished(cfg) is None
    (cfg.online_root / "meta").mkdir(parents=True)
    (cfg.online_root / "meta" / "info.json").write_text('{"total_frames": 6')
    assert finished(cfg) is None
    _write_json(cfg.online_root / "meta" / "info.json", {"total_frames": 59})
    assert finished(cfg) is None  # short of the budget
    _write_json(cfg.online_root / "meta" / "info.json", {"total_frames": 60})
    assert finished(cfg) is None  # the actor did not end cleanly: no summary
    _write_json(cfg.actor_dir / ACTOR_SUMMARY, {})
    assert finished(cfg).startswith("D_f holds 60 online samples of a 60 budget")
    assert finished(_cfg(tmp_path / "run", max_online_samples=None)) is None  # no budget: never done


def test_an_offline_run_is_finished_at_its_learner_steps(tmp_path):
    from lerobot_lift.online.status import finished

    cfg = paths_only_config(tmp_path, mode="offline", learner={"steps": 20})
    ckpts = cfg.learner_dir / "checkpoints"
    (ckpts / "000010").mkdir(parents=True)
    (ckpts / "last").symlink_to("000010")
    assert finished(cfg) is None
    (ckpts / "000020").mkdir()
    (ckpts / "last").unlink()
    (ckpts / "last").symlink_to("000020")
    assert finished(cfg) == "the learner's last checkpoint is step 20 of 20"
