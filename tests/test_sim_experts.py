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


@pytest.mark.parametrize("task", TASKS)
def test_the_force_blind_twin_perceives_exactly_what_the_expert_perceives(task):
    """Same episode, same noisy estimates: the twins differ only in reading the wrench."""
    env = make_env(task, obs_type="state")
    beliefs = []
    for use_force in (True, False):
        env.reset(seed=7)
        expert = make_expert(task, use_force=use_force)
        expert.act(env)
        beliefs.append(vars(expert.belief))
    for key, value in beliefs[0].items():
        np.testing.assert_array_equal(value, beliefs[1][key])
    env.reset(seed=8)
    other = make_expert(task)
    other.act(env)
    assert any(not np.array_equal(v, vars(other.belief)[k]) for k, v in beliefs[0].items())
    env.close()


def test_the_experts_perception_is_noisy_more_in_depth_than_sideways():
    from lerobot_lift.sim.experts import BookExpert

    env = make_env("book_insertion", obs_type="state")
    errors = []
    for seed in range(30):
        env.reset(seed=seed)
        expert = BookExpert()
        expert.act(env)
        w, b = env.unwrapped.lift_task.world, expert.belief
        errors.append((b.slot_y - w.slot_y, b.floor_z - w.floor_z, b.stop_x - w.stop_x))
    lateral, floor, stop = np.std(errors, axis=0)
    assert 0.001 < lateral < 0.004 and floor > 2 * lateral and stop > 2 * lateral
    env.reset(seed=0)
    perfect = BookExpert(perception_scale=0.0)
    perfect.act(env)
    assert perfect.belief.floor_z == env.unwrapped.lift_task.world.floor_z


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
        if task == "book_insertion" and not env.unwrapped.lift_task.book_held():
            continue  # the perturbation let go of the book in mid air: a drop, whoever acts next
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


def test_hanoi_expert_feels_the_pole_top_and_finds_the_pole():
    """With a deliberate 3 mm aiming error the ring lands on the pole top; the wrench makes the expert lift, shift
    towards the pole (read from where the push acts) and try again."""
    env = make_env("hanoi_ring", obs_type="state")
    expert = HanoiExpert(approach_error=(0.003, 0.0), perception_scale=0.0)
    env.reset(seed=0)
    expert.reset()
    info = _finish(env, expert, 300)
    assert expert.landings >= 1 and info["is_success"]
    # Blind, the same aiming error is not felt: the ring is pushed onto the pole top and the episode fails.
    blind = HanoiExpert(approach_error=(0.003, 0.0), perception_scale=0.0, use_force=False)
    env.reset(seed=0)
    assert not _finish(env, blind, 300).get("is_success")
