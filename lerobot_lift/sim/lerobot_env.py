"""LeRobot integration: the ``lift`` env type (``--env.type=lift --env.task=book_insertion``).

``make_env`` builds the envs from :meth:`LIFTEnvConfig.sim_settings` (LeRobot's gym integration). LeRobot's
view of the env is a robot's: the wrench rides inside ``observation.state`` as six more named components
(``x .. gripper_opening, fx .. tz``), as a real robot's F/T sensor does, so LeRobot's sim robot
(``--robot.type=sim --robot.env.type=lift``) reports it like any robot float feature. The env's own
preprocessor (:meth:`LIFTEnvConfig.get_env_processors`, which ``lerobot-eval`` and the sim robot's rollout run
before the policy's) takes it back out into ``observation.wrench`` (float32, (n_envs, 6)), so a policy sees the
state (7) and the wrench (6) as in the datasets; ``features`` describe that policy side.

The env's reward is the increment of the graded score, so in ``lerobot-eval``'s ``eval_info.json`` the
``avg_sum_reward`` is the paper's mean graded score and ``pc_success`` its success rate. Each episode's graded
score is its ``score`` metric and its end reason is one-hot in its ``metrics`` there
(``per_task[i].metrics.per_episode[j].metrics``, e.g. ``{"score": 0.4, "end_side_collision": 1.0}``; read it
with :func:`lerobot_lift.sim.ending.end_reason`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig, _gym_settings
from lerobot.processor import PolicyProcessorPipeline
from lerobot.sim.integrations.utils import parse_camera_names
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from lerobot_lift.keys import (
    ENV_AGENT_POS,
    ENV_WRENCH,
    ENV_WRENCH_STREAM,
    OBS_WRENCH,
    OBS_WRENCH_STREAM,
    WRENCH_DIM,
    WRENCH_NAMES,
)
from lerobot_lift.sim.layout import (
    ACTION_DIM,
    ACTION_NAMES,
    CAMERAS,
    EMBODIMENTS,
    ROBOT_TYPE,
    STATE_DIM,
    STATE_NAMES,
)
from lerobot_lift.sim.registration import GYM_IDS, MAX_EPISODE_STEPS
from lerobot_lift.wrench_state import LIFTWrenchFromStateStep

# LeRobot's observation.state: the arm's state, then the wrench (what a robot with a wrist F/T sensor reports).
LEROBOT_STATE_NAMES: tuple[str, ...] = (*STATE_NAMES, *WRENCH_NAMES)


@EnvConfig.register_subclass("lift")
@dataclass
class LIFTEnvConfig(EnvConfig):
    """The MuJoCo towel / book / Hanoi tasks. Every field is also a ``--env.<field>`` CLI option."""

    task: str = "book_insertion"
    fps: int = 10
    episode_length: int = MAX_EPISODE_STEPS  # 2 minutes at 10 Hz
    obs_type: str = "pixels_agent_pos"
    render_mode: str = "rgb_array"
    image_size: int = 64
    render_size: int = 256
    cameras: str = "wrist"  # comma separated subset of "wrist,front"
    wrench_noise_std: float = 0.05
    safety_wrench_threshold: float | None = 40.0
    blue_towel: bool = False
    alt_tablecloth: bool = False
    purple_light: bool = False
    grey_book: bool = False
    # "robot" (wrist phone camera, F/T sensor) or "handheld" (the stage-one device: its own camera, no wrench).
    embodiment: str = "robot"
    # Also observe the period's raw F/T samples as observation.wrench_stream, (substeps, 6): (50, 6) at
    # the rigid tasks' 500 Hz, (25, 6) on the towel's 250 Hz physics.
    wrench_stream: bool = False
    # Language prompt; None uses the task's own description.
    instruction: str | None = None
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {ACTION: ACTION, ENV_AGENT_POS: OBS_STATE, ENV_WRENCH: OBS_WRENCH}
    )

    def __post_init__(self) -> None:
        if self.task not in GYM_IDS:
            raise ValueError(f"Unknown lift task {self.task!r}; expected one of {list(GYM_IDS)}.")
        if self.fps != 10:
            raise ValueError(f"The lift sim runs at 10 Hz; got fps={self.fps}.")
        if not self.episode_length > 0:
            raise ValueError(f"episode_length must be a positive number of steps, got {self.episode_length}.")
        if self.embodiment not in EMBODIMENTS:
            raise ValueError(
                f"Unknown lift embodiment {self.embodiment!r}; expected one of {list(EMBODIMENTS)}."
            )
        cams = parse_camera_names(self.cameras)
        unknown = sorted(set(cams) - set(CAMERAS))
        if unknown:
            raise ValueError(f"Unknown lift camera(s) {unknown}; expected a subset of {list(CAMERAS)}.")
        if self.obs_type == "pixels_agent_pos":
            for cam in cams:
                self.features[f"pixels/{cam}"] = PolicyFeature(
                    type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3)
                )
                self.features_map[f"pixels/{cam}"] = f"{OBS_IMAGES}.{cam}"
        elif self.obs_type != "state":
            raise ValueError(
                f"Unsupported obs_type {self.obs_type!r}; expected 'pixels_agent_pos' or 'state'."
            )
        self.features[ENV_AGENT_POS] = PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))
        self.features[ENV_WRENCH] = PolicyFeature(type=FeatureType.STATE, shape=(WRENCH_DIM,))
        if self.wrench_stream:
            from lerobot_lift.sim.tasks import TASKS

            samples = TASKS[self.task].control_substeps()
            self.features[ENV_WRENCH_STREAM] = PolicyFeature(
                type=FeatureType.STATE, shape=(samples, WRENCH_DIM)
            )
            self.features_map[ENV_WRENCH_STREAM] = OBS_WRENCH_STREAM

    @property
    def package_name(self) -> str:
        return "lerobot_lift.sim"  # importing it registers the gymnasium ids

    @property
    def gym_id(self) -> str:
        return GYM_IDS[self.task]

    def sim_settings(self) -> dict[str, Any]:
        from lerobot_lift.sim.tasks import TASKS

        instruction = self.instruction or TASKS[self.task].description
        settings = _gym_settings(self, "delta", LEROBOT_STATE_NAMES, ACTION_NAMES, instruction)
        return {**settings, "robot_type": ROBOT_TYPE}

    def get_env_processors(self) -> tuple[PolicyProcessorPipeline, PolicyProcessorPipeline]:
        """The wrench out of LeRobot's state into ``observation.wrench``, before the policy's preprocessor."""
        split = LIFTWrenchFromStateStep(state_names=list(LEROBOT_STATE_NAMES))
        return PolicyProcessorPipeline(steps=[split]), PolicyProcessorPipeline(steps=[])

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        return {
            "image_size": self.image_size,
            "cameras": tuple(parse_camera_names(self.cameras)),
            "obs_type": self.obs_type,
            "render_mode": self.render_mode,
            "render_size": self.render_size,
            "wrench_noise_std": self.wrench_noise_std,
            "safety_wrench_threshold": self.safety_wrench_threshold,
            "blue_towel": self.blue_towel,
            "alt_tablecloth": self.alt_tablecloth,
            "purple_light": self.purple_light,
            "grey_book": self.grey_book,
            "embodiment": self.embodiment,
            "wrench_stream": self.wrench_stream,
            "max_episode_steps": self.episode_length,
            "state_with_wrench": True,
        }
