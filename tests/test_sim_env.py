"""The gymnasium contract of the lift sim: env checker, ids, observation layout, determinism, bad input, shifts."""

import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from lerobot_lift.sim import GYM_IDS, MAX_EPISODE_STEPS, make_env
from lerobot_lift.sim.env import LIFTEnv
from lerobot_lift.sim.robot import ActionScaling

TASKS = list(GYM_IDS)


def _random_actions(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-0.3, 0.3, size=(n, 7)).astype(np.float32)
    actions[:, 6] = 1.0  # keep held objects held
    return list(actions)


@pytest.mark.parametrize("task", TASKS)
def test_check_env_passes_with_rendering(task):
    env = make_env(task, image_size=32, cameras=("wrist", "front"), render_mode="rgb_array", render_size=32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker's warnings count as failures too
        check_env(env.unwrapped, skip_render_check=False)
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_gym_ids_are_registered_with_the_two_minute_limit(task):
    spec = gym.spec(GYM_IDS[task])
    assert spec.max_episode_steps == MAX_EPISODE_STEPS == 120 * 10
    env = make_env(task, obs_type="state")
    assert env.get_wrapper_attr("_max_episode_steps") == 1200
    assert env.unwrapped.task == task
    env.close()


def test_observation_and_info_contract():
    env = make_env("hanoi_ring", image_size=48)
    obs, info = env.reset(seed=3)
    assert set(obs) == {"pixels", "agent_pos", "wrench"}
    assert set(obs["pixels"]) == {"wrist"}
    assert obs["pixels"]["wrist"].dtype == np.uint8 and obs["pixels"]["wrist"].shape == (48, 48, 3)
    assert obs["agent_pos"].dtype == np.float32 and obs["agent_pos"].shape == (7,)
    assert obs["wrench"].dtype == np.float32 and obs["wrench"].shape == (6,)
    assert info == {"is_success": False, "score": 0.0}
    assert env.action_space.shape == (7,) and env.action_space.dtype == np.float32
    for action in _random_actions(3):
        obs, _, terminated, truncated, info = env.step(action)
        assert {"is_success", "score"} <= set(info)
        assert ("reason" in info) == (terminated or truncated)
    env.close()


def test_time_limit_is_reported_as_the_reason():
    env = make_env("book_insertion", obs_type="state", max_episode_steps=3)
    env.reset(seed=0)
    hold = np.array([0, 0, 0, 0, 0, 0, 1], np.float32)
    results = [env.step(hold) for _ in range(3)]
    assert [r[3] for r in results] == [False, False, True] and not results[-1][2]
    info = results[-1][4]
    assert info["reason"] == "time_limit" and info["metrics"] == {"score": 0.0, "end_time_limit": 1.0}
    # Every step carries the running score (LeRobot's vector envs keep only float metrics); no end flag.
    assert all(r[4]["metrics"] == {"score": 0.0} for r in results[:-1])
    env.close()
    # The env's own limit (not gymnasium's TimeLimit) reports the same.
    env = LIFTEnv("book_insertion", obs_type="state", max_episode_steps=2)
    env.reset(seed=0)
    env.step(hold)
    info = env.step(hold)[4]
    assert info["reason"] == "time_limit" and info["metrics"] == {"score": 0.0, "end_time_limit": 1.0}


@pytest.mark.parametrize("task", TASKS)
def test_same_seed_gives_the_same_trajectory(task):
    runs = []
    for _ in range(2):
        env = make_env(task, image_size=32, cameras=("wrist", "front"))
        obs, _ = env.reset(seed=11)
        trajectory = [obs]
        for action in _random_actions(6, seed=5):
            trajectory.append(env.step(action)[0])
        runs.append(trajectory)
        env.close()
    for a, b in zip(*runs, strict=True):
        for cam in a["pixels"]:
            np.testing.assert_array_equal(a["pixels"][cam], b["pixels"][cam])
        np.testing.assert_array_equal(a["agent_pos"], b["agent_pos"])
        np.testing.assert_array_equal(a["wrench"], b["wrench"])


@pytest.mark.parametrize("task", TASKS)
def test_different_seeds_give_different_starts(task):
    env = make_env(task, obs_type="state")
    starts = [env.reset(seed=s)[0]["agent_pos"] for s in (0, 1)]
    assert not np.allclose(starts[0], starts[1])
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_the_world_changes_with_the_seed_not_only_the_start(task):
    """Object placement and the quantities the contact decisions hinge on differ between episodes."""
    env = LIFTEnv(task, obs_type="state")
    worlds = []
    for seed in range(6):
        env.reset(seed=seed)
        worlds.append(np.array([v for v in _flat(vars(env.lift_task.world))]))
    worlds = np.array(worlds)
    assert (worlds.std(axis=0) > 0).all(), "every world quantity varies"
    env.close()


def _flat(values: dict) -> list[float]:
    out = []
    for v in values.values():
        out.extend(np.ravel(v).tolist())
    return out


def test_initial_state_and_world_stay_within_the_documented_ranges():
    from lerobot_lift.sim.tasks import book, hanoi, towel

    env = LIFTEnv("hanoi_ring", obs_type="state")
    for seed in range(8):
        env.reset(seed=seed)
        t, w = env.lift_task, env.lift_task.world
        assert np.abs(np.array(w.pole_xy) - hanoi.NOMINAL_POLE_XY).max() <= hanoi.POLE_XY
        assert hanoi.POLE_HEIGHT[0] <= w.pole_height <= hanoi.POLE_HEIGHT[1]
        assert hanoi.PEDESTAL[0] <= w.pedestal <= hanoi.PEDESTAL[1]
        # The geometry follows the world: the pole's top is where the world says.
        pole = env.model.geom("pole").id
        assert env.data.geom_xpos[pole][2] + env.model.geom_size[pole][1] == pytest.approx(
            w.pole_top, abs=1e-9
        )
        offset = np.linalg.norm(env.robot.tcp_pos[:2] - t.pole_xy)
        assert offset <= hanoi.START_OFFSET + 1e-3
        assert hanoi.START_HEIGHT[0] - 6e-3 < t.ring_bottom() - t.pole_top < hanoi.START_HEIGHT[1] + 6e-3
        assert np.abs(env.robot.rpy[:2]).max() <= hanoi.START_TILT + 1e-3
        assert t.ring_in_hand()
    env = LIFTEnv("book_insertion", obs_type="state")
    for seed in range(8):
        env.reset(seed=seed)
        t, w = env.lift_task, env.lift_task.world
        assert book.FLOOR_Z[0] <= w.floor_z <= book.FLOOR_Z[1] and book.DEPTH[0] <= w.depth <= book.DEPTH[1]
        board = env.model.geom("shelf_board").id
        assert env.data.geom_xpos[board][2] + env.model.geom_size[board][2] == pytest.approx(w.floor_z)
        stop = env.model.geom("slot_stop").id
        assert env.data.geom_xpos[stop][0] - env.model.geom_size[stop][0] == pytest.approx(w.stop_x)
        pos, _ = t.book_pose()
        assert abs(pos[1] - w.slot_y) <= book.START_LATERAL + 1e-3
        assert book.START_PROTRUSION[0] - 1e-3 < w.front_x - t.spine_x() < book.START_PROTRUSION[1] + 1e-3
        assert t.book_bottom() > t.neighbour_top
        # The grip depth is the world's: the fingertips sit that far below the book's top edge.
        top = float(t.book_corners()[:, 2].max())
        assert top - env.robot.tcp_pos[2] == pytest.approx(w.grip_depth, abs=2e-3)
        assert t.book_held()
    env = LIFTEnv("towel_fold", obs_type="state")
    for seed in range(3):
        env.reset(seed=seed)
        w = env.lift_task.world
        assert towel.TABLE_Z[0] <= w.table_z <= towel.TABLE_Z[1]
        table = env.model.geom("table").id
        assert env.data.geom_xpos[table][2] == pytest.approx(w.table_z)
        corners = env.lift_task.corner_positions()
        assert np.abs(corners[:, 2] - w.table_z - towel.RADIUS).max() < 2e-3  # lying flat on the table
        nearest = corners[np.argmin(corners[:, 0])]
        np.testing.assert_allclose(env.robot.tcp_pos[:2], nearest[:2], atol=2e-3)
        assert abs(env.robot.tcp_pos[2] - nearest[2] - w.start_above) < 3e-3


@pytest.mark.parametrize(
    "action, match",
    [
        (np.zeros(6), r"shape \(7,\)"),
        (np.zeros((1, 7)), r"shape \(7,\)"),
        (np.array([0, 0, np.nan, 0, 0, 0, 0]), r"non-finite values in \['dz'\]"),
        (np.array([0, 0, 0, 0, np.inf, 0, -np.inf]), r"non-finite values in \['dpitch', 'gripper'\]"),
        ("forward", "numeric array"),
    ],
)
def test_bad_actions_raise_and_never_step(action, match):
    env = LIFTEnv("hanoi_ring", obs_type="state")
    env.reset(seed=0)
    before = env.data.qpos.copy(), env.data.time, env.elapsed_steps
    with pytest.raises(ValueError, match=match):
        env.step(action)
    np.testing.assert_array_equal(env.data.qpos, before[0])
    assert env.data.time == before[1] and env.elapsed_steps == before[2]


def test_unknown_task_names_the_valid_ones():
    with pytest.raises(ValueError, match=r"towel_fold.*book_insertion.*hanoi_ring"):
        make_env("tower_of_hanoi")
    with pytest.raises(ValueError, match="Unknown task 'towel'"):
        LIFTEnv("towel")


def test_bad_constructor_arguments_are_named():
    with pytest.raises(ValueError, match="image_size"):
        LIFTEnv("hanoi_ring", image_size=(64, 64, 3))
    with pytest.raises(ValueError, match="cameras"):
        LIFTEnv("hanoi_ring", cameras=("top",))
    with pytest.raises(ValueError, match="wrench_noise_std"):
        LIFTEnv("hanoi_ring", wrench_noise_std=-1.0)
    with pytest.raises(ValueError, match="safety_wrench_threshold"):
        LIFTEnv("hanoi_ring", safety_wrench_threshold=0.0)
    with pytest.raises(ValueError, match=r"embodiment must be one of \['handheld', 'robot'\]"):
        LIFTEnv("hanoi_ring", embodiment="humanoid")


@pytest.mark.parametrize("steps", [0, -1, 2.5])
def test_non_positive_max_episode_steps_is_refused_by_name(steps):
    # 0 would end every episode at its first step with reason "time_limit".
    with pytest.raises(ValueError, match=r"max_episode_steps must be a positive int or None"):
        LIFTEnv("hanoi_ring", obs_type="state", max_episode_steps=steps)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"translation": float("nan")}, "translation"),
        ({"translation": float("inf")}, "translation"),
        ({"rotation": -float("inf")}, "rotation"),
        ({"rotation": -0.1}, "rotation"),
        ({"translation": 0.0}, "translation"),
    ],
)
def test_non_finite_or_non_positive_action_scaling_is_refused_by_name(kwargs, name):
    with pytest.raises(ValueError, match=rf"ActionScaling\.{name} must be a positive finite number"):
        ActionScaling(**kwargs)
    assert ActionScaling(translation=np.float32(0.01)).translation == np.float32(0.01)


