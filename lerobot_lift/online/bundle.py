"""A loaded policy with its processors, as the actor and evaluation run it, and its in-place weight swap.

Before a checkpoint replaces a running policy it is validated (:func:`validate_checkpoint_files`, then
:meth:`PolicyBundle.dry_run`): every tensor of its safetensors files finite, the same input and output
features and shapes as the running policy's, and one action from a real observation, finite and of the
action's shape. A failure raises :class:`CheckpointValidationError` and the running weights stay.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.configs.train import TRAIN_CONFIG_NAME
from lerobot.policies.factory import has_peft_adapter_config, make_pre_post_processors
from lerobot.utils.constants import ACTION
from peft import PeftConfig, PeftModel
from safetensors import safe_open
from safetensors.torch import load_file

from lerobot_lift.data.frames import policy_batch
from lerobot_lift.data.schema import camera_key
from lerobot_lift.keys import ENV_PIXELS
from lerobot_lift.policy.configuration_lift import with_overrides
from lerobot_lift.policy.grafting import SAFETENSORS_FILE, load_weights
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


def feature_differences(running: Any, new: Any) -> list[str]:
    """The input/output features whose presence, type or shape differ between two policy configs."""

    def features(config: Any) -> dict[str, tuple[str, tuple[int, ...]]]:
        found = {**(config.input_features or {}), **(config.output_features or {})}
        return {k: (str(getattr(f.type, "value", f.type)), tuple(f.shape)) for k, f in found.items()}

    a, b = features(running), features(new)
    return [
        f"{k}: running {a.get(k, 'absent')}, checkpoint {b.get(k, 'absent')}"
        for k in sorted(a.keys() | b.keys())
        if a.get(k) != b.get(k)
    ]


def validate_checkpoint_files(path: str | Path, running: PolicyBundle | None) -> None:
    """Refuse a checkpoint with non-finite tensors, or with other features than the running policy's.

    Reads only files: nothing is loaded into a model. Raises :class:`CheckpointValidationError`.
    """
    bad = nonfinite_tensors(path)
    if bad:
        raise CheckpointValidationError(f"{path} has NaN/Inf in {len(bad)} tensor(s): {bad[:5]}")
    if running is not None and running.saved_config is not None:
        differences = feature_differences(running.saved_config, PreTrainedConfig.from_pretrained(path))
        if differences:
            raise CheckpointValidationError(
                f"{path} has other features than the running policy: {differences}"
            )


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

    def swap_weights(
        self, path: str | Path, step: int, check: Callable[[PolicyBundle], None] | None = None
    ) -> PolicyBundle | None:
        """This bundle running checkpoint ``path``'s weights, copied in place; None if it cannot be.

        A learner's checkpoints share one config and one set of normaliser stats, so between them only
        ``model.safetensors`` changes: copying the weights into the running policy skips rebuilding the
        model, the config parse and the processors (about 6x faster at the tiny size). Any other file
        differing from the running checkpoint's means a whole ``load``. The weights load by the same
        rule as ``from_pretrained`` (``grafting.load_weights``), which checks every name and shape
        before copying, so a file that does not fit raises and leaves the running weights untouched.
        ``check`` (e.g. :meth:`dry_run`) is called on the swapped bundle; if it raises, the previous
        weights are loaded back and the error is raised. They come from the running checkpoint's own
        weights file, opened (memory-mapped: read only if a restore is needed, and kept even if the
        channel prunes it meanwhile; channel checkpoints are published by rename, never rewritten) before
        the swap; only where that file cannot be opened is a CPU copy taken.
        """
        new = Path(path)
        if self.saved_config is None or not _same_except_weights(new, Path(self.source)):
            return None
        previous: Callable[[], None] | None = None
        if check is not None:
            previous = self._restorer()
        with torch.no_grad():
            load_weights(self.policy, self.saved_config, load_file(str(new / SAFETENSORS_FILE)))
        self.policy.reset()
        swapped = PolicyBundle(
            self.policy, self.preprocessor, self.postprocessor, step, str(new), self.saved_config
        )
        if previous is not None:
            try:
                check(swapped)
            except Exception:
                previous()
                self.policy.reset()
                raise
        return swapped

    def _restorer(self) -> Callable[[], None]:
        """A function that puts the running weights back, made before they are overwritten."""
        try:
            running = safe_open(str(Path(self.source) / SAFETENSORS_FILE), framework="pt")
        except Exception:  # its weights file gone before we got here: a copy of the weights in memory
            copied = _weights_in_memory(self.policy)

            def from_copy() -> None:
                with torch.no_grad():
                    self.policy.load_state_dict(copied)

            return from_copy

        def from_file() -> None:  # by the same rule that loaded them
            weights = {name: running.get_tensor(name) for name in running.keys()}  # noqa: SIM118
            with torch.no_grad():
                load_weights(self.policy, self.saved_config, weights)

        return from_file

    def action_dim(self) -> int | None:
        feature = (self.policy.config.output_features or {}).get(ACTION)
        return None if feature is None else int(feature.shape[-1])

    def dry_run(self, observation: dict, task: str) -> None:
        """One action from ``observation``, which must be finite and of the policy's action shape; the
        policy is reset after, so the next rollout starts a fresh chunk. Raises
        :class:`CheckpointValidationError`."""
        try:
            action = self.act(observation, task)
        except (OSError, MemoryError, torch.OutOfMemoryError):
            raise  # this machine's trouble, not the checkpoint's: never a reason to quarantine it
        except Exception as e:
            raise CheckpointValidationError(f"{self.source}: the dry forward pass failed: {e!r}") from e
        finally:
            self.policy.reset()
        expected = self.action_dim()
        if expected is not None and action.shape != (expected,):
            raise CheckpointValidationError(
                f"{self.source}: the dry forward pass gave an action of shape {action.shape}, expected ({expected},)"
            )
        if not np.isfinite(action).all():
            raise CheckpointValidationError(
                f"{self.source}: the dry forward pass gave a non-finite action {action}"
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


def _weights_in_memory(policy: Any) -> dict[str, torch.Tensor]:
    """A CPU copy of ``policy``'s state (as big as the model: only where its file cannot be kept open)."""
    return {k: v.detach().to("cpu", copy=True) for k, v in policy.state_dict().items()}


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
