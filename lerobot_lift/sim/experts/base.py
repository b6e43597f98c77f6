"""Scripted experts: controllers that act as a human teleoperator would, from what they perceive plus the wrench.

An expert plays the operator of the paper's robot. It does not read the world's hidden quantities: each
episode it draws **noisy estimates** of them (:meth:`Expert.perceive`: a few millimetres laterally, more in
depth, where a camera is weak) and acts on those, correcting them from contact as it goes (a jam, an early
touch, the board pushing back). ``use_force=False`` makes the **force-blind** twin: the same estimates, the
wrench ignored. The gap between the two is the benchmark's own proof that force is necessary
(``tests/test_sim_necessity.py``).

An expert never relies on having driven the episode itself: every call re-reads the phase of the task from the
simulator (``env.unwrapped``), so DAgger corrections may hand it the robot at any moment. Its memory is its
beliefs about this episode's world and a few recovery counters, cleared by :meth:`Expert.reset` and re-drawn
when the env starts a new episode.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from lerobot_lift.sim.env import LIFTEnv, validate_action
from lerobot_lift.sim.layout import ACTION_DIM
from lerobot_lift.sim.robot import MAX_OPENING
from lerobot_lift.sim.rotations import R_DOWN, euler_to_ee

GRIPPER_WEIGHT = 0.5  # a full open/close disagreement (2.0 apart) counts as 1.0 in `deviation`


class Expert(abc.ABC):
    """Base class: ``act(env)`` returns the expert's 7-D action for the env's current state.

    Args:
        use_force: read the wrench (the operator feels contact); ``False`` is the force-blind twin.
        perception_scale: multiplies the estimates' noise (0: perfect perception, for tests).
    """

    task: ClassVar[str]

    def __init__(self, use_force: bool = True, perception_scale: float = 1.0) -> None:
        self.use_force = bool(use_force)
        self.perception_scale = float(perception_scale)
        self._cache: tuple[int, int, int, np.ndarray] | None = None
        self._episode: tuple[int, int] | None = None
        self.belief: Any = None
        self.reset()

    def reset(self) -> None:
        """Forget this episode's beliefs and recovery memory; call at the start of every episode."""
        self._cache = None
        self._episode = None
        self.belief = None

    def act(self, env: gym.Env) -> np.ndarray:
        """The expert action (float32, shape (7,)) for the current state of ``env``.

        Repeated calls at the same env step return the same action without advancing the expert's memory, so
        ``deviation`` and ``act`` may both be called before stepping.
        """
        lift = unwrap(env)
        if lift.task != self.task:
            raise ValueError(f"{type(self).__name__} drives {self.task!r}, got an env of task {lift.task!r}.")
        episode = (id(lift), lift.episode)
        if self._episode != episode:
            self.reset()
            self._episode = episode
            rng = np.random.default_rng(lift.perception_seed)
            self.belief = self.perceive(lift, rng, self.perception_scale)
            self.new_episode(lift)
        key = (*episode, lift.elapsed_steps)
        if self._cache is not None and self._cache[:3] == key:
            return self._cache[3].copy()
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

    def wrench(self, env: LIFTEnv) -> np.ndarray:
        """What the expert feels: the last period's wrench (sensor frame), or nothing if force-blind."""
        return env.wrench.copy() if self.use_force else np.zeros(6)

    def towards(
        self, env: LIFTEnv, pos: np.ndarray, rot: np.ndarray, opening: float, max_step: float | None = None
    ) -> np.ndarray:
        """``Robot.action_towards``: with force, stepping from the measured TCP (contact is felt, so pushing
        through it is a decision); force-blind, from the commanded one, a position controller that goes where
        it believes the goal is whatever holds the hand back."""
        return env.robot.action_towards(pos, rot, opening, max_step, from_command=not self.use_force)

    def tcp(self, env: LIFTEnv) -> np.ndarray:
        """Where the expert takes the TCP to be: measured with force, commanded when blind."""
        return env.robot.tcp_pos if self.use_force else env.robot.target.pos.copy()

    def world_force(self, env: LIFTEnv) -> np.ndarray:
        """The felt force in the world frame."""
        rot = env.data.site_xmat[env.ft.site].reshape(3, 3)
        return rot @ self.wrench(env)[:3]

    @abc.abstractmethod
    def perceive(self, env: LIFTEnv, rng: np.random.Generator, scale: float) -> Any:
        """This episode's estimates of the world (the truth in ``env.lift_task.world`` plus noise x ``scale``)."""

    def new_episode(self, env: LIFTEnv) -> None:  # noqa: B027  (optional hook)
        """Reset per-episode recovery memory (called after :meth:`perceive`)."""

    @abc.abstractmethod
    def _plan(self, env: LIFTEnv) -> np.ndarray:
        """Compute the action from the beliefs, what the camera would show and, unless blind, the wrench."""


def unwrap(env: gym.Env) -> LIFTEnv:
    lift = env.unwrapped
    if not isinstance(lift, LIFTEnv):
        raise TypeError(f"Experts drive LIFTEnv instances, got {type(lift).__name__}.")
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
