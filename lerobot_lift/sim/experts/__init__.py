"""Scripted experts for the three tasks: ``make_expert(task_or_env)``."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from lerobot_lift.sim.experts.base import Expert
from lerobot_lift.sim.experts.book import BookExpert
from lerobot_lift.sim.experts.hanoi import HanoiExpert
from lerobot_lift.sim.experts.towel import TowelExpert

EXPERTS: dict[str, type[Expert]] = {cls.task: cls for cls in (TowelExpert, BookExpert, HanoiExpert)}


def make_expert(task_or_env: str | gym.Env, **kwargs: Any) -> Expert:
    """The scripted expert of a task, given its name or an env of it; ``kwargs`` go to the expert class."""
    if isinstance(task_or_env, gym.Env):
        task = getattr(task_or_env.unwrapped, "task", None)
    else:
        task = task_or_env
    if task not in EXPERTS:
        raise ValueError(f"No expert for task {task!r}; expected one of {sorted(EXPERTS)}.")
    return EXPERTS[task](**kwargs)


__all__ = ["EXPERTS", "BookExpert", "Expert", "HanoiExpert", "TowelExpert", "make_expert"]
