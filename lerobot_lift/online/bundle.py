"""A loaded policy with its processors, as the evaluation runs it on the sim, and what checkpoints are refused for.

The DAgger actor (``lerobot_lift.rollout``) swaps checkpoints into LeRobot's running policy in place
(:mod:`lerobot_lift.online.swap`, :mod:`lerobot_lift.rollout.follow`); a checkpoint it finds unfit raises
:class:`CheckpointValidationError`.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies.factory import has_peft_adapter_config, make_pre_post_processors
from lerobot.utils.constants import ACTION
from peft import PeftConfig, PeftModel
from safetensors import safe_open

from lerobot_lift.data.frames import policy_batch
from lerobot_lift.data.schema import camera_key
from lerobot_lift.keys import ENV_PIXELS
from lerobot_lift.policy.configuration_lift import with_overrides
from lerobot_lift.policy.modeling_lift import LIFTPolicy


class CheckpointValidationError(ValueError):
    """A checkpoint that must not replace the running policy; the message names what is wrong."""


def nonfinite_tensors(path: str | Path) -> list[str]:
    """``file:tensor`` for every floating tensor with a NaN or Inf in the checkpoint's safetensors files
    (the weights, a PEFT adapter, the normaliser statistics)."""
    bad = []
    for file in sorted(Path(path).glob("*.safetensors")):
        with safe_open(str(file), framework="pt") as f:
            for name in f.keys():  # noqa: SIM118 (safe_open is no mapping)
                tensor = f.get_tensor(name)
                if tensor.is_floating_point() and not torch.isfinite(tensor).all():
                    bad.append(f"{file.name}:{name}")
    return bad


@dataclass
class PolicyBundle:
    """A loaded policy with its processors, and the checkpoint step it came from."""

    policy: Any
    preprocessor: Any
    postprocessor: Any
    step: int
    source: str
    saved_config: Any = None  # the checkpoint's own config, before overrides: how its weights load

    @classmethod
    def load(
        cls, path: str | Path, step: int, device: str = "cpu", overrides: dict | None = None
    ) -> PolicyBundle:
        saved = PreTrainedConfig.from_pretrained(path)
        config = with_overrides(copy.deepcopy(saved), overrides or {})
        config.device = device
        if has_peft_adapter_config(str(path)):  # a PEFT learner's: its base model, then the adapter
            peft_config = PeftConfig.from_pretrained(str(path))
            base = LIFTPolicy.from_pretrained(peft_config.base_model_name_or_path, config=config)
            policy = PeftModel.from_pretrained(base, str(path), config=peft_config)
        else:
            policy = LIFTPolicy.from_pretrained(path, config=config)
        pre, post = make_pre_post_processors(
            policy.config,
            pretrained_path=str(path),
            preprocessor_overrides={"device_processor": {"device": device}},
        )
        return cls(policy, pre, post, step, str(path), saved)

    def action_dim(self) -> int | None:
        feature = (self.policy.config.output_features or {}).get(ACTION)
        return None if feature is None else int(feature.shape[-1])

    def check_env(self, env: Any) -> None:
        """Raise :class:`ImageSizeMismatchError` if ``env`` renders images at another size than the policy's."""
        check_image_sizes(self.saved_config or self.policy.config, getattr(env, "observation_space", None))

    @torch.no_grad()
    def act(self, observation: dict, task: str) -> np.ndarray:
        batch = self.preprocessor(policy_batch(observation, task))
        action = self.postprocessor(self.policy.select_action(batch))
        return action[0].cpu().numpy().astype(np.float32)


class ImageSizeMismatchError(ValueError):
    """The env's camera images are not the size the policy was trained on."""


def check_image_sizes(config: Any, observation_space: Any) -> None:
    """Refuse an env whose cameras render at another size than the policy's image features.

    pi0.5 would resize (with padding) whatever it gets to ``image_resolution``, so a policy trained on 32 px
    images runs on 224 px ones with no error, on pictures unlike any it was trained on.
    """
    pixels = (getattr(observation_space, "spaces", None) or {}).get(ENV_PIXELS)
    if pixels is None:  # a state-only env
        return
    for cam, space in pixels.spaces.items():
        feature = (config.input_features or {}).get(camera_key(cam))
        if feature is None:
            continue
        trained, rendered = tuple(feature.shape[-2:]), tuple(space.shape[:2])
        if trained != rendered:
            raise ImageSizeMismatchError(
                f"The policy was trained on {trained[0]}x{trained[1]} {cam!r} images but the env renders "
                f"{rendered[0]}x{rendered[1]}: make the env at the policy's size (env image_size={trained[0]}; "
                f"lerobot-eval --env.image_size={trained[0]})."
            )