@pytest.mark.parametrize("std", [(-0.5, 0.02), (0.5, float("nan")), (0.5, float("inf")), (0.5,)])
def test_negative_or_non_finite_wrench_offset_std_is_refused_by_name(std):
    with pytest.raises(ValueError, match=r"wrench_offset_std must be .*non-negative and finite"):
        LIFTEnv("hanoi_ring", obs_type="state", wrench_offset_std=std)


def test_the_handheld_device_has_its_own_camera_and_no_wrench():
    """The stage-one data's embodiment gap: another camera pose and lens, and no force sensor."""
    views, wrenches = {}, {}
    for embodiment in ("robot", "handheld"):
        env = LIFTEnv("book_insertion", image_size=48, embodiment=embodiment, wrench_noise_std=0.05)
        obs, _ = env.reset(seed=4)
        hold = np.array([0, 0, 0, 0, 0, 0, 1.0], np.float32)
        for _ in range(3):
            obs = env.step(hold)[0]
        cam = env.model.camera("wrist").id
        views[embodiment] = (
            env.model.cam_pos[cam].copy(),
            float(env.model.cam_fovy[cam]),
            obs["pixels"]["wrist"],
        )
        wrenches[embodiment] = (obs["wrench"], env.wrench.copy())
        env.close()
    assert np.linalg.norm(views["robot"][0] - views["handheld"][0]) > 0.05
    assert views["handheld"][1] > views["robot"][1] + 10  # a wider lens
    assert np.abs(views["robot"][2].astype(int) - views["handheld"][2].astype(int)).mean() > 10
    # The handheld device records no force, although the book's weight is there (the operator feels it).
    np.testing.assert_array_equal(wrenches["handheld"][0], np.zeros(6, np.float32))
    assert wrenches["handheld"][1][2] > 4.0 and wrenches["robot"][0][2] > 4.0


