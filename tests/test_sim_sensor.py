"""The wrist F/T sensor: tare and gravity compensation, the period filter against contacts summed by hand, free
motion, bottoming out, and the safety stop on the period's peak."""

import mujoco
import numpy as np
import pytest

from lerobot_lift.sim.env import LIFTEnv
from lerobot_lift.sim.rotations import euler_to_ee

G = 9.81
HOLD = np.array([0, 0, 0, 0, 0, 0, 1.0])  # keep still, jaws closed
STILL_OPEN = np.array([0, 0, 0, 0, 0, 0, -1.0])


def _hold(env: LIFTEnv, steps: int, action: np.ndarray) -> list[np.ndarray]:
    return [env.step(action)[0]["wrench"] for _ in range(steps)]


def _step_summing_contacts(env: LIFTEnv, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One control step as the env runs it, with the hand's contact wrench summed independently at every physics
    step (``mj_contactForce`` over the hand's contacts). Returns the sensor's reading and that sum's stream."""
    act = np.clip(np.asarray(action, float), -1.0, 1.0)
    env.lift_task.before_physics(act)
    env.robot.apply_action(act)
    env.ft.start_period()
    summed = []
    env.instant = []  # MuJoCo's sensor read directly after every physics step, compensated as at rest
    for _ in range(env.n_substeps):
        mujoco.mj_step(env.model, env.data)
        summed.append(env.ft.contact_wrench())
        env.instant.append(env.ft.compensated(env.ft.raw()))
        if env.ft.has_flex:
            env.ft.add_flex_sample()
    mean, peak = env.ft.period_mean_and_peak()
    env._read_wrench(mean, peak)
    env.robot.hold_target()
    env.lift_task.after_physics()
    env.lift_task.evaluate()
    env.elapsed_steps += 1
    return mean, np.array(summed)


def test_free_space_wrench_is_zero_after_tare_within_noise():
    noise = 0.05
    # A large per-episode sensor offset, which only the tare at reset can remove.
    env = LIFTEnv("towel_fold", obs_type="state", wrench_noise_std=noise, wrench_offset_std=(2.0, 0.1))
    env.reset(seed=4)
    raw_error = env.ft.raw() - env.ft.gravity_wrench()
    assert np.linalg.norm(raw_error[:3]) > 0.5  # the offset really is there before the tare's correction
    readings = np.array(_hold(env, 20, STILL_OPEN))
    assert np.abs(readings[:, :3]).max() < 5 * noise
    assert np.abs(readings[:, 3:]).max() < 5 * 0.05 * noise
    assert np.abs(readings[:, :3].mean(0)).max() < 3 * noise / np.sqrt(20)


def test_gravity_compensation_follows_the_hand_orientation():
    env = LIFTEnv("towel_fold", obs_type="state", wrench_noise_std=0.0, wrench_offset_std=(1.0, 0.05))
    env.reset(seed=0)
    # Tilt and turn the empty hand 0.3 rad about every axis, well clear of the towel, then let it settle.
    action = np.array([0, 0, -0.5, 0.5, 0.5, 0.5, -1.0])
    for _ in range(6):
        env.step(action)
    readings = np.array(_hold(env, 10, STILL_OPEN))
    turned = np.arccos((np.trace(euler_to_ee(np.zeros(3)).T @ env.robot.tcp_rot) - 1) / 2)
    assert turned > 0.4
    # The tool's own weight (5.7 N) has rotated in the sensor frame, yet the reading stays at zero.
    assert np.abs(readings[-5:, :3]).max() < 0.05
    assert np.abs(readings[-5:, 3:]).max() < 0.01


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_the_empty_hand_at_full_speed_reads_under_0_3_newton(axis):
    """Commands are interpolated within the period, so free motion at constant speed is not read as force."""
    env = LIFTEnv("towel_fold", obs_type="state", wrench_noise_std=0.0, safety_wrench_threshold=None)
    env.reset(seed=0)
    for _ in range(6):  # up, clear of the towel
        env.step(np.array([0, 0, -1.0, 0, 0, 0, -1.0]))
    _hold(env, 5, STILL_OPEN)
    full_speed = np.zeros(7)
    full_speed[axis], full_speed[6] = 1.0 if axis != 2 else -1.0, -1.0  # 0.2 m/s (z: upwards)
    readings = np.array(_hold(env, 8, full_speed))
    speed = np.linalg.norm(env.data.qvel[env.robot.dof_adr[:3]])
    assert speed == pytest.approx(0.2, rel=0.05)  # really at full speed
    # The first period accelerates the hand (its inertia is read, as on a real sensor); then constant speed.
    assert np.linalg.norm(readings[2:, :3], axis=1).max() < 0.3


def test_the_reading_is_the_period_mean_of_the_contacts_while_holding_the_book():
    """A held object's weight, read within 10% of the hand's contact force summed over the period."""
    env = LIFTEnv("book_insertion", obs_type="state", wrench_noise_std=0.0)
    env.reset(seed=0)
    for _ in range(5):
        _step_summing_contacts(env, HOLD)
    reading, summed = _step_summing_contacts(env, HOLD)
    weight = float(env.model.body_mass[env.model.body("book").id]) * G
    expected = summed.mean(axis=0)
    assert abs(expected[2] - weight) < 0.05 * weight  # the contacts carry the book's weight
    np.testing.assert_allclose(reading[:3], expected[:3], atol=0.1 * np.linalg.norm(expected[:3]))


def test_a_bottoming_spike_is_read_as_its_period_mean_and_its_peak():
    """Lowering the book fast onto the board: a contact transient within the period, read as the mean over the
    whole period (not a 10 ms window) within 10%, and its peak available to the safety stop."""
    env = LIFTEnv("book_insertion", obs_type="state", wrench_noise_std=0.0, safety_wrench_threshold=None)
    env.reset(seed=0)
    t = env.lift_task
    lateral = t.slot_y - t.book_pose()[0][1]
    env.step(np.array([0, -lateral / 0.02, 0, 0, 0, 0, 1.0]))  # centre over the slot (y_ee = -y)
    while t.book_bottom() - t.floor_z > 0.015:
        env.step(np.array([0, 0, 0.4, 0, 0, 0, 1.0]))
    spike = None
    for _ in range(6):  # 8 mm per step onto the board
        reading, summed = _step_summing_contacts(env, np.array([0, 0, 0.4, 0, 0, 0, 1.0]))
        weight_free = summed[:, 2] - float(env.model.body_mass[env.model.body("book").id]) * G
        if spike is None and (-weight_free).max() > 5.0:
            spike = reading, summed
    assert spike is not None, "the book never met the board"
    reading, summed = spike
    expected = summed.mean(axis=0)
    assert abs(reading[2] - expected[2]) < 0.1 * np.abs(summed[:, 2]).max()
    np.testing.assert_allclose(reading[:3], expected[:3], atol=0.1 * np.abs(summed[:, :3]).max())
    # The peak is the largest of the period's physics-step readings (read here straight from MuJoCo's sensor after
    # each step; they also carry the hand's own inertia as the impact stops it, as a real sensor's do), and the
    # period's mean hides it.
    instant = float(np.linalg.norm(np.array(env.instant)[:, :3], axis=1).max())
    assert env.peak_force == pytest.approx(instant, abs=0.3)
    assert env.peak_force > 1.5 * np.linalg.norm(reading[:3])


def test_pressing_onto_the_table_raises_the_normal_force_above_5_newton():
    env = LIFTEnv("towel_fold", obs_type="state", wrench_noise_std=0.0)
    env.reset(seed=0)
    table_z = env.lift_task.world.table_z
    # Move beside the towel and press the closed fingertips 5 mm into the table (10 N of servo spring).
    corner = env.lift_task.corner_positions().min(axis=0)
    target = np.array([corner[0] - 0.06, corner[1] - 0.06, table_z - 0.005])
    for _ in range(25):
        action = env.robot.action_towards(target, euler_to_ee(np.zeros(3)), 0.0, 0.01)
        wrench = env.step(action)[0]["wrench"]
    table = env.model.geom("table").id
    truth = env.lift_task.contact_force(env.lift_task.pad_geoms, {table})
    assert -wrench[2] > 5.0
    assert -wrench[2] == pytest.approx(truth, rel=0.05)


def test_the_book_bottoming_out_raises_the_normal_force_above_3_newton(monkeypatch):
    from lerobot_lift.sim.tasks import book

    # The arm's joint friction moves how hard the servo presses after a given overshoot; the sensor is the subject.
    monkeypatch.setattr(book, "JOINT_FRICTION_STD", 0.0)
    env = LIFTEnv("book_insertion", obs_type="state", wrench_noise_std=0.0)
    env.reset(seed=0)
    t = env.lift_task
    weight = float(env.model.body_mass[env.model.body("book").id]) * G
    lateral = t.slot_y - t.book_pose()[0][1]
    env.step(np.array([0, -lateral / 0.02, 0, 0, 0, 0, 1.0]))  # centre over the slot (y_ee = -y)
    while t.book_bottom() - t.floor_z > 0.03:
        env.step(np.array([0, 0, 0.6, 0, 0, 0, 1.0]))
    fz = []
    while t.book_bottom() - t.floor_z > 0.002:  # the last 3 cm slowly (2 mm per step)
        fz.append(env.step(np.array([0, 0, 0.1, 0, 0, 0, 1.0]))[0]["wrench"][2])
        assert t.book_held()
    # Descending, fz carries the book's weight (plus the hand's and book's inertia, which a real F/T sees too).
    assert 0.9 * weight < np.median(fz) < 1.15 * weight
    for _ in range(3):
        wrench = env.step(np.array([0, 0, 0.1, 0, 0, 0, 1.0]))[0]["wrench"]
    assert t.on_board()
    assert -wrench[2] > 3.0  # the board pushes back through the book: the force that says "bottomed out"


def test_the_contact_sum_used_for_cloth_reproduces_the_sensor_on_rigid_contacts():
    """MuJoCo's F/T sensor misses flex contacts, so the env adds them with this sum; check the sum on rigid ones."""
    env = LIFTEnv("hanoi_ring", obs_type="state", wrench_noise_std=0.0, wrench_offset_std=(0, 0))
    env.reset(seed=0)
    env.data.qpos[env.lift_task.ring_qpos][:3] = [1.5, 1.5, 0.5]  # take the ring out of the way
    base = env.lift_task.world.base_top
    xy = env.lift_task.pole_xy + np.array([0.03, 0.01])
    # Press the open, tilted fingers onto the base disc, off centre: force and torque on several axes.
    env.robot.set_pose(np.array([xy[0], xy[1], base + 0.02]), np.array([0.1, 0.05, 0.3]), 0.02)
    env.robot.target.pos[2] = base - 0.005
    env.robot.command_opening(0.02)
    env.robot.hold_target()
    mujoco.mj_step(env.model, env.data, nstep=300)
    measured = env.ft.compensated(env.ft.raw())
    summed = env.ft.contact_wrench()
    assert np.linalg.norm(measured[:3]) > 5.0
    np.testing.assert_allclose(summed, measured, atol=1e-3 * np.linalg.norm(measured[:3]))


def test_safety_stop_ends_the_episode_with_its_reason():
    env = LIFTEnv("book_insertion", obs_type="state", wrench_noise_std=0.0, safety_wrench_threshold=15.0)
    env.reset(seed=0)
    t = env.lift_task
    lateral = t.slot_y - t.book_pose()[0][1]
    env.step(np.array([0, -lateral / 0.02, 0, 0, 0, 0, 1.0]))
    for _ in range(40):  # keep pushing down after the book has bottomed out
        _, _, terminated, _, info = env.step(np.array([0, 0, 0.5, 0, 0, 0, 1.0]))
        if terminated:
            break
    assert info["reason"] == "safety_wrench"
    assert env.peak_force > 15.0 and t.on_board()


def test_the_safety_stop_sees_a_spike_that_the_period_mean_hides():
    """A short impact: its peak over the period trips the stop although the period's mean stays below it."""
    env = LIFTEnv("book_insertion", obs_type="state", wrench_noise_std=0.0, safety_wrench_threshold=None)
    env.reset(seed=0)
    t = env.lift_task
    lateral = t.slot_y - t.book_pose()[0][1]
    env.step(np.array([0, -lateral / 0.02, 0, 0, 0, 0, 1.0]))
    peaks, means = [], []
    for _ in range(40):  # full speed down onto the board
        env.step(np.array([0, 0, 1.0, 0, 0, 0, 1.0]))
        peaks.append(env.peak_force)
        means.append(float(np.linalg.norm(env.wrench[:3])))
        if t.on_board():
            break
    k = int(np.argmax(np.array(peaks) - np.array(means)))
    assert peaks[k] > 1.5 * means[k]
    threshold = 0.5 * (peaks[k] + means[k])  # between the hidden mean and the spike
    # The same run with the stop set there ends at that step, on the peak, whatever the mean read.
    stopped = LIFTEnv(
        "book_insertion", obs_type="state", wrench_noise_std=0.0, safety_wrench_threshold=threshold
    )
    stopped.reset(seed=0)
    stopped.step(np.array([0, -lateral / 0.02, 0, 0, 0, 0, 1.0]))
    terminated, info, steps = False, {}, 0
    while not terminated and steps <= k:
        _, _, terminated, _, info = stopped.step(np.array([0, 0, 1.0, 0, 0, 0, 1.0]))
        steps += 1
    assert terminated and info["reason"] == "safety_wrench"
