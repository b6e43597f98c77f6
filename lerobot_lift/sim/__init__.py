"""MuJoCo sim of the paper's three tasks (towel folding, book insertion, Hanoi ring placement).

Importing this package registers the gymnasium ids ``lerobot_lift/TowelFold-v0``, ``lerobot_lift/BookInsertion-v0``
and ``lerobot_lift/HanoiRing-v0``. See ``docs/sim.md``.
"""

import os

# Headless by default: MuJoCo picks its GL backend when it is first imported, so this must come first.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from lerobot_lift.sim.registration import GYM_IDS, MAX_EPISODE_STEPS, TASK_NAMES, make_env, register_envs

register_envs()

__all__ = ["GYM_IDS", "MAX_EPISODE_STEPS", "TASK_NAMES", "make_env", "register_envs"]
