"""Grafting LIFT onto pi0.5, and strict checkpoint loading.

pi0.5's own ``from_pretrained`` only prints missing keys, so a half-loaded model trains silently; here
every missing, unexpected or mismatched key is an error that names it. Keys are checked after LeRobot's
own load-time renames (checkpoints saved before transformers 5.6 name the SigLIP tower
``vision_tower.vision_model.*``), so every checkpoint ``PI05Policy`` loads, LIFT loads too.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lerobot.configs import PreTrainedConfig
from lerobot.policies.factory import PEFT_ADAPTER_CONFIG_NAME
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import PI05Policy
from lerobot.policies.utils import rename_legacy_vision_model_keys
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import Tensor

from lerobot_lift.compat import pi05 as compat_pi05
from lerobot_lift.compat import variants
from lerobot_lift.policy.configuration_lift import LIFTConfig, config_file_errors, with_overrides
from lerobot_lift.policy.processor_safety import check_processor_configs

SAFETENSORS_FILE = "model.safetensors"
# Prefixes of the parameters LIFT adds on top of pi0.5: absent from a pi0.5 checkpoint being grafted.
LIFT_ONLY_PREFIXES: tuple[str, ...] = (
    "model.paligemma_with_expert.reactive_expert.",
    "model.reactive_",
    "model.force_",
)
# Of those, the ones trained from scratch (``force_lr_scale``); the reactive expert is pi0.5's copy.
FORCE_PATH_PREFIXES: tuple[str, ...] = ("model.force_encoder.", "model.force_cross_attn.")
# LIFT's paper defaults, kept when grafting unless passed as overrides (pi0.5's own defaults differ).
LIFT_OWNED_FIELDS = ("chunk_size", "n_action_steps", "optimizer_lr", "optimizer_weight_decay")


class CheckpointKeyError(KeyError):
    """A checkpoint whose keys do not match the model; the message lists them."""

    def __str__(self) -> str:
        return str(self.args[0])


def resolve_weights_file(path: str | Path, revision: str | None = None, **hub_kwargs: Any) -> str:
    """``model.safetensors`` of a local checkpoint directory or a hub repo id."""
    if os.path.isdir(path):
        file = os.path.join(path, SAFETENSORS_FILE)
        if not os.path.isfile(file) and os.path.isfile(os.path.join(path, PEFT_ADAPTER_CONFIG_NAME)):
            raise FileNotFoundError(
                f"{path} holds a PEFT adapter ({PEFT_ADAPTER_CONFIG_NAME}), not full weights: load it with "
                "lerobot.policies.factory.make_policy (the config has use_peft=true), which loads the "
                "adapter's base model with from_pretrained and then the adapter"
            )
        if not os.path.isfile(file):
            raise FileNotFoundError(f"{SAFETENSORS_FILE} not found in checkpoint directory {path}")
        return file
    from huggingface_hub import hf_hub_download

    try:
        return hf_hub_download(str(path), SAFETENSORS_FILE, revision=revision, **hub_kwargs)
    except Exception as e:
        raise FileNotFoundError(
            f"Could not get {SAFETENSORS_FILE} of '{path}' from the Hugging Face hub ({type(e).__name__}: {e}). "
            "Offline, pass a local checkpoint directory instead of a hub id."
        ) from e


def _alias_groups(model) -> dict[str, list[str]]:
    """State-dict keys that share storage (tied weights): loading one loads all."""
    by_ptr: dict[int, list[str]] = {}
    for key, tensor in model.state_dict(keep_vars=True).items():
        by_ptr.setdefault(tensor.data_ptr(), []).append(key)
    return {k: group for group in by_ptr.values() for k in group}


def _listing(title: str, keys: list[str], limit: int = 20) -> str:
    shown = "\n  ".join(keys[:limit])
    more = f"\n  ... and {len(keys) - limit} more" if len(keys) > limit else ""
    return f"{title} ({len(keys)}):\n  {shown}{more}"


def load_state_dict_strict(
    model, state_dict: Mapping[str, Tensor], ignore_missing_prefixes=(), ignore_unexpected_prefixes=()
) -> None:
    """Load, raising :class:`CheckpointKeyError` on any missing, unexpected or mismatched key."""
    own = model.state_dict()
    aliases = _alias_groups(model)
    state_dict = dict(state_dict)
    # The rename PreTrainedPolicy registers as a load_state_dict pre-hook, applied before the check.
    rename_legacy_vision_model_keys(model, state_dict, "")
    state_dict = {k: v for k, v in state_dict.items() if not k.startswith(tuple(ignore_unexpected_prefixes))}
    unexpected = sorted(k for k in state_dict if k not in own)
    mismatched = sorted(
        f"{k}: checkpoint {tuple(state_dict[k].shape)} vs model {tuple(own[k].shape)}"
        for k in state_dict
        if k in own and tuple(state_dict[k].shape) != tuple(own[k].shape)
    )
    missing = sorted(
        k
        for k in own
        if k not in state_dict
        and not k.startswith(tuple(ignore_missing_prefixes))
        and not any(a in state_dict for a in aliases.get(k, ()))
    )
    if unexpected or mismatched or missing:
        parts = [
            _listing(title, keys)
            for title, keys in (
                ("missing keys", missing),
                ("unexpected keys", unexpected),
                ("mismatched shapes", mismatched),
            )
            if keys
        ]
        raise CheckpointKeyError(f"Checkpoint does not match {type(model).__name__}:\n" + "\n".join(parts))
    model.load_state_dict(dict(state_dict), strict=False)


def pi05_keys(policy, state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """pi0.5's own key fixes (openpi naming, adaRMS, the ``model.`` prefix), as its from_pretrained."""
    return policy._convert_openpi_state_dict(dict(state_dict))


