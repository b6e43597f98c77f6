"""What LIFT reads of LeRobot's sim robot and rollout loop that LeRobot does not expose (LeRobot 0.7.x).

- :func:`local_gym_env`: the gymnasium env a ``SimRobot`` steps in this process. The sim's scripted operator
  reads the scene's privileged state through it (as a person sees the scene the robot is in), and the
  rollout films render its front view. LeRobot keeps it private (``SimRobot._env._envs[0]``); an env on
  ``lerobot-env-server`` or in a worker process has none here, and this returns None.
- :func:`free_running_timer`: LeRobot's ``CycleTimer`` without its pacing sleep. Every LeRobot control loop
  sleeps each tick to ``1 / fps`` and ``check_control_rate`` ties ``--fps`` to the sim's 10 Hz; a sim
  robot advances only on ``send_action``, so a sim loop can run its ticks back to back.

``tests/test_compat.py`` checks both against the installed LeRobot; upstream, a ``SimRobot.gym_env``
property and a ``CycleTimer(pace=False)`` would replace them (docs/online.md).
"""

from __future__ import annotations

import math
from typing import Any

from lerobot.utils.cycle_timer import CycleTimer


def local_gym_env(robot: Any) -> Any | None:
    """The gymnasium env behind a LeRobot ``SimRobot`` (or its rollout wrapper) in this process, else None."""
    from lerobot.robots.sim_robot import SimRobot
    from lerobot.sim import LocalVectorEnv

    inner = getattr(robot, "inner", robot)  # lerobot.rollout's ThreadSafeRobot wraps the robot
    if not isinstance(inner, SimRobot):
        return None
    vector = getattr(inner, "_env", None)
    if not isinstance(vector, LocalVectorEnv) or getattr(vector, "_batched", False):
        return None
    envs = getattr(vector, "_envs", None) or []
    # One env, built here (a worker process's env is a proxy without the gymnasium API).
    if len(envs) != 1 or not hasattr(envs[0], "unwrapped"):
        return None
    return envs[0]


def free_running_timer(fps: float) -> CycleTimer:
    """A ``CycleTimer`` that keeps its cadence statistics but never sleeps and never calls a tick slow."""
    timer = CycleTimer(fps)
    timer.tick_interval = 0.0  # every deadline is the tick's start: wait() has nothing to sleep
    timer.cycle_interval = math.inf  # no "slower than the target FPS" warning for a loop that is not paced
    return timer
