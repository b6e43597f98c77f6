"""Scripted experts: privileged-state controllers that can take over from any state of their task.

An expert never relies on having driven the episode itself: every call re-reads the phase of the task from the
simulator (``env.unwrapped``), so DAgger corrections may hand it the robot at any moment. Its only memory is a few
recovery counters (e.g. how many times it backed off a jam), cleared by :meth:`Expert.reset`.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import gymnasium as gym
import numpy as np

from lerobot_lift.sim.env import LiftEnv, validate_action
from lerobot_lift.sim.layout import ACTION_DIM
from lerobot_lift.sim.robot import MAX_OPENING
from lerobot_lift.sim.rotations import R_DOWN, euler_to_ee

GRIPPER_WEIGHT = 0.5  # a full open/close disagreement (2.0 apart) counts as 1.0 in `deviation`


class Expert(abc.ABC):
    """Base class: ``act(env)`` returns the expert's 7-D action for the env's current state."""

    task: ClassVar[str]

    def __init__(self) -> None:
        self._cache: tuple[int, int, np.ndarray] | None = None
        self.reset()

    def reset(self) -> None:
        """Forget recovery memory; call at the start of every episode."""
        self._cache = None

    def act(self, env: gym.Env) -> np.ndarray:
        """The expert action (float32, shape (7,)) for the current state of ``env``.

        Repeated calls at the same env step return the same action without advancing the expert's memory, so
        ``deviation`` and ``act`` may both be called before stepping.
        """
        lift = unwrap(env)
        if lift.task != self.task:
            raise ValueError(f"{type(self).__name__} drives {self.task!r}, got an env of task {lift.task!r}.")
        key = (id(lift), lift.elapsed_steps)
        if self._cache is not None and self._cache[:2] == key:
            return self._cache[2].copy()
        action = np.clip(np.asarray(self._plan(lift), dtype=np.float32), -1.0, 1.0)
        self._cache = (*key, action)
        return action.copy()

    def deviation(self, env: gym.Env, action: np.ndarray) -> float:
        """Distance of a proposed ``action`` from the expert's: the Euclidean norm of their difference over the
        six motion dims and the gripper dim scaled by 0.5 (both actions clipped to [-1, 1]).

        0 means the proposal is exactly the expert's plan; a unit motion disagreement or a flipped gripper
        command each count about 1. An online DAgger corrector intervenes when this stays high, or when the env's
        ``score`` (``info["score"]``) stalls.
        """
        proposal = validate_action(action)
        diff = self.act(env).astype(np.float64) - proposal
        diff[ACTION_DIM - 1] *= GRIPPER_WEIGHT
        return float(np.linalg.norm(diff))

    @abc.abstractmethod
    def _plan(self, env: LiftEnv) -> np.ndarray:
        """Compute the action from privileged state."""


def unwrap(env: gym.Env) -> LiftEnv:
    lift = env.unwrapped
    if not isinstance(lift, LiftEnv):
        raise TypeError(f"Experts drive LiftEnv instances, got {type(lift).__name__}.")
    return lift


def down_rotation(yaw: float) -> np.ndarray:
    """End-effector rotation with the gripper pointing straight down at heading ``yaw``."""
    return euler_to_ee(np.array([0.0, 0.0, yaw]))


def rotation_aligning(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vector ``a`` onto unit vector ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -0.999999:
        return -np.eye(3) + 2 * np.outer(v, v)  # unreachable for our small tilts; keeps it defined
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


OPEN = MAX_OPENING
CLOSED = 0.0
__all__ = ["CLOSED", "OPEN", "R_DOWN", "Expert", "down_rotation", "rotation_aligning", "unwrap"]