def load_pi05_weights(policy, state_dict: Mapping[str, Tensor]) -> None:
    """Load every pi0.5 weight into a LIFT policy, then copy the base expert into the reactive one."""
    load_state_dict_strict(policy, pi05_keys(policy, state_dict), ignore_missing_prefixes=LIFT_ONLY_PREFIXES)
    if policy.config.uses_force:
        policy.model.copy_base_to_reactive()


def lift_config_from_pi05(pi05_config: PI05Config, **overrides: Any) -> LIFTConfig:
    """A LIFTConfig with pi0.5's settings (features, sizes, dtype, ...) and LIFT's overrides."""
    values = {
        f.name: getattr(pi05_config, f.name)
        for f in dataclasses.fields(PI05Config)
        if f.init and f.name not in LIFT_OWNED_FIELDS
    }
    values = {k: dataclasses.replace(v) if dataclasses.is_dataclass(v) else v for k, v in values.items()}
    values.update(overrides)
    return LIFTConfig(**values)


def variants_of_instance(pi05: PI05Policy) -> dict[str, Any]:
    """Variant names for the sizes a pi0.5 *instance* actually has (registering new ones if needed)."""
    pwe = pi05.model.paligemma_with_expert
    vlm = variants.spec_from_hf(pwe.paligemma.config.text_config, pwe.paligemma.config.vision_config)
    expert = variants.spec_from_hf(pwe.gemma_expert.config)
    names = {"paligemma_variant": variants.name_for(vlm), "action_expert_variant": variants.name_for(expert)}
    custom = {n: variants.EXTRA_VARIANTS[n].to_dict() for n in names.values() if n.startswith("custom_")}
    return {**names, "custom_variants": custom}


