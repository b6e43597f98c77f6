"""``lift-dagger``'s refusals that need no run: a bad config caught by the dry run, and one run per workdir.

Fast (no policy, no sim rollout), unlike the end-to-end runs of test_online_dagger.py.
"""

from __future__ import annotations

import re

import pytest
from lift_test_utils import REPO_ROOT

from lerobot_lift.scripts import lift_dagger

PRESET = REPO_ROOT / "configs" / "dagger" / "lift.json"


def dry_run(tmp_path, *sets: str) -> None:
    argv = ["--config", str(PRESET), "--dry-run", "--set", f"workdir={tmp_path / 'run'}"]
    for item in sets:
        argv += ["--set", item]
    lift_dagger.main(argv)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("learner.push_every=0", r"learner\.push_every must be a positive int, got 0"),
        ("learner.batch_size=-1", r"learner\.batch_size must be a positive int, got -1"),
        ("learner.keep_checkpoints=-2", r"learner\.keep_checkpoints must be an int >= 0"),
        ("actor.max_online_samples=0", r"actor\.max_online_samples must be a positive int or null, got 0"),
        ("actor.max_rollouts=-3", r"actor\.max_rollouts must be a positive int or null"),
        ("actor.max_online_samples=abc", r"`actor\.max_online_samples`: .*Couldn't parse 'abc' into an int"),
        ("actor.max_rollouts=many", r"`actor\.max_rollouts`: .*Couldn't parse 'many'"),
    ],
)
def test_dry_run_refuses_bad_budgets_and_push_every_by_name(tmp_path, capsys, override, message):
    with pytest.raises(SystemExit) as exit_info:
        dry_run(tmp_path, override)
    assert exit_info.value.code == 2
    assert re.search(message, capsys.readouterr().err, flags=re.DOTALL)
    assert not (tmp_path / "run").exists()  # refused before anything is written


def test_dry_run_of_a_valid_config_prints_the_plan(tmp_path, capsys):
    dry_run(tmp_path, "actor.max_online_samples=500", "actor.max_rollouts=null")
    out = capsys.readouterr().out
    assert "online samples 500" in out and "push every 100 learner steps" in out
