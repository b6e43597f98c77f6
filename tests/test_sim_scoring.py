"""Graded scores: every level is reached by the expert and scored exactly; failures are physical and recoverable
where a real one is (a brush, a drop), and end the episode only when large or persistent."""

import numpy as np
import pytest

from lerobot_lift.sim import make_env
from lerobot_lift.sim.env import LIFTEnv
from lerobot_lift.sim.experts import make_expert
from lerobot_lift.sim.robot import MAX_OPENING
from lerobot_lift.sim.rotations import euler_to_ee
from lerobot_lift.sim.scene import CONTROL_HZ
from lerobot_lift.sim.tasks import book, towel

HOLD_CLOSED = np.array([0, 0, 0, 0, 0, 0, 1.0])
DOWN = euler_to_ee(np.zeros(3))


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
            checks[1.0] = t.world.stop_x - t.back_x() < 0.005  # pushed home against the hidden stop

    scores, info = _run_expert("book_insertion", seed=3, on_step=check)
    assert _levels([0.0, *scores]) == [0.0, 0.5, 1.0]
    assert checks[0.5] == (True, True, True) and checks[1.0]
    assert info["reason"] == "success" and info["is_success"]


def test_hanoi_is_binary_and_scores_only_a_released_ring_resting_on_the_base():
    checks = []

    def check(env, info):
        t = env.lift_task
        pos, _ = t.ring_pose()
        checks.append((info["score"], pos[2] - 0.004 - t.base_top, t.ring_in_hand(), t.ring_touched()))

    scores, _ = _run_expert("hanoi_ring", seed=2, on_step=check)
    assert _levels([0.0, *scores]) == [0.0, 1.0]
    score, gap, held, touched = checks[-1]
    assert score == 1.0 and gap < 0.003 and not held and not touched
    assert all(s == 0.0 for s, *_ in checks[:-1])


def test_hanoi_a_seated_ring_still_held_is_not_a_success():
    env = LIFTEnv("hanoi_ring", obs_type="state")
    env.reset(seed=2)
    expert = make_expert(env, perception_scale=0.0)  # perfect perception: straight down the pole
    t = env.lift_task
    for _ in range(200):
        action = expert.act(env)
        if action[6] < 0.9:  # the expert lets go here: keep holding instead
            break
        _, _, terminated, _, info = env.step(action)
        assert not terminated
    assert t.ring_in_hand() and t.ring_bottom() - t.base_top < 0.004  # seated, in hand
    for _ in range(5):
        _, _, terminated, _, info = env.step(HOLD_CLOSED)
    assert not terminated and info["score"] == 0.0
    for _ in range(10):  # now let go and lift away
        _, _, terminated, _, info = env.step(np.array([0, 0, -0.3, 0, 0, 0, -1.0]))
        if terminated:
            break
    assert info["reason"] == "success" and info["score"] == 1.0


@pytest.mark.slow
def test_towel_levels_are_reached_in_order_and_the_final_geometry_is_scored():
    seen = {}

    def check(env, info):
        t = env.lift_task
        s = info["score"]
        if s in seen:
            return
        if s in (0.25, 0.75):
            seen[s] = t.grasped_corner() >= 0  # holding a corner
        elif s == 0.5:
            seen[s] = t.grasped < 0  # let go, corner laid on its neighbour
        elif s == 1.0:
            seen[s] = (t.folded(), t.hand_clear(), t.settled_steps >= towel.SETTLE_STEPS)

    scores, info = _run_expert("towel_fold", seed=2, on_step=check)
    levels = _levels([0.0, *scores])
    assert levels[:3] == [0.0, 0.25, 0.5] and levels[-1] == 1.0 and levels == sorted(levels)
    assert seen[0.25] and seen[0.5] and seen[1.0] == (True, True, True)
    assert info["reason"] == "success"


@pytest.mark.slow
def test_a_folded_towel_still_meets_the_corner_criterion_3_s_after_the_episode():
    """Scored 1.0 means folded: 3 s after the episode (hand away), >= 90% of expert episodes still meet the 5 cm
    corner criterion."""
    env = LIFTEnv("towel_fold", obs_type="state")
    expert = make_expert("towel_fold")
    held = scored = 0
    for seed in range(10):
        env.reset(seed=seed)
        while True:
            _, _, terminated, truncated, info = env.step(expert.act(env))
            if terminated or truncated:
                break
        if info["score"] == 1.0:
            scored += 1
            for _ in range(30):
                env.step(np.array([0, 0, -0.2, 0, 0, 0, -1.0]))  # the hand moves further away
            held += env.lift_task.folded()
    assert scored >= 9 and held >= 0.9 * scored, f"{held}/{scored}"


def test_towel_closing_in_the_air_is_an_empty_grasp():
    env = LIFTEnv("towel_fold", obs_type="state")
    env.reset(seed=0)
    for _ in range(3):  # close above the corner
        _, _, _, _, info = env.step(HOLD_CLOSED)
    assert env.lift_task.grasped == -1 and info["score"] == 0.0
    # Coming down with the jaws already closed does not pinch either: they must open and close on the cloth.
    for _ in range(12):
        _, _, _, _, info = env.step(np.array([0, 0, 0.4, 0, 0, 0, 1.0]))
    assert -env.wrench[2] > 1.0  # pressing on the towel
    assert env.lift_task.grasped == -1 and info["score"] == 0.0


