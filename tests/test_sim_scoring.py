"""Graded scores: every level is reached by the expert and scored exactly; the failure modes end episodes."""

import numpy as np
import pytest

from lerobot_lift.sim import make_env
from lerobot_lift.sim.env import LiftEnv
from lerobot_lift.sim.experts import make_expert
from lerobot_lift.sim.rotations import euler_to_ee

HOLD_CLOSED = np.array([0, 0, 0, 0, 0, 0, 1.0])


def _run_expert(task: str, seed: int, on_step=None) -> tuple[list[float], dict]:
    env = make_env(task, obs_type="state")
    expert = make_expert(task)
    env.reset(seed=seed)
    expert.reset()
    scores = []
    while True:
        _, _, terminated, truncated, info = env.step(expert.act(env))
        scores.append(info["score"])
        if on_step is not None:
            on_step(env.unwrapped, info)
        if terminated or truncated:
            return scores, info


def _levels(scores: list[float]) -> list[float]:
    """Distinct successive values of the score sequence."""
    return [s for i, s in enumerate(scores) if i == 0 or s != scores[i - 1]]


def test_book_levels_are_reached_in_order_and_scored_exactly():
    checks = {}

    def check(env, info):
        t = env.lift_task
        if info["score"] == 0.5 and 0.5 not in checks:
            # 0.5: released, standing on the board inside the slot, no side collision on the way.
            checks[0.5] = (not t.book_held(), t.on_board(), abs(t.book_pose()[0][1] - t.slot_y) < 0.022)
        if info["score"] == 1.0:
            checks[1.0] = t.spine_x() > t.shelf_front - 0.005

    scores, info = _run_expert("book_insertion", seed=3, on_step=check)
    assert _levels([0.0, *scores]) == [0.0, 0.5, 1.0]
    assert checks[0.5] == (True, True, True) and checks[1.0]
    assert info["reason"] == "success" and info["is_success"]


def test_hanoi_is_binary_and_scores_only_a_seated_ring():
    checks = []

    def check(env, info):
        t = env.lift_task
        pos, _ = t.ring_pose()
        checks.append((info["score"], pos[2] - 0.004 - t.base_top, np.linalg.norm(pos[:2] - t.pole_xy)))

    scores, _ = _run_expert("hanoi_ring", seed=2, on_step=check)
    assert _levels([0.0, *scores]) == [0.0, 1.0]
    score, gap, radial = checks[-1]
    assert score == 1.0 and gap < 0.003 and radial < 0.007
    assert all(s == 0.0 for s, g, _ in checks[:-1])


@pytest.mark.slow
def test_towel_levels_are_reached_in_order_and_scored_exactly():
    seen = {}

    def check(env, info):
        t = env.lift_task
        s = info["score"]
        if s in seen:
            return
        if s in (0.25, 0.75):
            seen[s] = t.grasped_corner() >= 0  # holding a corner
        elif s in (0.5, 1.0):
            seen[s] = t.grasped < 0  # let go, corner laid on its opposite

    scores, info = _run_expert("towel_fold", seed=0, on_step=check)
    assert _levels([0.0, *scores]) == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert seen == {0.25: True, 0.5: True, 0.75: True, 1.0: True}
    assert info["reason"] == "success"


def test_towel_closing_in_the_air_is_an_empty_grasp():
    env = LiftEnv("towel_fold", obs_type="state")
    env.reset(seed=0)
    for _ in range(3):  # close 5 cm above the corner
        _, _, _, _, info = env.step(HOLD_CLOSED)
    assert env.lift_task.grasped == -1 and info["score"] == 0.0
    # Coming down with the jaws already closed does not pinch either: they must open and close on the cloth.
    for _ in range(8):
        _, _, _, _, info = env.step(np.array([0, 0, 0.4, 0, 0, 0, 1.0]))
    assert -env.wrench[2] > 1.0  # pressing on the towel
    assert env.lift_task.grasped == -1 and info["score"] == 0.0


def _centre_over_slot(env: LiftEnv) -> None:
    t = env.lift_task
    env.step(np.array([0, -(t.slot_y - t.book_pose()[0][1]) / 0.02, 0, 0, 0, 0, 1.0]))


def test_book_side_collision_ends_the_episode():
    env = LiftEnv("book_insertion", obs_type="state")
    env.reset(seed=0)
    _centre_over_slot(env)
    t = env.lift_task
    while t.book_bottom() > t.neighbour_top - 0.03:
        env.step(np.array([0, 0, 0.5, 0, 0, 0, 1.0]))
    for _ in range(10):  # sideways into the neighbour
        _, _, terminated, _, info = env.step(np.array([0, 0.5, 0, 0, 0, 0, 1.0]))
        if terminated:
            break
    assert info["reason"] == "side_collision" and info["score"] == 0.0


def test_book_released_in_mid_air_ends_the_episode():
    env = LiftEnv("book_insertion", obs_type="state")
    env.reset(seed=0)
    _, _, terminated, _, info = env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    assert terminated and info["reason"] == "released_midair" and info["score"] == 0.0


def test_hanoi_dropping_the_ring_off_the_pole_ends_the_episode():
    env = LiftEnv("hanoi_ring", obs_type="state")
    env.reset(seed=0)
    for _ in range(4):  # 8 cm sideways, off the base
        env.step(np.array([0, 1.0, 0, 0, 0, 0, 1.0]))
    for _ in range(20):
        _, _, terminated, _, info = env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        if terminated:
            break
    assert info["reason"] == "ring_dropped" and info["score"] == 0.0


def test_hanoi_pushing_on_a_jammed_ring_trips_the_safety_stop():
    env = LiftEnv("hanoi_ring", obs_type="state", safety_wrench_threshold=20.0)
    env.reset(seed=0)
    t = env.lift_task
    # Put the ring's body (not its hole) over the pole, 5 mm off axis, then push down regardless.
    pos, _ = t.ring_pose()
    offset = t.pole_xy + np.array([0.005, 0.0]) - pos[:2]
    target = env.robot.tcp_pos + np.array([offset[0], offset[1], 0.0])
    for _ in range(3):
        env.step(env.robot.action_towards(target, euler_to_ee(np.zeros(3)), 0.0))
    for _ in range(30):
        _, _, terminated, _, info = env.step(np.array([0, 0, 0.5, 0, 0, 0, 1.0]))
        if terminated:
            break
    assert info["reason"] == "safety_wrench" and info["score"] == 0.0
