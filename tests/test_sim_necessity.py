"""The benchmark's own proof that force is necessary, per task: the force-using expert succeeds, its force-blind
twin (same perception noise, wrench ignored) does measurably worse, and every red-team script (state only,
written to win without force) fails; the one that senses contact from the arm's lag, a force sensor of its own,
stays clearly below the force-using expert.

Each test prints its table (``pytest -s`` shows it); ``python -m lerobot_lift.sim.necessity`` prints it on 30
seeds (docs/sim.md has those numbers).
"""

import numpy as np
import pytest
from scipy import stats

from lerobot_lift.keys import ENV_AGENT_POS
from lerobot_lift.sim import red_team
from lerobot_lift.sim.necessity import FIRST_SEED, RED_TEAM_MAX, evaluate, format_table, wilson_interval

# Episodes per controller, from FIRST_SEED: 20 for the rigid tasks, 10 for the cloth (its physics is the slow one).
SEEDS = {"book_insertion": 20, "hanoi_ring": 20, "towel_fold": 10}
STALL = {"book_insertion": 300, "hanoi_ring": 300, "towel_fold": 150}
# The blind twin's successes on these seeds as calibrated (book 4/20, Hanoi 5/20, towel 3/10), plus slack.
MAX_BLIND_SUCCESSES = {"book_insertion": 6, "hanoi_ring": 7, "towel_fold": 4}


def fisher_one_sided(a_success: int, a_n: int, b_success: int, b_n: int) -> float:
    """P(the first group has at least ``a_success`` successes | both groups' totals), Fisher's exact test:
    how likely the first group's lead is if both succeed equally often."""
    table = [[a_success, a_n - a_success], [b_success, b_n - b_success]]
    return float(stats.fisher_exact(table, alternative="greater").pvalue)


def test_fisher_test_matches_a_hand_worked_case():
    # 3/3 vs 0/3: the first group takes all 3 successes; C(3,3) C(3,0) / C(6,3) = 1 / 20.
    assert fisher_one_sided(3, 3, 0, 3) == pytest.approx(0.05)
    assert fisher_one_sided(1, 2, 1, 2) == pytest.approx(5 / 6)  # (C(2,1)C(2,1) + C(2,2)C(2,0)) / C(4,2)


def test_wilson_interval_matches_a_hand_worked_case():
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)


def test_every_task_has_the_four_red_team_scripts():
    assert set(red_team.RED_TEAM) == {"drop", "blind_push", "stall_search", "mean_demo"}
    for task, scripts in red_team.SCRIPTS.items():
        assert set(scripts) | {"mean_demo"} == set(red_team.RED_TEAM), task


def test_the_harness_hands_a_script_the_arms_pose_alone(monkeypatch):
    """What reaches a red-team script through ``evaluate`` is ``agent_pos`` and nothing else (no wrench, no
    image), on every step, and a script acts on that alone."""
    seen = []

    class Spy(red_team.Script):
        def run(self, start):
            for _ in range(3):
                seen.append(set(self.obs))
                yield red_team.down_action(np.zeros(3), 0.0, 0.01)

    monkeypatch.setitem(red_team.SCRIPTS["book_insertion"], "drop", Spy)
    result = evaluate("book_insertion", "drop", [FIRST_SEED])
    assert result.outcomes[0].reason == "script_done" and seen == [{ENV_AGENT_POS}] * 3
    pose = np.array([0.35, 0.0, 0.25, np.pi, 0.0, 0.0, 0.1], np.float32)
    for task, scripts in red_team.SCRIPTS.items():
        for name, make in scripts.items():
            first = [make().act({ENV_AGENT_POS: pose}) for _ in range(2)]
            assert first[0].shape == (7,) and np.array_equal(first[0], first[1]), (task, name)


@pytest.mark.slow
@pytest.mark.parametrize("task", list(SEEDS))
def test_force_is_necessary(task):
    n = SEEDS[task]
    seeds = range(FIRST_SEED, FIRST_SEED + n)
    force = evaluate(task, "force", seeds, STALL[task])
    blind = evaluate(task, "blind", seeds, STALL[task])
    team = {name: evaluate(task, name, seeds, STALL[task]) for name in red_team.RED_TEAM}
    print("\n" + format_table([force, blind, *team.values()]))
    assert force.success_rate >= 0.9, "the force-using expert must solve the task"
    assert blind.success_rate <= force.success_rate - 0.3, "force-blind must do clearly worse"
    assert fisher_one_sided(force.successes, n, blind.successes, n) < 0.01
    assert blind.successes <= MAX_BLIND_SUCCESSES[task], "the blind twin does better than calibrated"
    for name, result in team.items():
        if name in red_team.PROPRIOCEPTIVE:  # a force sensor made of the arm's lag: below the expert
            assert result.successes <= force.successes - 0.2 * n, f"{name} recovers what force gives"
        else:
            assert result.success_rate <= RED_TEAM_MAX, f"{name} wins {task} without force"