def _close_on_the_corner(press: float) -> tuple[bool, float]:
    """Come down on the first corner with open jaws, press ``press`` metres past touching, close."""
    env = LIFTEnv("towel_fold", obs_type="state", safety_wrench_threshold=None)
    env.reset(seed=0)
    t = env.lift_task
    corner = t.corner_positions()[np.argmin(t.corner_positions()[:, 0])]
    top = corner[2] + towel.RADIUS
    for _ in range(40):
        env.step(env.robot.action_towards(np.array([*corner[:2], top - press]), DOWN, 0.035, 0.004))
    pressing = -float(env.wrench[2])
    env.step(env.robot.action_towards(env.robot.tcp_pos, DOWN, 0.0))
    return t.grasped >= 0, pressing


def test_the_towel_pinches_only_between_touching_it_and_pressing_it_down_hard():
    """The pinch needs the pads on the cloth, and the gentle grip cannot close against a heavy press."""
    light, light_force = _close_on_the_corner(0.002)
    hard, hard_force = _close_on_the_corner(0.012)
    assert 1.0 < light_force < 10.0 and light
    assert hard_force > 15.0 and not hard


def _centre_over_slot(env: LIFTEnv) -> None:
    t = env.lift_task
    env.step(np.array([0, -(t.slot_y - t.book_pose()[0][1]) / 0.02, 0, 0, 0, 0, 1.0]))


def _lower_into_slot(env: LIFTEnv, depth: float) -> None:
    t = env.lift_task
    while t.book_bottom() > t.neighbour_top - depth:
        env.step(np.array([0, 0, 0.5, 0, 0, 0, 1.0]))


def test_book_side_collision_ends_the_episode():
    env = LIFTEnv("book_insertion", obs_type="state")
    env.reset(seed=0)
    _centre_over_slot(env)
    _lower_into_slot(env, 0.03)
    for _ in range(10):  # sideways into the neighbour
        _, _, terminated, _, info = env.step(np.array([0, 0.5, 0, 0, 0, 0, 1.0]))
        if terminated:
            break
    assert info["reason"] == "side_collision" and info["score"] == 0.0
    assert (
        env.lift_task.contact_force(env.lift_task.book_geom, env.lift_task.side_geoms) > book.SIDE_FORCE_TOUCH
    )


def test_book_brushing_a_neighbour_can_be_corrected():
    """A light touch (a few N, a few steps) is not a collision: back to the slot's middle and carry on."""
    env = LIFTEnv("book_insertion", obs_type="state")
    env.reset(seed=0)
    _centre_over_slot(env)
    _lower_into_slot(env, 0.03)
    t = env.lift_task
    clearance = book.SLOT_HALF_WIDTH - book.BOOK_HALF[1]
    # Sideways until the book just touches a neighbour (the TCP frame's y is the world's -y at home).
    touched = 0.0
    for _ in range(20):
        env.step(np.array([0, -0.05, 0, 0, 0, 0, 1.0]))
        touched = t.contact_force(t.book_geom, t.side_geoms)
        if touched > 0.2:
            break
    assert abs(t.book_pose()[0][1] - t.slot_y) > clearance - 0.002 and touched > 0.2
    _, _, terminated, _, _ = env.step(np.array([0, 0.1, 0, 0, 0, 0, 1.0]))  # back towards the middle
    assert not terminated
    for _ in range(3):
        terminated = env.step(np.array([0, 0, 0.2, 0, 0, 0, 1.0]))[2]
        assert not terminated
    assert t.contact_force(t.book_geom, t.side_geoms) < book.SIDE_FORCE_TOUCH


def test_book_released_in_mid_air_is_dropped():
    """Opening the fingers with the book above the board is a drop (the paper's mid-air release), scored 0 however
    it lands: the slot would otherwise take a dropped book."""
    env = LIFTEnv("book_insertion", obs_type="state")
    env.reset(seed=0)
    t = env.lift_task
    _centre_over_slot(env)
    _lower_into_slot(env, 0.02)
    assert t.book_bottom() - t.floor_z > book.DROP_HEIGHT
    for _ in range(5):
        _, _, terminated, _, info = env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        if terminated:
            break
    assert terminated and info["reason"] == "book_dropped" and info["score"] == 0.0


def test_book_let_slip_from_an_eased_grip_in_mid_air_is_dropped():
    """Easing the fingers to just under the book's thickness lets it slip out as surely as opening them: the
    rule is the grasp lost above the board, however it was let go."""
    env = LIFTEnv("book_insertion", obs_type="state")
    env.reset(seed=0)
    t = env.lift_task
    _centre_over_slot(env)
    _lower_into_slot(env, 0.02)
    assert t.book_bottom() - t.floor_z > book.DROP_HEIGHT
    eased = 1.0 - 2.0 * (2 * book.BOOK_HALF[1] - 0.001) / MAX_OPENING  # 1 mm under the thickness
    for _ in range(10):
        _, _, terminated, _, info = env.step(np.array([0, 0, 0, 0, 0, 0, eased]))
        if terminated:
            break
    assert terminated and info["reason"] == "book_dropped" and info["score"] == 0.0


