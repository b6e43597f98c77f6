"""LeRobot integration: the ``lift`` env type, the wrench in the policy batch, and ``lerobot-eval`` end to end."""

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from lerobot.configs import FeatureType
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env, make_env_pre_post_processors
from lerobot.envs.utils import env_to_policy_features, prepare_canonical_observation
from lift_test_utils import run_entry_point_in_process

import lerobot_lift  # noqa: F401  # registers the env type
from lerobot_lift.sim import GYM_IDS
from lerobot_lift.sim.ending import end_reason
from lerobot_lift.sim.lerobot_env import LIFTEnvConfig

TASKS = list(GYM_IDS)


def test_env_type_lift_is_registered_with_the_policy_features():
    cfg = EnvConfig.get_choice_class("lift")(task="book_insertion", image_size=64)
    assert isinstance(cfg, LIFTEnvConfig) and cfg.type == "lift"
    assert cfg.gym_id == "lerobot_lift/BookInsertion-v0" and cfg.gym_kwargs["max_episode_steps"] == 1200
    features = env_to_policy_features(cfg)
    assert features["observation.images.wrist"].type is FeatureType.VISUAL
    assert features["observation.images.wrist"].shape == (3, 64, 64)
    assert features["observation.state"].shape == (7,)
    assert features["observation.wrench"].type is FeatureType.STATE
    assert features["observation.wrench"].shape == (6,)
    assert features["action"].shape == (7,)


def test_bad_env_config_is_rejected_by_name():
    with pytest.raises(ValueError, match="Unknown lift task 'folding'"):
        LIFTEnvConfig(task="folding")
    with pytest.raises(ValueError, match="camera"):
        LIFTEnvConfig(cameras="wrist,top")


@pytest.mark.parametrize("steps", [0, -5])
def test_non_positive_episode_length_is_refused_by_name(steps):
    with pytest.raises(ValueError, match=f"episode_length must be a positive number of steps, got {steps}"):
        LIFTEnvConfig(episode_length=steps)


def test_sim_settings_name_the_state_action_and_instruction():
    settings = LIFTEnvConfig(task="book_insertion").sim_settings()
    assert settings["task"] == "book_insertion" and settings["control_mode"] == "delta"
    # The wrench rides in LeRobot's state as a robot's F/T features do (its env preprocessor takes it out).
    assert settings["state_names"] == (
        *("x", "y", "z", "roll", "pitch", "yaw", "gripper_opening"),
        *("fx", "fy", "fz", "tx", "ty", "tz"),
    )
    assert settings["kwargs"]["gym_kwargs"]["state_with_wrench"] is True
    assert settings["action_names"] == ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
    assert settings["kwargs"]["instruction"] == "insert the book into the shelf slot"
    assert settings["kwargs"]["gym_id"] == "lerobot_lift/BookInsertion-v0"
    assert settings["robot_type"] == "lift_sim"
    own = LIFTEnvConfig(task="book_insertion", instruction="push the book home").sim_settings()
    assert own["kwargs"]["instruction"] == "push the book home"


def test_the_wrench_arrives_in_the_policy_batch_as_observation_wrench():
    cfg = LIFTEnvConfig(task="hanoi_ring", image_size=32, cameras="wrist,front")
    envs = make_env(cfg, n_envs=2)
    vec = envs["hanoi_ring"][0]  # LeRobot 0.7: {task: {task_id: vector env}}
    descriptor = vec.descriptor
    assert descriptor.action_feature.names == ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
    state = next(f for f in descriptor.features if f.name == "observation.state")
    names = ("x", "y", "z", "roll", "pitch", "yaw", "gripper_opening", "fx", "fy", "fz", "tx", "ty", "tz")
    assert state.names == names and "observation.wrench" not in {f.name for f in descriptor.features}
    obs, _ = vec.reset(seed=[0, 1])
    obs, *_ = vec.step(np.tile(np.array([0, 0, 0, 0, 0, 0, 1.0], np.float32), (2, 1)))
    # The vector env speaks LeRobot's keys, the wrench inside the state as a robot reports it.
    assert obs["observation.state"].shape == (2, 13)
    env_pre, _ = make_env_pre_post_processors(cfg, policy_cfg=None)
    batch = env_pre(prepare_canonical_observation(obs))
    assert batch["observation.wrench"].shape == (2, 6) and batch["observation.wrench"].dtype == torch.float32
    np.testing.assert_allclose(batch["observation.wrench"].numpy(), obs["observation.state"][:, 7:])
    np.testing.assert_allclose(batch["observation.state"].numpy(), obs["observation.state"][:, :7])
    assert batch["observation.state"].shape == (2, 7)
    assert batch["observation.images.wrist"].shape == (2, 3, 32, 32)
    assert batch["observation.images.front"].shape == (2, 3, 32, 32)
    # The ring's weight (30 g) is in there: the sensor is live, not a placeholder.
    assert 0.15 < float(batch["observation.wrench"][:, 2].mean()) < 0.5
    assert list(vec.call("task_description")) == ["place the ring onto the pole"] * 2
    vec.close()


