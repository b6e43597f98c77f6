"""The wrench inside ``observation.state``: how a force/torque sensor's reading travels on LeRobot's wire.

LeRobot puts every float a ``Robot`` reports into one state vector (``hw_to_dataset_features``,
``build_dataset_frame``), so a wrist F/T sensor's ``fx .. tz`` arrive inside ``observation.state``, beside
the joints. The sim does the same where LeRobot drives it (its env config appends the wrench to the state, so
its sim robot reports it as a real robot does). :class:`LIFTWrenchFromStateStep` takes the named components
back out into ``observation.wrench`` before anything reads the state: for a sim robot and ``lerobot-eval``
it is the env's own preprocessor step, for a real robot the rollout strategy inserts it.

Imports LeRobot's processor types and the wire keys only, so the sim, the policy and the rollout share it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import (
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    RenameObservationsProcessorStep,
)
from lerobot.utils.constants import OBS_STATE

from lerobot_lift.keys import OBS_WRENCH, WRENCH_NAMES

__all__ = ["LIFTWrenchFromStateStep", "find_wrench_from_state", "insert_wrench_from_state"]


@ProcessorStepRegistry.register(name="lift_wrench_from_state")
@dataclass
class LIFTWrenchFromStateStep(ProcessorStep):
    """Take a robot's named wrench components out of ``observation.state`` into ``observation.wrench``.

    ``state_names`` names the incoming state's components in order; ``wrench_names`` the robot's wrench
    components, in LIFT's order (fx fy fz tx ty tz). The state keeps the other components, in their order.
    """

    state_names: list[str]
    wrench_names: list[str] = field(default_factory=lambda: list(WRENCH_NAMES))
    state_key: str = OBS_STATE
    force_key: str = OBS_WRENCH

    def __post_init__(self):
        self.state_names = list(self.state_names)
        self.wrench_names = list(self.wrench_names)
        if len(self.wrench_names) != len(WRENCH_NAMES):
            raise ValueError(
                f"wrench_names must name {len(WRENCH_NAMES)} components (fx fy fz tx ty tz order), "
                f"got {list(self.wrench_names)}"
            )
        missing = [n for n in self.wrench_names if n not in self.state_names]
        if missing:
            raise ValueError(
                f"The robot's state has no wrench component(s) {missing}: {self.state_key} has "
                f"{list(self.state_names)}. Name the robot's force/torque features with wrench_names"
            )
        self._wrench_index = [self.state_names.index(n) for n in self.wrench_names]
        self._state_index = [i for i, n in enumerate(self.state_names) if n not in self.wrench_names]

    @property
    def kept_names(self) -> list[str]:
        """The components the state keeps, in order."""
        return [self.state_names[i] for i in self._state_index]

    def split(self, state: Any) -> tuple[Any, Any]:
        """(state without the wrench, wrench) for a state (..., len(state_names)), tensor or array."""
        if state.shape[-1] != len(self.state_names):
            raise ValueError(
                f"'{self.state_key}' has shape {tuple(state.shape)}; expected (..., {len(self.state_names)}) "
                f"for its components {list(self.state_names)}"
            )
        return state[..., self._state_index], state[..., self._wrench_index]

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        observation = transition.get(TransitionKey.OBSERVATION) or {}
        if self.state_key not in observation:
            raise ValueError(
                f"'{self.state_key}' is missing; its components should be {list(self.state_names)}"
            )
        if self.force_key in observation:
            raise ValueError(
                f"'{self.force_key}' is already in the observation and would be replaced by the wrench in "
                f"'{self.state_key}'; drop the {type(self).__name__} step or the separate key"
            )
        state, wrench = self.split(observation[self.state_key])
        transition = transition.copy()
        transition[TransitionKey.OBSERVATION] = {**observation, self.state_key: state, self.force_key: wrench}
        return transition

    def get_config(self) -> dict[str, Any]:
        return {
            "state_names": list(self.state_names),
            "wrench_names": list(self.wrench_names),
            "state_key": self.state_key,
            "force_key": self.force_key,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        observation = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        state = observation.get(self.state_key)
        if state is not None:
            observation[self.state_key] = PolicyFeature(state.type, (len(self.kept_names),))
            observation[self.force_key] = PolicyFeature(state.type, (len(self._wrench_index),))
        return {**features, PipelineFeatureType.OBSERVATION: observation}


def find_wrench_from_state(pipeline: PolicyProcessorPipeline) -> LIFTWrenchFromStateStep | None:
    """The pipeline's wrench split, if it has one (a sim robot's env preprocessor brings its own)."""
    return next((s for s in pipeline.steps if isinstance(s, LIFTWrenchFromStateStep)), None)


def insert_wrench_from_state(
    pipeline: PolicyProcessorPipeline, step: LIFTWrenchFromStateStep
) -> PolicyProcessorPipeline:
    """Put ``step`` into a policy preprocessor in place: after its rename step, before anything reads state."""
    renames = [i for i, s in enumerate(pipeline.steps) if isinstance(s, RenameObservationsProcessorStep)]
    pipeline.steps.insert(renames[0] + 1 if renames else 0, step)
    return pipeline


def state_with_wrench_names(
    state_names: Sequence[str], wrench_names: Sequence[str] = WRENCH_NAMES
) -> list[str]:
    """A state's component names with the wrench's appended (those it lacks), as a robot reports them."""
    names = list(state_names)
    return names + [n for n in wrench_names if n not in names]
