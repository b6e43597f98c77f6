"""``--teleop.type=lift_sim_operator``: the sim's scripted operator as a LeRobot ``Teleoperator``.

The paper's operator intervenes when the policy stalls, when force nears the safety limit, or when the policy
is about to do what a competent operator would not (:class:`~lerobot_lift.online.corrector.ScriptedCorrector`
says when). In the sim that operator is the task's scripted expert with privileged state: it reads the scene
through LeRobot's sim robot (:func:`lerobot_lift.compat.sim_robot.local_gym_env`), as a person watches the
scene the robot is in, and raises LeRobot's intervention event (``TeleopEvents.IS_INTERVENTION``) exactly
when the corrector takes over. ``lift_dagger`` with ``--strategy.input_device=teleop`` follows that event as
it follows a gamepad's, so a correction reaches D_f through the same path as on a robot.

The corrector also judges the policy's proposal for the step (a deviation from the plan, a gripper about to
drop what it holds, a push into a resisting contact) and hands back once the proposal is close to the plan:
``lift_dagger`` shows it each tick's proposal through :meth:`LIFTSimOperator.review` before it acts.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from lerobot.teleoperators import Teleoperator, TeleoperatorConfig
from lerobot.teleoperators.utils import TeleopEvents

from lerobot_lift.compat.sim_robot import local_gym_env
from lerobot_lift.keys import ENV_AGENT_POS, ENV_SCORE, ENV_WRENCH, WRENCH_NAMES
from lerobot_lift.online.corrector import CorrectorConfig, Decision, ScriptedCorrector
from lerobot_lift.sim.experts import make_expert
from lerobot_lift.sim.layout import ACTION_NAMES, STATE_NAMES

TELEOP_TYPE = "lift_sim_operator"


@TeleoperatorConfig.register_subclass(TELEOP_TYPE)
@dataclass(kw_only=True)
class LIFTSimOperatorConfig(TeleoperatorConfig):
    """The corrector's rules (``--teleop.corrector.stall_steps=25`` ...); see ``CorrectorConfig``."""

    corrector: CorrectorConfig = field(default_factory=CorrectorConfig)


def env_observation(observation: dict[str, Any]) -> dict[str, np.ndarray]:
    """A robot observation of the lift sim (named floats) in the env's layout: ``agent_pos`` and ``wrench``."""
    return {
        ENV_AGENT_POS: np.array([observation[n] for n in STATE_NAMES], np.float32),
        ENV_WRENCH: np.array([observation[n] for n in WRENCH_NAMES], np.float32),
    }


class LIFTSimOperator(Teleoperator):
    """The task's scripted expert taking over from the policy by the corrector's rules."""

    config_class = LIFTSimOperatorConfig
    name = TELEOP_TYPE

    def __init__(self, config: LIFTSimOperatorConfig):
        super().__init__(config)
        self.config = config
        self._connected = False
        self._env: Any = None
        self._corrector: ScriptedCorrector | None = None
        self._decision = Decision(False)

    # ----- the Teleoperator interface -----------------------------------------------------------------
    @property
    def action_features(self) -> dict[str, type]:
        return dict.fromkeys(ACTION_NAMES, float)

    @property
    def feedback_features(self) -> dict[str, type]:
        return {}  # not actuated: LeRobot's DAgger does not drive it to the robot's pose

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self, calibrate: bool = True) -> None:
        self._connected = True

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def get_action(self) -> dict[str, float]:
        """The expert's action: the correction while it is in control, else its plan for this step."""
        self._require_attached()
        action = self._decision.action if self._decision.take_over else self._corrector.expert.act(self._env)
        return {name: float(v) for name, v in zip(ACTION_NAMES, action, strict=True)}

    def get_teleop_events(self) -> dict[TeleopEvents, bool]:
        return {TeleopEvents.IS_INTERVENTION: bool(self._decision.take_over)}

    def send_feedback(self, feedback: dict[str, Any]) -> None:
        pass

    def disconnect(self) -> None:
        self._connected = False
        self._env = self._corrector = None

    # ----- what lift_dagger adds ----------------------------------------------------------------------
    def attach(self, robot: Any) -> None:
        """Watch ``robot``'s scene: a LeRobot sim robot of the lift env, stepped in this process."""
        env = local_gym_env(robot)
        if env is None or not hasattr(env.unwrapped, "lift_task"):
            raise ValueError(
                f"--teleop.type={TELEOP_TYPE} reads the sim's privileged state: run it with --robot.type=sim "
                "--robot.env.type=lift, the env stepped in this process (not on lerobot-env-server); got "
                f"{type(getattr(robot, 'inner', robot)).__name__}"
            )
        self._env = env
        self._corrector = ScriptedCorrector(
            make_expert(env), self.config.corrector, safety_threshold=env.unwrapped.safety_wrench_threshold
        )

    def start_episode(self) -> None:
        """Forget the last episode: call when the sim starts a new one."""
        self._require_attached()
        self._corrector.reset()
        self._decision = Decision(False)

    def review(self, observation: dict[str, Any], proposal: dict[str, float] | None) -> None:
        """Judge this step: the robot's observation and the policy's proposed action (None: not queried)."""
        self._require_attached()
        action = None if proposal is None else np.array([proposal[n] for n in ACTION_NAMES], np.float32)
        info = {ENV_SCORE: float(self._env.unwrapped.score)}
        self._decision = self._corrector.step(self._env, env_observation(observation), action, info)

    @property
    def trigger(self) -> str | None:
        """Why control was taken, on the step it was taken (a ``corrector.TRIGGERS`` name), else None."""
        return self._decision.trigger

    def _require_attached(self) -> None:
        if self._corrector is None:
            raise RuntimeError(
                f"{TELEOP_TYPE} has no scene: lift_dagger attaches it to the sim robot at setup"
            )
