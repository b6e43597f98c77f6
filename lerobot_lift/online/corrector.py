"""The sim's corrector: when the scripted operator takes control from the policy, and when it hands it back.

The paper's operator intervenes when the policy stalls, when force exceeds a safety threshold, or when
execution leaves what a competent operator would do. In sim the scripted expert plays the operator
(:class:`ScriptedCorrector`, behind LeRobot's teleoperator interface as ``--teleop.type=lift_sim_operator``,
:mod:`lerobot_lift.rollout.sim_operator`); on a robot a person at a LeRobot ``Teleoperator`` does. It returns
a :class:`Decision` per control step.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from lerobot_lift.keys import ENV_AGENT_POS, ENV_SCORE, ENV_WRENCH, WRENCH_DIM

TRIGGERS = ("stall", "safety_wrench", "pushing", "deviation", "gripper", "operator")


@dataclass(frozen=True)
class Decision:
    """This step's action source: the corrector's action when ``take_over``, else the policy's."""

    take_over: bool
    action: np.ndarray | None = None
    trigger: str | None = None  # why control was taken, on the step it was taken


class Corrector(Protocol):
    def reset(self) -> None: ...

    def step(self, env: Any, observation: dict, policy_action: np.ndarray | None, info: dict) -> Decision: ...


@dataclass
class CorrectorConfig:
    # Stall: the score has not risen and the end effector moved less than `stall_motion` metres over
    # the last `stall_steps` steps.
    stall_steps: int = 25
    stall_motion: float = 0.004
    # Deviation: the policy's action is farther than `deviation_tol` (action units) from the expert's
    # plan for `deviation_steps` consecutive steps.
    deviation_tol: float = 0.6
    deviation_steps: int = 3
    # ...or at once when it is farther than `critical_tol` (e.g. releasing a held object: a flipped
    # gripper command counts about 1), as an operator stops an irreversible mistake.
    critical_tol: float = 0.9
    # ...or at once when the gripper command differs from the plan's by more than this (of 2): about to
    # release a held object or to close on nothing.
    gripper_tol: float = 0.6
    # Safety: the force norm exceeds this fraction of the env's safety stop threshold.
    safety_fraction: float = 0.7
    # Pushing: for `pushing_steps` consecutive steps the policy commands motion into a contact that resists
    # it with more than `pushing_force` N (the wrench against the commanded direction), as an operator who
    # feels the arm press on something it should not stops it.
    pushing_force: float = 8.0  # above a held book's weight (4.4 N) plus its inertia when lifted
    pushing_steps: int = 2
    # Once in control the corrector keeps it for at least `min_takeover_steps`, then hands back when
    # the policy's proposal is within `handback_tol` of the plan (or after `max_takeover_steps`).
    min_takeover_steps: int = 10
    max_takeover_steps: int = 60
    handback_tol: float = 0.3

    def __post_init__(self) -> None:
        # stall_steps = 0 would call every step a stall, so every frame would become a correction.
        for name in (
            "stall_steps",
            "deviation_steps",
            "pushing_steps",
            "min_takeover_steps",
            "max_takeover_steps",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"corrector.{name} must be a positive int, got {value!r}")
        if self.min_takeover_steps > self.max_takeover_steps:
            raise ValueError(
                f"corrector.min_takeover_steps ({self.min_takeover_steps}) must be <= max_takeover_steps "
                f"({self.max_takeover_steps})"
            )
        # A threshold of inf turns its trigger off; 0 where it is a distance (stall_motion 0: no stall,
        # handback_tol 0: hand back only at max_takeover_steps).
        for name, zero_ok in (
            ("stall_motion", True),
            ("deviation_tol", False),
            ("critical_tol", False),
            ("gripper_tol", False),
            ("safety_fraction", False),
            ("pushing_force", False),
            ("handback_tol", True),
        ):
            value = getattr(self, name)
            number = not isinstance(value, bool) and isinstance(value, (int, float)) and not math.isnan(value)
            if not number or value < 0 or (value == 0 and not zero_ok):
                bound = ">= 0" if zero_ok else "> 0"
                raise ValueError(f"corrector.{name} must be a number {bound} (inf: off), got {value!r}")


class ScriptedCorrector:
    """The sim's operator: a scripted expert with privileged state, able to take over from any state."""

    def __init__(self, expert, config: CorrectorConfig | None = None, safety_threshold: float | None = None):
        self.expert = expert
        self.config = config or CorrectorConfig()
        self.safety_threshold = safety_threshold
        self.reset()

    def reset(self) -> None:
        self.expert.reset()
        self.in_control = False
        self._held = 0
        self._deviating = 0
        self._pushing = 0
        self._history: deque[tuple[float, np.ndarray]] = deque(maxlen=self.config.stall_steps + 1)

    def _trigger(self, env: Any, observation: dict, policy_action: np.ndarray, info: dict) -> str | None:
        cfg = self.config
        wrench = np.asarray(observation.get(ENV_WRENCH, np.zeros(WRENCH_DIM)), dtype=np.float64)
        if (
            self.safety_threshold is not None
            and np.linalg.norm(wrench[:3]) > cfg.safety_fraction * self.safety_threshold
        ):
            return "safety_wrench"
        self._pushing = self._pushing + 1 if _resists(wrench, policy_action) > cfg.pushing_force else 0
        if self._pushing >= cfg.pushing_steps:
            return "pushing"
        if abs(float(policy_action[-1]) - float(self.expert.act(env)[-1])) > cfg.gripper_tol:
            return "gripper"
        deviation = self.expert.deviation(env, policy_action)
        self._deviating = self._deviating + 1 if deviation > cfg.deviation_tol else 0
        if self._deviating >= cfg.deviation_steps or deviation > cfg.critical_tol:
            return "deviation"
        self._history.append(
            (float(info.get(ENV_SCORE, 0.0)), np.asarray(observation[ENV_AGENT_POS][:3], np.float64))
        )
        if len(self._history) > cfg.stall_steps:
            (score0, pos0), (score1, _) = self._history[0], self._history[-1]
            travel = max(np.linalg.norm(p - pos0) for _, p in self._history)
            if score1 <= score0 and travel < cfg.stall_motion:
                return "stall"
        return None

    def step(self, env: Any, observation: dict, policy_action: np.ndarray | None, info: dict) -> Decision:
        """This step's decision. ``policy_action`` is the policy's proposal for the step; while in control it
        may be None (a policy served remotely is not queried during a correction): control is then handed
        back after ``min_takeover_steps``, the plan having been followed."""
        cfg = self.config
        if self.in_control:
            self._held += 1
            close = policy_action is None or self.expert.deviation(env, policy_action) <= cfg.handback_tol
            if self._held >= cfg.max_takeover_steps or (self._held >= cfg.min_takeover_steps and close):
                self.in_control = False
                self._deviating = 0
                self._history.clear()
                return Decision(False)
            return Decision(True, self.expert.act(env))
        trigger = self._trigger(env, observation, policy_action, info)
        if trigger is None:
            return Decision(False)
        self.in_control = True
        self._held = 0
        return Decision(True, self.expert.act(env), trigger)


def _resists(wrench: np.ndarray, action: np.ndarray) -> float:
    """How hard (N) the measured force opposes the commanded translation; both are in the end-effector frame."""
    move = np.asarray(action[:3], dtype=np.float64)
    norm = float(np.linalg.norm(move))
    if norm < 0.1:  # holding still: nothing is being pushed into
        return 0.0
    return float(-(wrench[:3] @ move) / norm)
