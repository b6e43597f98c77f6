"""The wrist F/T sensor: tare and gravity compensation, a held book's weight, pressing and bottoming out."""

import mujoco
import numpy as np
import pytest

from lerobot_lift.sim.env import LiftEnv
from lerobot_lift.sim.rotations import euler_to_ee

G = 9.81
HOLD = np.array([0, 0, 0, 0, 0, 0, 1.0])  # keep still, jaws closed
STILL_OPEN = np.array([0, 0, 0, 0, 0, 0, -1.0])


def _hold(env: LiftEnv, steps: int, action: np.ndarray) -> list[np.ndarray]:
    return [env.step(action)[0]["wrench"] for _ in range(steps)]


def test_free_space_wrench_is_zero_after_tare_within_noise():
    noise = 0.05
    # A large per-episode sensor offset, which only the tare at reset can remove.
    env = LiftEnv("towel_fold", obs_type="state", wrench_noise_std=noise, wrench_offset_std=(2.0, 0.1))
    env.reset(seed=4)
    raw_error = env.ft.raw() - env.ft.gravity_wrench()
    assert np.linalg.norm(raw_error[:3]) > 0.5  # the offset really is there before the tare's correction
    readings = np.array(_hold(env, 20, STILL_OPEN))
    assert np.abs(readings[:, :3]).max() < 5 * noise
    assert np.abs(readings[:, 3:]).max() < 5 * 0.05 * noise
    assert np.abs(readings[:, :3].mean(0)).max() < 3 * noise / np.sqrt(20)


def test_gravity_compensation_follows_the_hand_orientation():
    env = LiftEnv("towel_fold", obs_type="state", wrench_noise_std=0.0, wrench_offset_std=(1.0, 0.05))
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


def test_holding_the_book_reads_its_weight_within_5_percent():
    env = LiftEnv("book_insertion", obs_type="state", wrench_noise_std=0.0)
    env.reset(seed=0)
    readings = np.array(_hold(env, 10, HOLD))
    book = env.model.body("book").id
    weight = float(env.model.body_mass[book]) * G  # independent of the sensor code: the model's mass
    # At home the approach axis (+z of the end-effector frame) points down, along the book's weight.
    rot = euler_to_ee(env.robot.rpy)
    weight_ee = rot.T @ np.array([0.0, 0.0, -weight])
    np.testing.assert_allclose(readings[-5:, :3].mean(0), weight_ee, atol=0.05 * weight)
    assert abs(readings[-5:, 2].mean() - weight) < 0.05 * weight


def test_pressing_onto_the_table_raises_the_normal_force_above_5_newton():
    env = LiftEnv("towel_fold", obs_type="state", wrench_noise_std=0.0)
    env.reset(seed=0)
    # Move beside the towel and press the closed fingertips 5 mm into the table (10 N of servo spring).
    corner = env.lift_task.corner_positions().min(axis=0)
    target = np.array([corner[0] - 0.06, corner[1] - 0.06, -0.005])
    for _ in range(25):
        action = env.robot.action_towards(target, euler_to_ee(np.zeros(3)), 0.0, 0.01)
        wrench = env.step(action)[0]["wrench"]
    table = env.model.geom("table").id
    truth = env.lift_task.contact_force(env.lift_task.pad_geoms, {table})
    assert -wrench[2] > 5.0
    assert -wrench[2] == pytest.approx(truth, rel=0.05)


def test_the_book_bottoming_out_raises_the_normal_force_above_3_newton():
    env = LiftEnv("book_insertion", obs_type="state", wrench_noise_std=0.0)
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
    env = LiftEnv("hanoi_ring", obs_type="state", wrench_noise_std=0.0, wrench_offset_std=(0, 0))
    env.reset(seed=0)
    env.data.qpos[env.lift_task.ring_qpos][:3] = [1.5, 1.5, 0.5]  # take the ring out of the way
    # Press the open, tilted fingers onto the base disc, off centre: force and torque on several axes.
    env.robot.set_pose(np.array([0.43, 0.01, 0.03]), np.array([0.1, 0.05, 0.3]), 0.02)
    env.robot.target.pos[2] = 0.005
    env.robot.command_opening(0.02)
    env.robot._write_ctrl()
    mujoco.mj_step(env.model, env.data, nstep=300)
    measured = env.ft.compensated(env.ft.raw())
    summed = env.ft.contact_wrench()
    assert np.linalg.norm(measured[:3]) > 5.0
    np.testing.assert_allclose(summed, measured, atol=1e-3 * np.linalg.norm(measured[:3]))


def test_safety_stop_ends_the_episode_with_its_reason():
    env = LiftEnv("book_insertion", obs_type="state", wrench_noise_std=0.0, safety_wrench_threshold=15.0)
    env.reset(seed=0)
    t = env.lift_task
    lateral = t.slot_y - t.book_pose()[0][1]
    env.step(np.array([0, -lateral / 0.02, 0, 0, 0, 0, 1.0]))
    for _ in range(40):  # keep pushing down after the book has bottomed out
        _, _, terminated, _, info = env.step(np.array([0, 0, 0.5, 0, 0, 0, 1.0]))
        if terminated:
            break
    assert info["reason"] == "safety_wrench"
    assert np.linalg.norm(env.wrench[:3]) > 15.0 and t.on_board()
