"""An env observation as a LIFT dataset frame and as a policy batch: the one place that maps its keys.

The observation is LeRobot's gym layout (``pixels`` per camera, ``agent_pos``) plus ``wrench``, as the
sim returns it (:mod:`lerobot_lift.keys`). The collector and the DAgger actor record through
:func:`dataset_frame`, the actor and evaluation act through :func:`policy_batch`; the rollout strategy,
whose frames come from LeRobot's DAgger loop, shares :func:`force_fields`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from lerobot.envs.utils import preprocess_observation
from lerobot.utils.constants import ACTION, OBS_STATE, TASK

from lerobot_lift.data.schema import camera_key
from lerobot_lift.keys import (
    ENV_AGENT_POS,
    ENV_PIXELS,
    ENV_WRENCH,
    HAS_FORCE,
    INTERVENTION,
    OBS_WRENCH,
    WRENCH_DIM,
)


def force_fields(wrench: Any, *, has_force: bool, intervention: bool) -> dict[str, np.ndarray]:
    """A frame's three force-schema values; without force the wrench is the zero placeholder."""
    return {
        OBS_WRENCH: np.asarray(wrench, np.float32) if has_force else np.zeros(WRENCH_DIM, np.float32),
        HAS_FORCE: np.array([float(has_force)], np.float32),
        INTERVENTION: np.array([float(intervention)], np.float32),
    }


def dataset_frame(
    observation: Mapping[str, Any], action: Any, task: str, *, has_force: bool, intervention: bool
) -> dict[str, Any]:
    """The observation at step t with the action sent at t, as a frame of the LIFT schema."""
    frame: dict[str, Any] = {camera_key(cam): image for cam, image in observation[ENV_PIXELS].items()}
    frame[OBS_STATE] = np.asarray(observation[ENV_AGENT_POS], np.float32)
    frame[ACTION] = np.asarray(action, np.float32)
    frame.update(force_fields(observation[ENV_WRENCH], has_force=has_force, intervention=intervention))
    frame[TASK] = task
    return frame


def policy_batch(observation: Mapping[str, Any], task: str) -> dict[str, Any]:
    """One env observation in LeRobot's batch format (what ``lerobot-eval`` feeds the preprocessor)."""
    batch = preprocess_observation({k: v for k, v in observation.items() if k != ENV_WRENCH})
    if ENV_WRENCH in observation:
        wrench = torch.as_tensor(np.asarray(observation[ENV_WRENCH]), dtype=torch.float32)
        batch[OBS_WRENCH] = wrench[None]
    batch[TASK] = [task]
    return batch