def test_book_set_down_on_the_board_is_not_a_drop():
    """Lowered until the board carries it, then released: not a drop (the episode goes on, the book placed)."""
    env = LIFTEnv("book_insertion", obs_type="state", safety_wrench_threshold=None)
    env.reset(seed=0)
    t = env.lift_task
    _centre_over_slot(env)
    while t.book_bottom() - t.floor_z > 0.002:
        _, _, terminated, _, info = env.step(np.array([0, 0, 0.1, 0, 0, 0, 1.0]))
        assert not terminated
    for _ in range(5):
        _, _, terminated, _, info = env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        assert not terminated, info.get("reason")
    assert not t.book_held() and info["score"] == 0.5


def test_book_joint_friction_is_the_stated_ornstein_uhlenbeck_process():
    """Stationary std JOINT_FRICTION_STD and one control period's autocorrelation exp(-dt / tau), per axis."""
    env = LIFTEnv("book_insertion", obs_type="state")
    env.reset(seed=0)
    t = env.lift_task
    samples = []
    for _ in range(20000):
        t.before_physics(np.zeros(7))
        samples.append(t._friction.copy())
    x = np.asarray(samples)
    assert x.std(axis=0) == pytest.approx([book.JOINT_FRICTION_STD] * 3, rel=0.1)
    lag1 = [np.corrcoef(x[:-1, i], x[1:, i])[0, 1] for i in range(3)]
    assert lag1 == pytest.approx([np.exp(-1.0 / (CONTROL_HZ * book.JOINT_FRICTION_TAU))] * 3, abs=0.03)
    assert np.array_equal(env.data.qfrc_applied[env.robot.dof_adr[:3]], x[-1])  # applied on the slides


def test_book_joint_friction_moves_the_arm_not_the_wrist_sensor():
    """The arm's joint friction (a force on the slides, upstream of the wrist) makes the still arm wander off
    its command by about JOINT_FRICTION_STD / TRANS_KP, while the wrist sensor, downstream, reads no force."""
    from lerobot_lift.sim.robot import TRANS_KP

    env = LIFTEnv("book_insertion", obs_type="state", wrench_noise_std=0.0)
    env.reset(seed=3)
    commanded = env.robot.target.pos.copy()
    lags, wrenches = [], []
    for _ in range(100):
        env.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))  # hold still, the book in the hand
        lags.append(env.robot.agent_pos()[:3] - commanded)
        wrenches.append(env.wrench[:3].copy())
    expected = book.JOINT_FRICTION_STD / TRANS_KP
    assert 0.4 * expected < np.asarray(lags).std(axis=0).mean() < 2.0 * expected
    # The sensor reads the held book's weight, steady: what varies is the arm's own inertia, far below the friction.
    assert np.asarray(wrenches).std(axis=0).max() < 0.1 * book.JOINT_FRICTION_STD


def test_book_pushing_on_after_bottoming_out_is_excessive_force():
    env = LIFTEnv("book_insertion", obs_type="state", safety_wrench_threshold=None)
    env.reset(seed=0)
    t = env.lift_task
    _centre_over_slot(env)
    forces = []
    for _ in range(60):  # down, and on after the book meets the board
        _, _, terminated, _, info = env.step(np.array([0, 0, 0.3, 0, 0, 0, 1.0]))
        forces.append(t.pushing_force(book.BOOK_MASS))
        if terminated:
            break
    assert info["reason"] == "excessive_force" and t.on_board()
    assert min(forces[-book.CRUSH_STEPS :]) > book.CRUSH_FORCE


def test_hanoi_dropping_the_ring_off_the_pole_ends_the_episode():
    env = LIFTEnv("hanoi_ring", obs_type="state")
    env.reset(seed=0)
    for _ in range(5):  # 10 cm sideways, off the base
        env.step(np.array([0, 1.0, 0, 0, 0, 0, 1.0]))
    for _ in range(20):
        _, _, terminated, _, info = env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        if terminated:
            break
    assert info["reason"] == "ring_dropped" and info["score"] == 0.0


def test_hanoi_pushing_on_a_jammed_ring_trips_the_safety_stop():
    env = LIFTEnv("hanoi_ring", obs_type="state", safety_wrench_threshold=20.0)
    env.reset(seed=0)
    t = env.lift_task
    # Put the ring's body (not its hole) over the pole, 5 mm off axis, then push down regardless.
    pos, _ = t.ring_pose()
    offset = t.pole_xy + np.array([0.005, 0.0]) - pos[:2]
    target = env.robot.tcp_pos + np.array([offset[0], offset[1], 0.0])
    for _ in range(3):
        env.step(env.robot.action_towards(target, DOWN, 0.0))
    for _ in range(30):
        _, _, terminated, _, info = env.step(np.array([0, 0, 0.5, 0, 0, 0, 1.0]))
        if terminated:
            break
    assert info["reason"] == "safety_wrench" and info["score"] == 0.0
