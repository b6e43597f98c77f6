"""Tiny configurations and synthetic batches: the ``dummy`` size for tests, benchmarks and the sim.

A batch here is what the model sees after the preprocessor: images in [0, 1], tokenized prompt,
normalised state/action, the wrench chunk and ``has_force``.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import PI05Policy
from lerobot.utils.constants import (
    ACTION,
    OBS_IMAGES,
    OBS_LANGUAGE_ATTENTION_MASK,
    OBS_LANGUAGE_TOKENS,
    OBS_STATE,
)

from lerobot_lift.compat.pi05 import variant_sizes
from lerobot_lift.keys import HAS_FORCE, OBS_WRENCH, WRENCH_DIM
from lerobot_lift.policy.configuration_lift import LIFTConfig
from lerobot_lift.policy.tokenizer import TINY_TOKENIZER_NAME

IMAGE_KEY = f"{OBS_IMAGES}.wrist"


def tiny_features(
    state_dim: int = 8, action_dim: int = 7, image_size: int = 32
) -> tuple[dict[str, PolicyFeature], dict[str, PolicyFeature]]:
    inputs = {
        IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)),
        OBS_STATE: PolicyFeature(FeatureType.STATE, (state_dim,)),
        OBS_WRENCH: PolicyFeature(FeatureType.STATE, (WRENCH_DIM,)),
    }
    return inputs, {ACTION: PolicyFeature(FeatureType.ACTION, (action_dim,))}


TINY_SETTINGS: dict[str, Any] = {
    "paligemma_variant": "dummy",
    "action_expert_variant": "dummy",
    "image_resolution": (32, 32),
    "text_tokenizer_name": TINY_TOKENIZER_NAME,
    "tokenizer_max_length": 48,
    "max_state_dim": 8,
    "max_action_dim": 8,
    "num_inference_steps": 4,
    "device": "cpu",
}


def tiny_lift_config(state_dim: int = 8, action_dim: int = 7, **overrides: Any) -> LIFTConfig:
    inputs, outputs = tiny_features(state_dim, action_dim, overrides.get("image_resolution", (32, 32))[0])
    values = {**TINY_SETTINGS, "input_features": inputs, "output_features": outputs, **overrides}
    return LIFTConfig(**values)


def tiny_pi05_config(
    state_dim: int = 8, action_dim: int = 7, chunk_size: int = 10, **overrides: Any
) -> PI05Config:
    """LeRobot's own PI05Config at the dummy size (checked inside :func:`~lerobot_lift.compat.pi05.variant_sizes`)."""
    inputs, outputs = tiny_features(state_dim, action_dim)
    inputs.pop(OBS_WRENCH)
    with variant_sizes():
        return PI05Config(
            **{**TINY_SETTINGS, "chunk_size": chunk_size, "n_action_steps": chunk_size, **overrides},
            input_features=inputs,
            output_features=outputs,
        )


def tiny_pi05(config: PI05Config | None = None, **overrides: Any) -> PI05Policy:
    """LeRobot's own PI05Policy at the dummy size (built inside :func:`~lerobot_lift.compat.pi05.variant_sizes`)."""
    with variant_sizes():
        return PI05Policy(config if config is not None else tiny_pi05_config(**overrides))


def random_batch(
    config: PI05Config,
    batch_size: int = 2,
    generator: torch.Generator | None = None,
    with_force: bool = True,
    prompt_len: int | None = None,
) -> dict[str, Any]:
    """A model-ready batch with random content (valid prompt tokens, then padding)."""
    g = generator or torch.Generator().manual_seed(0)
    res = config.image_resolution[0]
    max_len = config.tokenizer_max_length
    n_tok = prompt_len or max_len // 2
    tokens = torch.zeros(batch_size, max_len, dtype=torch.long)
    tokens[:, :n_tok] = torch.randint(4, 300, (batch_size, n_tok), generator=g)
    mask = torch.zeros(batch_size, max_len, dtype=torch.bool)
    mask[:, :n_tok] = True
    state_dim = config.input_features[OBS_STATE].shape[0]
    action_dim = config.output_features[ACTION].shape[0]
    batch: dict[str, Any] = {
        IMAGE_KEY: torch.rand(batch_size, 3, res, res, generator=g),
        OBS_STATE: torch.rand(batch_size, state_dim, generator=g) * 2 - 1,
        OBS_LANGUAGE_TOKENS: tokens,
        OBS_LANGUAGE_ATTENTION_MASK: mask,
        ACTION: torch.randn(batch_size, config.chunk_size, action_dim, generator=g),
    }
    if with_force:
        batch[OBS_WRENCH] = torch.randn(batch_size, config.chunk_size, WRENCH_DIM, generator=g)
        batch[HAS_FORCE] = torch.ones(batch_size)
    return batch
