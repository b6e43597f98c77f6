"""LIFT's data layer: the force-aware LeRobotDataset schema, its writers and the D_v + D_f mixing.

- :mod:`~lerobot_lift.data.schema`: feature keys and :func:`lift_schema`;
- :mod:`~lerobot_lift.data.validation`: :func:`validate_lift_dataset`;
- :mod:`~lerobot_lift.data.recorder`: :class:`ForceEpisodeRecorder` (atomic, crash-safe episodes);
- :mod:`~lerobot_lift.data.recovery`: :func:`recover`, what an interrupted writer left removed;
- :mod:`~lerobot_lift.data.convert`: any LeRobotDataset to a vision-only LIFT one (``lift-convert-vision``);
- :mod:`~lerobot_lift.data.growing`: :class:`GrowingLeRobotDataset`, D_f read while it grows;
- :mod:`~lerobot_lift.data.mixing`: :class:`LIFTMixedDataset` over D_v and D_f;
- :mod:`~lerobot_lift.data.samplers`: symmetric (RLPD) and adaptive (SOP) batch samplers, their config;
- :mod:`~lerobot_lift.data.feedback`: the per-source loss feed from the training loop to the sampler;
- :mod:`~lerobot_lift.data.frames`: an env observation as a dataset frame and as a policy batch.

The training loop over the mix is :mod:`lerobot_lift.online.training` (``lift-train``): the data layer
knows no policy and no sim.

Names are imported lazily, so ``import lerobot_lift.data.feedback`` loads no other data module (the
package root still registers the policy and env types with LeRobot, as a plugin must).
"""

from importlib import import_module
from typing import Any

_EXPORTS = {
    "lift_schema": "schema",
    "validate_lift_dataset": "validation",
    "LIFTDatasetError": "validation",
    "ForceEpisodeRecorder": "recorder",
    "episode_info": "recorder",
    "convert_vision_dataset": "convert",
    "GrowingLeRobotDataset": "growing",
    "LIFTMixedDataset": "mixing",
    "SymmetricMixSampler": "samplers",
    "AdaptiveMixSampler": "samplers",
    "MixSamplerConfig": "samplers",
    "make_mix_sampler": "samplers",
    "publish_source_losses": "feedback",
    "subscribe": "feedback",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
