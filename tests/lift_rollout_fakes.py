"""For ``lerobot-rollout`` tests: a LeRobot ``Robot`` wrapping the sim (features named as a real robot
reports them), a scripted ``Teleoperator`` (the sim's expert, with an intervention switch), and tiny LIFT
checkpoints for that robot (a stage-one one and what a learner would publish after it).

Importing this module registers ``--robot.type=lift_test_sim_arm`` and ``--teleop.type=lift_test_sim_expert``.
Both run in the test process; the teleoperator reads the arm's env through :data:`ARMS` (by robot id), as a
human operator sees the scene the robot is in.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.factory import make_pre_post_processors
from lerobot.robots import Robot, RobotConfig
from lerobot.teleoperators import Teleoperator, TeleoperatorConfig
from lerobot.teleoperators.utils import TeleopEvents

from lerobot_lift import LIFTPolicy
from lerobot_lift.policy.tiny import tiny_lift_config

STATE_NAMES = ("x.pos", "y.pos", "z.pos", "roll.pos", "pitch.pos", "yaw.pos", "gripper.pos")
WRENCH_NAMES = ("fx", "fy", "fz", "tx", "ty", "tz")
# The sim's end-effector velocity commands and gripper command, in [-1, 1].
ACTION_NAMES = ("x.vel", "y.vel", "z.vel", "roll.vel", "pitch.vel", "yaw.vel", "gripper.vel")
CAMERA = "wrist"

IMAGE = 32

ARMS: dict[str, SimArm] = {}


@RobotConfig.register_subclass("lift_test_sim_arm")
@dataclass(kw_only=True)
class SimArmConfig(RobotConfig):
    task: str = "book_insertion"
    image_size: int = 32
    seed: int = 0
    wrench_names: list[str] = field(default_factory=lambda: list(WRENCH_NAMES))


class SimArm(Robot):
    """The sim behind a real robot's interface: ``x.pos`` .. state, ``fx`` .. wrench, a ``wrist`` camera."""

    config_class = SimArmConfig
    name = "lift_test_sim_arm"

    def __init__(self, config: SimArmConfig):
        super().__init__(config)
        from lerobot_lift.sim import make_env

        self.config = config
        self.env = make_env(config.task, image_size=config.image_size, obs_type="pixels_agent_pos")
        self._obs: dict[str, Any] | None = None
        self.reported: list[dict[str, Any]] = []  # every observation handed out
        self.received: list[np.ndarray] = []  # every command applied
        ARMS[config.id] = self

    @property
    def observation_features(self) -> dict:
        size = self.config.image_size
        return {
            **dict.fromkeys(STATE_NAMES, float),
            **dict.fromkeys(self.config.wrench_names, float),
            CAMERA: (size, size, 3),
        }

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(ACTION_NAMES, float)

    @property
    def is_connected(self) -> bool:
        return self._obs is not None

    def connect(self, calibrate: bool = True) -> None:
        self._obs, _ = self.env.reset(seed=self.config.seed)

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def get_observation(self) -> dict[str, Any]:
        obs = self._obs
        out = {
            **{n: float(v) for n, v in zip(STATE_NAMES, obs["agent_pos"], strict=True)},
            **{n: float(v) for n, v in zip(self.config.wrench_names, obs["wrench"], strict=True)},
            CAMERA: obs["pixels"][CAMERA].copy(),
        }
        self.reported.append(out)
        return out

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        command = np.clip(np.array([action[n] for n in ACTION_NAMES], np.float32), -1.0, 1.0)
        self._obs, _, terminated, truncated, _ = self.env.step(command)
        if terminated or truncated:
            self._obs, _ = self.env.reset()
        self.received.append(command)
        return action

    def disconnect(self) -> None:
        self.env.close()
        self._obs = None


@TeleoperatorConfig.register_subclass("lift_test_sim_expert")
@dataclass(kw_only=True)
class SimExpertConfig(TeleoperatorConfig):
    arm: str  # the id of the SimArm whose scene the expert reads
    # [start, end) windows of event polls (one per control tick) in which the operator intervenes.
    intervene: list[list[int]] = field(default_factory=list)


class SimExpert(Teleoperator):
    """The sim's scripted expert as an operator: its action, and an intervention switch on a schedule."""

    config_class = SimExpertConfig
    name = "lift_test_sim_expert"
    # Called with the poll index before each poll, e.g. to publish a checkpoint at a given tick.
    on_poll: Callable[[int], None] | None = None

    def __init__(self, config: SimExpertConfig):
        super().__init__(config)
        self.config = config
        self.polls = 0
        self.expert = None
        self.given: list[dict[str, float]] = []  # every action handed out

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(ACTION_NAMES, float)

    @property
    def feedback_features(self) -> dict:
        return {}

    @property
    def is_connected(self) -> bool:
        return self.expert is not None

    def connect(self, calibrate: bool = True) -> None:
        from lerobot_lift.sim.experts import make_expert

        self.expert = make_expert(self.arm.env)
        self.expert.reset()

    @property
    def arm(self) -> SimArm:
        return ARMS[self.config.arm]

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def get_action(self) -> dict[str, float]:
        action = {n: float(v) for n, v in zip(ACTION_NAMES, self.expert.act(self.arm.env), strict=True)}
        self.given.append(action)
        return action

    def get_teleop_events(self) -> dict[TeleopEvents, bool]:
        poll = self.polls
        self.polls += 1
        if SimExpert.on_poll is not None:
            SimExpert.on_poll(poll)
        return {TeleopEvents.IS_INTERVENTION: any(a <= poll < b for a, b in self.config.intervene)}

    def send_feedback(self, feedback: dict[str, Any]) -> None:
        pass

    def disconnect(self) -> None:
        self.expert = None


# ----- checkpoints for the arm ------------------------------------------------------------------------
def _stats(dim: int) -> dict[str, np.ndarray]:
    zeros, ones = np.zeros(dim, np.float32), np.ones(dim, np.float32)
    return {"mean": zeros, "std": ones, "min": -ones, "max": ones, "q01": -ones, "q99": ones}


def stage_one(out: Path) -> Path:
    """An untrained tiny LIFT checkpoint for the fake arm: wrist camera, 7-d state, wrench, 7-d action."""
    inputs = {
        f"observation.images.{CAMERA}": PolicyFeature(FeatureType.VISUAL, (3, IMAGE, IMAGE)),
        "observation.state": PolicyFeature(FeatureType.STATE, (len(STATE_NAMES),)),
        "observation.wrench": PolicyFeature(FeatureType.STATE, (6,)),
    }
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (len(ACTION_NAMES),))}
    config = tiny_lift_config(input_features=inputs, output_features=outputs, force_scale=10.0)
    torch.manual_seed(0)
    stats = {"observation.state": _stats(7), "observation.wrench": _stats(6), "action": _stats(7)}
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    for obj in (LIFTPolicy(config), pre, post):
        obj.save_pretrained(out)
    return out


def learner_checkpoint(stage: Path, out: Path) -> Path:
    """What a learner publishes after training from ``stage``: new weights and new normaliser statistics."""
    shutil.copytree(stage, out)
    policy = LIFTPolicy.from_pretrained(stage)
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if "force_cross_attn" in name:
                p.add_(0.1)
    policy.save_pretrained(out)
    stats = {"observation.state": _stats(7), "observation.wrench": _stats(6), "action": _stats(7)}
    stats["observation.state"]["q99"] = np.full(7, 2.0, np.float32)
    pre, post = make_pre_post_processors(policy.config, dataset_stats=stats)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out