def test_the_high_rate_stream_is_the_period_and_its_mean_is_the_reading():
    env = LIFTEnv("book_insertion", obs_type="state", wrench_stream=True)
    obs, _ = env.reset(seed=0)
    assert obs["wrench_stream"].shape == (env.n_substeps, 6) == (50, 6)
    assert env.observation_space["wrench_stream"].contains(obs["wrench_stream"])
    obs = env.step(np.array([0, 0, 0.5, 0, 0, 0, 1.0], np.float32))[0]
    np.testing.assert_allclose(obs["wrench_stream"].mean(axis=0), obs["wrench"], atol=1e-5)
    assert obs["wrench_stream"].std(axis=0)[2] > 0.0  # it is a stream, not a repeated value


def _geometry(env: LIFTEnv) -> tuple[np.ndarray, ...]:
    m = env.model
    return m.geom_size.copy(), m.geom_pos.copy(), m.body_pos.copy(), env.data.qpos.copy()


@pytest.mark.parametrize(
    "task, flag",
    [
        ("towel_fold", "blue_towel"),
        ("towel_fold", "alt_tablecloth"),
        ("book_insertion", "grey_book"),
        ("hanoi_ring", "purple_light"),
    ],
)
def test_shift_flags_change_appearance_only(task, flag):
    images, geometry = [], []
    for on in (False, True):
        env = LIFTEnv(task, image_size=48, cameras=("wrist", "front"), **{flag: on})
        obs, _ = env.reset(seed=2)
        images.append(obs["pixels"])
        geometry.append(_geometry(env))
        env.close()
    for off_value, on_value in zip(*geometry, strict=True):
        np.testing.assert_array_equal(off_value, on_value)
    differs = [np.abs(images[0][c].astype(int) - images[1][c].astype(int)).mean() for c in ("wrist", "front")]
    assert max(differs) > 1.0


def test_the_purple_light_is_an_extra_light():
    plain = LIFTEnv("book_insertion", obs_type="state").model.nlight
    shifted = LIFTEnv("book_insertion", obs_type="state", purple_light=True)
    assert shifted.model.nlight == plain + 1
    assert mujoco.mj_name2id(shifted.model, mujoco.mjtObj.mjOBJ_LIGHT, "purple") >= 0


def test_reward_sums_to_the_graded_score():
    from lerobot_lift.sim.experts import make_expert

    env = make_env("book_insertion", obs_type="state")
    expert = make_expert(env)
    env.reset(seed=1)
    total = 0.0
    while True:
        _, reward, terminated, truncated, info = env.step(expert.act(env))
        total += reward
        if terminated or truncated:
            break
    assert total == pytest.approx(info["score"]) and info["score"] == 1.0