def graft(cls, pi05: PI05Policy | str | Path, **overrides: Any):
    """``LIFTPolicy.from_pi05``: a pi0.5 instance, a local checkpoint directory or a hub id."""
    if isinstance(pi05, (str, Path)):
        with compat_pi05.variant_sizes():  # a pi0.5 checkpoint may be of an extra size
            pi05_config = PreTrainedConfig.from_pretrained(pi05)
        if pi05_config.type != "pi05":
            raise ValueError(f"'{pi05}' is a '{pi05_config.type}' checkpoint, not a pi05 one")
        policy = cls(lift_config_from_pi05(pi05_config, **overrides))
        load_pi05_weights(policy, load_file(resolve_weights_file(pi05)))
        return policy
    if not isinstance(pi05, PI05Policy) or isinstance(pi05, cls):
        raise TypeError(
            f"from_pi05 expects a PI05Policy, a checkpoint directory or a hub id, got {type(pi05)}"
        )
    config = lift_config_from_pi05(pi05.config, **{**variants_of_instance(pi05), **overrides})
    policy = cls(config)
    load_pi05_weights(policy, pi05.state_dict())
    return policy.to(next(pi05.parameters()).device)


def load_weights(policy, saved: PreTrainedConfig, weights: Mapping[str, Tensor]) -> None:
    """Load weights saved under config ``saved`` into ``policy``: strictly, or grafted when force modes differ.

    The one rule for ``from_pretrained`` and for swapping a running policy's weights in place.
    """
    if saved.type == "pi05":
        load_pi05_weights(policy, weights)
    elif policy.config.force_mode == "none" and saved.force_mode != "none":
        # A vision-only run from a LIFT checkpoint: its pi0.5 part, without the reactive modules.
        logging.info("force_mode='none': the checkpoint's reactive expert and force path are not loaded")
        load_state_dict_strict(policy, weights, ignore_unexpected_prefixes=LIFT_ONLY_PREFIXES)
    elif policy.config.uses_force and saved.force_mode == "none":
        # A vision-only LIFT checkpoint is a pi0.5: graft the reactive expert onto it.
        load_pi05_weights(policy, weights)
    else:
        load_state_dict_strict(policy, weights)


def load_pretrained(cls, path: str | Path, config: LIFTConfig | None = None, **kwargs: Any):
    """``LIFTPolicy.from_pretrained``: a ``lift`` checkpoint strictly, or a ``pi05`` one grafted."""
    revision = kwargs.get("revision")
    hub_kwargs = {k: kwargs[k] for k in ("cache_dir", "force_download", "token") if k in kwargs}
    with config_file_errors(path), compat_pi05.variant_sizes():  # a pi0.5 checkpoint may be of an extra size
        saved = PreTrainedConfig.from_pretrained(path, revision=revision, **hub_kwargs)
    if Path(path).is_dir():  # its processors are loaded next, by whoever loads this policy
        check_processor_configs(path)
    weights_file = resolve_weights_file(path, revision=revision, **hub_kwargs)
    try:
        weights = load_file(weights_file)
    except SafetensorError as e:  # names no file
        raise ValueError(f"{weights_file} cannot be read as safetensors ({e}): a cut or damaged file") from e
    if saved.type == "pi05":
        if config is None:
            config = lift_config_from_pi05(saved)
        else:
            # The sizes must follow the weights being grafted, and the config's checks hold for them.
            sizes = {
                name: getattr(saved, name)
                for name in ("paligemma_variant", "action_expert_variant", "image_resolution")
                if getattr(config, name) != getattr(saved, name)
            }
            if sizes:
                logging.info("Grafting: %s taken from the pi05 checkpoint", sizes)
                try:
                    with_overrides(config, sizes)
                except ValueError as e:
                    raise ValueError(f"Grafting '{path}' with its sizes {sizes}: {e}") from e
                # On the caller's object: lerobot-train saves and builds processors from that config.
                for name, value in sizes.items():
                    setattr(config, name, value)
    elif saved.type != "lift":
        raise ValueError(f"'{path}' is a '{saved.type}' checkpoint; LIFT loads 'lift' or 'pi05' checkpoints")
    policy = cls(config if config is not None else saved)
    load_weights(policy, saved, weights)
    policy.to(policy.config.device)
    policy.eval()
    return policy
