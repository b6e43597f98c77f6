"""Scripted experts: success rate, taking over mid-episode (DAgger corrections) and the deviation API."""

import numpy as np
import pytest

from lerobot_lift.sim import GYM_IDS, make_env
from lerobot_lift.sim.experts import EXPERTS, HanoiExpert, make_expert

TASKS = list(GYM_IDS)


def _finish(env, expert, steps_left: int) -> dict:
    info = {}
    for _ in range(steps_left):
        _, _, terminated, truncated, info = env.step(expert.act(env))
        if terminated or truncated:
            break
    return info


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds_on_at_least_9_of_10_seeds(task):
    env = make_env(task, obs_type="state")
    expert = make_expert(task)
    successes = 0
    for seed in range(10):
        env.reset(seed=seed)
        expert.reset()
        successes += bool(_finish(env, expert, 1200).get("is_success"))
    assert successes >= 9, f"{task}: {successes}/10"


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_expert_takes_over_from_states_another_policy_drove_to(task):
    """Random perturbations first (as a poor learned policy would drive), then the expert from that state."""
    env = make_env(task, obs_type="state")
    expert = make_expert(task)
    rng = np.random.default_rng(0)
    alive, successes = 0, 0
    for seed in range(4 if task == "towel_fold" else 12):
        env.reset(seed=100 + seed)
        expert.reset()
        ended = False
        for _ in range(int(rng.integers(3, 30))):
            action = rng.uniform(-0.5, 0.5, 7)
            action[6] = rng.choice([-1.0, 1.0]) if task == "towel_fold" else 1.0
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:  # e.g. the perturbation itself knocked the book into a neighbour
                ended = True
                break
        if ended:
            continue
        alive += 1
        successes += bool(_finish(env, expert, 1000).get("is_success"))
    assert alive >= 3
    assert successes >= 0.9 * alive, f"{task}: {successes}/{alive}"


@pytest.mark.parametrize("task", TASKS)
def test_deviation_is_zero_for_the_expert_plan_and_grows_away_from_it(task):
    env = make_env(task, obs_type="state")
    expert = make_expert(env)
    env.reset(seed=0)
    for _ in range(3):
        env.step(expert.act(env))
    plan = expert.act(env)
    assert plan.shape == (7,) and plan.dtype == np.float32
    assert expert.deviation(env, plan) == 0.0
    flipped_gripper = plan.copy()
    flipped_gripper[6] = -np.sign(plan[6]) if plan[6] else 1.0
    assert expert.deviation(env, flipped_gripper) == pytest.approx(0.5 * abs(flipped_gripper[6] - plan[6]))
    other = np.clip(plan + np.array([0.6, -0.8, 0, 0, 0, 0, 0], np.float32), -1, 1)
    assert expert.deviation(env, other) == pytest.approx(np.linalg.norm(other[:6] - plan[:6]), abs=1e-6)
    # Asking again at the same step returns the same plan (memory advances once per env step).
    np.testing.assert_array_equal(expert.act(env), plan)


def test_make_expert_by_name_and_by_env_and_its_errors():
    assert set(EXPERTS) == set(TASKS)
    assert isinstance(make_expert("hanoi_ring"), HanoiExpert)
    env = make_env("book_insertion", obs_type="state")
    assert make_expert(env).task == "book_insertion"
    with pytest.raises(ValueError, match="No expert for task 'laundry'"):
        make_expert("laundry")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="drives 'hanoi_ring'"):
        make_expert("hanoi_ring").act(env)
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        make_expert(env).deviation(env, np.zeros(3))


def test_hanoi_expert_feels_a_jam_and_recovers():
    """With a deliberate 3 mm aiming error the ring lands on the pole top; the wrench makes the expert back off."""
    env = make_env("hanoi_ring", obs_type="state")
    expert = HanoiExpert(approach_error=(0.003, 0.0))
    env.reset(seed=0)
    expert.reset()
    info = _finish(env, expert, 300)
    assert expert.backoffs >= 1 and info["is_success"]