# One control period (0.1 s) of physics steps: 2 ms on the rigid tasks, 4 ms on the towel's cloth.
@pytest.mark.parametrize("task, samples", [("book_insertion", 50), ("hanoi_ring", 50), ("towel_fold", 25)])
def test_the_declared_wrench_stream_has_the_shape_the_env_returns(task, samples):
    cfg = LIFTEnvConfig(task=task, obs_type="state", wrench_stream=True)
    assert cfg.features["wrench_stream"].shape == (samples, 6)
    assert cfg.features_map["wrench_stream"] == "observation.wrench_stream"
    env = gym.make(cfg.gym_id, **cfg.gym_kwargs)
    obs, _ = env.reset(seed=0)
    assert obs["wrench_stream"].shape == (samples, 6)
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_lerobot_eval_runs_end_to_end(task, trivial_policy, tmp_path, monkeypatch):
    """``lerobot-eval`` on each task: its own function (``eval_main``, what the command runs after LeRobot's
    plugin discovery) on the command's arguments, in this process: the config parsed from the command line,
    the policy and env built, the episodes run, eval_info.json and the videos written. The command itself, in
    a fresh interpreter (discovery registering ``--env.type=lift`` and the ``lift`` policy, LeRobot's default
    worker-process envs), runs in tests/test_policy_cli.py; in process the envs step here (no worker processes
    to start, each importing the sim)."""
    from lerobot.scripts import lerobot_eval

    out = tmp_path / "eval"
    argv = [
        "lerobot-eval",
        f"--policy.path={trivial_policy}",
        "--policy.device=cpu",
        "--env.type=lift",
        f"--env.task={task}",
        "--env.image_size=64",
        "--env.render_size=64",
        "--env.episode_length=4",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
        "--eval.use_async_envs=false",
        f"--output_dir={out}",
    ]
    run_entry_point_in_process(monkeypatch, lerobot_eval.eval_main, argv)
    info = json.loads((out / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2
    # LeRobot's success rate, and beside it the mean graded score (the env's reward sums to the score).
    assert 0.0 <= overall["pc_success"] <= 100.0
    assert 0.0 <= overall["avg_sum_reward"] <= 1.0
    videos = [Path(p) for p in overall["video_paths"]]
    assert len(videos) == 2 and all(p.is_file() and p.stat().st_size > 0 for p in videos)
    # Each episode's end reason, one-hot in LeRobot's per-episode metrics.
    episodes = [ep for t in info["per_task"] for ep in t["metrics"]["per_episode"]]
    assert len(episodes) == 2 and all(end_reason(ep["metrics"]) is not None for ep in episodes)


def _eval_in_process(policy_dir: Path, env_cfg: LIFTEnvConfig, n_episodes: int) -> dict:
    """LeRobot's own ``eval_policy`` on the lift vector env, as ``lerobot-eval`` runs it, in this process."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy

    policy_cfg = PreTrainedConfig.from_pretrained(policy_dir)
    policy_cfg.pretrained_path = policy_dir
    policy_cfg.device = "cpu"
    vec = make_env(env_cfg, n_envs=n_episodes)[env_cfg.task][0]
    env_pre, env_post = make_env_pre_post_processors(env_cfg, policy_cfg=policy_cfg)
    policy = make_policy(policy_cfg, env_cfg=env_cfg)
    pre, post = make_pre_post_processors(policy_cfg, pretrained_path=str(policy_dir))
    try:
        with torch.no_grad():
            return eval_policy(vec, policy, env_pre, env_post, pre, post, n_episodes=n_episodes, start_seed=0)
    finally:
        vec.close()


def test_eval_info_carries_each_episodes_end_reason(trivial_policy):
    timed_out = LIFTEnvConfig(task="hanoi_ring", image_size=64, episode_length=3)
    info = _eval_in_process(trivial_policy, timed_out, n_episodes=2)
    # The random policy may open the gripper and drop the ring before the limit: one reason per episode.
    for ep in info["per_episode"]:
        assert end_reason(ep["metrics"]) in {"time_limit", "ring_dropped"}
        assert sorted(ep["metrics"].values())[-1:] == [1.0] and sum(ep["metrics"].values()) == 1.0
    # The ring's weight (about 0.3 N) trips a 1 mN safety stop on the first step.
    stopped = LIFTEnvConfig(task="hanoi_ring", image_size=64, episode_length=3, safety_wrench_threshold=1e-3)
    info = _eval_in_process(trivial_policy, stopped, n_episodes=2)
    assert [end_reason(ep["metrics"]) for ep in info["per_episode"]] == ["safety_wrench"] * 2
    assert not any(ep["success"] for ep in info["per_episode"])


def test_end_reason_reads_one_reason_or_none():
    assert end_reason({"end_side_collision": 1.0, "end_time_limit": 0.0}) == "side_collision"
    assert end_reason({}) is None
    with pytest.raises(ValueError, match="More than one end reason"):
        end_reason({"end_success": 1.0, "end_time_limit": 1.0})


@pytest.mark.parametrize("task", TASKS)
def test_protocol_configs_are_10_rollouts_of_at_most_2_minutes(task):
    path = Path(__file__).parents[1] / "configs" / "env" / f"{task}.json"
    cfg = json.loads(path.read_text())
    env = dict(cfg["env"])
    assert env.pop("type") == "lift" and env["task"] == task
    env_cfg = LIFTEnvConfig(**env)
    assert env_cfg.episode_length / env_cfg.fps == 120.0
    assert cfg["eval"]["n_episodes"] == 10
