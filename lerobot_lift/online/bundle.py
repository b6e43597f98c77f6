"""A loaded policy with its processors, as the actor and evaluation run it, and its in-place weight swap."""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.configs.train import TRAIN_CONFIG_NAME
from lerobot.policies.factory import has_peft_adapter_config, make_pre_post_processors
from peft import PeftConfig, PeftModel
from safetensors.torch import load_file

from lerobot_lift.data.frames import policy_batch
from lerobot_lift.data.schema import camera_key
from lerobot_lift.keys import ENV_PIXELS
from lerobot_lift.policy.grafting import SAFETENSORS_FILE, load_weights
from lerobot_lift.policy.modeling_lift import LIFTPolicy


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
        config = PreTrainedConfig.from_pretrained(path)
        saved = copy.deepcopy(config)
        for key, value in (overrides or {}).items():
            setattr(config, key, value)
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

    def swap_weights(self, path: str | Path, step: int) -> PolicyBundle | None:
        """This bundle running checkpoint ``path``'s weights, copied in place; None if it cannot be.

        A learner's checkpoints share one config and one set of normaliser stats, so between them only
        ``model.safetensors`` changes: copying the weights into the running policy skips rebuilding the
        model, the config parse and the processors (about 6x faster at the tiny size). Any other file
        differing from the running checkpoint's means a whole ``load``. The weights load by the same
        rule as ``from_pretrained`` (``grafting.load_weights``), which checks every name and shape
        before copying, so a file that does not fit raises and leaves the running weights untouched.
        """
        new = Path(path)
        if self.saved_config is None or not _same_except_weights(new, Path(self.source)):
            return None
        with torch.no_grad():
            load_weights(self.policy, self.saved_config, load_file(str(new / SAFETENSORS_FILE)))
        self.policy.reset()
        return PolicyBundle(
            self.policy, self.preprocessor, self.postprocessor, step, str(new), self.saved_config
        )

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


def _same_except_weights(new: Path, old: Path) -> bool:
    """Whether two checkpoint directories hold the same config and processor files.

    Folders count too: since LeRobot 0.7 the tokenizer step saves its tokenizer in ``tokenizer/``.
    """

    def files(root: Path) -> set[Path]:
        found = {p.relative_to(root) for p in root.rglob("*") if p.is_file()}
        return found - {Path(SAFETENSORS_FILE), Path(TRAIN_CONFIG_NAME)}

    try:  # the old directory may have been pruned from the channel meanwhile
        names = files(new)
        return names == files(old) and all((old / n).read_bytes() == (new / n).read_bytes() for n in names)
    except OSError:
        return False
