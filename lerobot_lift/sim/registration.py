"""Gymnasium ids of the three tasks and the ``make_env`` factory."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import WrapperSpec

from lerobot_lift.keys import ENV_REASON
from lerobot_lift.sim.ending import end_info
from lerobot_lift.sim.scene import CONTROL_HZ

EPISODE_SECONDS = 120  # the paper's 2-minute limit
MAX_EPISODE_STEPS = EPISODE_SECONDS * CONTROL_HZ
GYM_IDS: dict[str, str] = {
    "towel_fold": "lerobot_lift/TowelFold-v0",
    "book_insertion": "lerobot_lift/BookInsertion-v0",
    "hanoi_ring": "lerobot_lift/HanoiRing-v0",
}
TASK_NAMES = tuple(GYM_IDS)


class TimeLimitReason(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Names gymnasium's ``TimeLimit`` truncation in ``info["reason"]`` and ``info["metrics"]`` (the env cannot see that wrapper)."""

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if truncated and not terminated and ENV_REASON not in info:
            info = end_info(info, "time_limit")
        return obs, reward, terminated, truncated, info


def register_envs() -> None:
    """Register the gymnasium ids (idempotent)."""
    for task, env_id in GYM_IDS.items():
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point="lerobot_lift.sim.env:LIFTEnv",
                kwargs={"task": task},
                max_episode_steps=MAX_EPISODE_STEPS,
                # Applied outside gymnasium's TimeLimit, so it sees that wrapper's truncation.
                additional_wrappers=(
                    WrapperSpec("TimeLimitReason", "lerobot_lift.sim.registration:TimeLimitReason", {}),
                ),
            )


def make_env(task: str, **kwargs: Any) -> gym.Env:
    """``gym.make`` the task by name (``"towel_fold"``, ``"book_insertion"``, ``"hanoi_ring"``).

    ``kwargs`` go to :class:`~lerobot_lift.sim.env.LIFTEnv`, except gymnasium's own ``gym.make`` options such as
    ``max_episode_steps`` and ``disable_env_checker``.
    """
    if task not in GYM_IDS:
        raise ValueError(f"Unknown task {task!r}; expected one of {list(GYM_IDS)}.")
    register_envs()
    return gym.make(GYM_IDS[task], **kwargs)
