"""The benchmark's own proof that force is necessary, per task: the force-using expert succeeds, its force-blind
twin (same perception noise, wrench ignored) does measurably worse, and a state-only script fails.

Each test prints its table (``pytest -s`` shows it); ``python -m lerobot_lift.sim.necessity`` prints it for more
seeds (docs/sim.md has those numbers).
"""

import pytest
from scipy import stats

from lerobot_lift.sim.necessity import evaluate, format_table, wilson_interval

# Episodes per controller: the state-only script on 20 seeds everywhere; the experts on 20 seeds for the rigid
# tasks and 10 for the cloth (its physics is the slow one).
SEEDS = {"book_insertion": 20, "hanoi_ring": 20, "towel_fold": 10}
STALL = {"book_insertion": 300, "hanoi_ring": 300, "towel_fold": 150}
# The blind twin's successes on these seeds as calibrated (MuJoCo 4.0-4.1: book 8/20, Hanoi 2/20, towel 1/10;
# the towel's rate over more episodes is about 0.4, docs/sim.md), plus a little slack. MuJoCo 4.2.0's cloth
# contacts flipped 3 towel seeds, which the gap and the Fisher test below still let through.
MAX_BLIND_SUCCESSES = {"book_insertion": 10, "hanoi_ring": 4, "towel_fold": 2}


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


@pytest.mark.slow
@pytest.mark.parametrize("task", list(SEEDS))
def test_force_is_necessary(task):
    n = SEEDS[task]
    force = evaluate(task, "force", range(n), STALL[task])
    blind = evaluate(task, "blind", range(n), STALL[task])
    state = evaluate(task, "state_only", range(20), STALL[task])
    print("\n" + format_table([force, blind, state]))
    assert force.success_rate >= 0.9, "the force-using expert must solve the task"
    assert blind.success_rate <= force.success_rate - 0.3, "force-blind must do clearly worse"
    assert fisher_one_sided(force.successes, n, blind.successes, n) < 0.01
    assert blind.successes <= MAX_BLIND_SUCCESSES[task], "the blind twin does better than calibrated"
    assert state.success_rate <= 0.2, "the arm's own position and the nominal layout must not solve it"
