"""Pre/post processors of the ``lift`` policy: pi0.5's pipeline plus a force input step and our tokenizer step.

Order (as pi0.5's, openpi's): rename -> batch -> relative actions -> **force input** -> normalise ->
state into the prompt -> **tokenize** -> device; and unnormalise -> absolute actions -> cpu.

``make_pre_post_processors(lift_config, pretrained_path=...)`` loads a ``lift`` checkpoint's saved
pipelines. For a pi0.5 checkpoint being grafted (``--policy.type=lift --policy.pretrained_path=<pi05>``)
it loads pi0.5's pipelines (their stats, renames and device) and adds LIFT's two steps to them.

Where a robot's force/torque components arrive inside ``observation.state`` (LeRobot's rollout puts every
float a ``Robot`` reports there), :class:`lerobot_lift.wrench_state.LIFTWrenchFromStateStep` takes them out
into ``observation.wrench`` first.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from huggingface_hub.constants import CONFIG_NAME
from lerobot.configs import PipelineFeatureType, PolicyFeature, PreTrainedConfig
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
from lerobot.processor import (
    AbsoluteActionsProcessorStep,
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    RelativeActionsProcessorStep,
    TokenizerProcessorStep,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.processor.converters import batch_to_transition
from lerobot.processor.factory import load_pretrained_policy_processors
from lerobot.utils.constants import (
    POLICY_POSTPROCESSOR_DEFAULT_NAME,
    POLICY_PREPROCESSOR_DEFAULT_NAME,
)

from lerobot_lift.compat import pi05 as compat_pi05
from lerobot_lift.keys import HAS_FORCE, LIFT_BATCH_KEYS, OBS_WRENCH, WRENCH_DIM
from lerobot_lift.policy.configuration_lift import REFRESHING_MODES, LIFTConfig
from lerobot_lift.policy.inputs import force_inputs
from lerobot_lift.policy.processor_safety import checked_loading
from lerobot_lift.policy.tokenizer import load_tokenizer

# A wrench spread (q99 - q01, max - min, 2 std) below this is degenerate, e.g. a constant wrench in D_f.
# LeRobot's normaliser divides such a spread by eps = 1e-8, so a 5 N reading becomes 1e9; here it is
# replaced by the identity stats' unit scale ([c - 1, c + 1], std 1) around its centre c.
DEGENERATE_WRENCH_SPREAD = 1e-4
_SPREAD_PAIRS = (("min", "max"), ("q01", "q99"), ("q10", "q90"))


def guard_degenerate_wrench_stats(stats: Mapping[str, Any] | None, key: str = OBS_WRENCH) -> Any:
    """A copy of ``stats`` whose ``key`` stats have no degenerate spread (per dimension); see above.

    Only the normaliser's copy is guarded: the dataset's own stats stay what the data says.
    """
    if not stats or key not in stats:
        return stats
    guarded = dict(stats[key])

    def arr(name: str) -> np.ndarray:
        value = guarded[name]
        value = value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else value
        return np.asarray(value, dtype=np.float64)

    def put(name: str, value: np.ndarray) -> None:
        old = guarded[name]
        if isinstance(old, torch.Tensor):
            guarded[name] = torch.as_tensor(value, dtype=old.dtype, device=old.device)
        else:
            guarded[name] = value.astype(np.asarray(old).dtype)

    for lo, hi in _SPREAD_PAIRS:
        if lo in guarded and hi in guarded:
            low, high = arr(lo), arr(hi)
            narrow = ~(high - low >= DEGENERATE_WRENCH_SPREAD)
            if narrow.any():
                centre = (low + high) / 2
                put(lo, np.where(narrow, centre - 1.0, low))
                put(hi, np.where(narrow, centre + 1.0, high))
    if "std" in guarded:
        std = arr("std")
        narrow = ~(2 * std >= DEGENERATE_WRENCH_SPREAD)
        if narrow.any():
            put("std", np.where(narrow, 1.0, std))
    return {**stats, key: guarded}


@ProcessorStepRegistry.register(name="lift_force_input")
@dataclass
class LIFTForceInputStep(ProcessorStep):
    """Batch an unbatched wrench (as LeRobot batches the state), then reject a missing, mis-shaped or
    non-finite one before normalisation can hide it or crash on it."""

    force_key: str = OBS_WRENCH
    has_force_key: str = HAS_FORCE
    force_dim: int = WRENCH_DIM
    chunk_size: int = 10
    force_mode: str = "reactive"

    @property
    def refreshes_within_chunk(self) -> bool:  # read by force_inputs, as on LIFTConfig
        return self.force_mode in REFRESHING_MODES

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        if self.force_mode == "none":
            return transition
        observation = transition.get(TransitionKey.OBSERVATION) or {}
        complementary = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        wrench = observation.get(self.force_key)
        if isinstance(wrench, torch.Tensor) and wrench.dim() == 1:
            transition = transition.copy()
            observation = {**observation, self.force_key: wrench.unsqueeze(0)}
            transition[TransitionKey.OBSERVATION] = observation
        view = dict(observation)
        if self.has_force_key in complementary:
            view[self.has_force_key] = complementary[self.has_force_key]
        # Raw inputs may be a (B, 6) control-step frame or a (B, T, 6) chunk; the policy checks the rest.
        force_inputs(view, self, training=False)
        return transition

    def get_config(self) -> dict[str, Any]:
        return {
            "force_key": self.force_key,
            "has_force_key": self.has_force_key,
            "force_dim": self.force_dim,
            "chunk_size": self.chunk_size,
            "force_mode": self.force_mode,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@ProcessorStepRegistry.register(name="lift_tokenizer_processor")
@dataclass
class LIFTTokenizerProcessorStep(TokenizerProcessorStep):
    """LeRobot's tokenizer step, loading ``lift-tiny`` offline and failing with instructions otherwise."""

    def __post_init__(self):
        if self.tokenizer is not None:
            self.input_tokenizer = self.tokenizer
        elif self.tokenizer_name is not None:
            self.input_tokenizer = load_tokenizer(self.tokenizer_name)
        else:
            super().__post_init__()


@dataclass(frozen=True)
class LIFTBatchToTransition:
    """LeRobot's ``batch_to_transition`` that also carries LIFT's per-sample keys (the force mask, the D_v / D_f
    source, the intervention flag) as complementary data, so they reach ``policy.forward``.

    LeRobot keeps only ``observation.*``, ``action``, ``*_is_pad`` and a fixed tuple of metadata keys; LIFT's
    own pipelines convert with this instead, so no LeRobot name changes (upstream: a per-pipeline list of
    complementary keys would do)."""

    keys: tuple[str, ...]

    def __call__(self, batch: dict[str, Any]) -> EnvTransition:
        transition = batch_to_transition(batch)
        extra = {k: batch[k] for k in self.keys if k in batch}
        if extra:
            transition[TransitionKey.COMPLEMENTARY_DATA] = {
                **(transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}),
                **extra,
            }
        return transition


def lift_to_transition(config: LIFTConfig) -> LIFTBatchToTransition:
    """The preprocessor's converter for ``config``: LIFT's batch keys, with its (maybe renamed) has_force key."""
    keys = dict.fromkeys((*LIFT_BATCH_KEYS, config.has_force_key))
    return LIFTBatchToTransition(tuple(keys))


def _force_input_step(config: LIFTConfig) -> LIFTForceInputStep:
    return LIFTForceInputStep(
        force_key=config.force_key,
        has_force_key=config.has_force_key,
        force_dim=config.force_dim,
        chunk_size=config.chunk_size,
        force_mode=config.force_mode,
    )


def _tokenizer_step(config: LIFTConfig) -> LIFTTokenizerProcessorStep:
    return LIFTTokenizerProcessorStep(
        tokenizer_name=config.text_tokenizer_name,
        max_length=config.tokenizer_max_length,
        padding_side="right",
        padding="max_length",
    )


def make_lift_pre_post_processors(
    config: LIFTConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    relative_step = RelativeActionsProcessorStep(
        enabled=config.use_relative_actions,
        exclude_joints=getattr(config, "relative_exclude_joints", []),
        action_names=getattr(config, "action_feature_names", None),
    )
    dataset_stats = guard_degenerate_wrench_stats(dataset_stats, config.force_key)
    steps = make_default_policy_processor_steps(config, dataset_stats)
    input_steps: list[ProcessorStep] = [
        steps.rename_observations,
        steps.add_batch_dim,
        relative_step,
        _force_input_step(config),
        # The normaliser must run before the state is discretised into the prompt.
        steps.normalize,
        Pi05PrepareStateTokenizerProcessorStep(max_state_dim=config.max_state_dim),
        _tokenizer_step(config),
        steps.to_device,
    ]
    output_steps: list[ProcessorStep] = [
        steps.unnormalize,
        AbsoluteActionsProcessorStep(enabled=config.use_relative_actions, relative_step=relative_step),
        steps.to_cpu,
    ]
    pre, post = make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)
    pre.to_transition = lift_to_transition(config)
    return pre, post


def _saved_policy_type(path: str | Path, revision: str | None) -> str | None:
    """The policy type of a checkpoint; None for a directory of processors without a policy config."""
    if Path(path).is_dir() and not (Path(path) / CONFIG_NAME).is_file():
        return None
    with compat_pi05.variant_sizes():  # a pi0.5 checkpoint may be of an extra size
        return PreTrainedConfig.from_pretrained(path, revision=revision).type


def make_lift_pre_post_processors_from_pretrained(
    config: LIFTConfig,
    pretrained_path: str | Path,
    *,
    revision: str | None = None,
    preprocessor_overrides: dict[str, Any] | None = None,
    postprocessor_overrides: dict[str, Any] | None = None,
    preprocessor_config_filename: str = f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json",
    postprocessor_config_filename: str = f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json",
    **_: Any,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The saved pipelines of ``pretrained_path``; a pi0.5 checkpoint's get LIFT's force and tokenizer steps.

    Called by LeRobot's ``make_pre_post_processors`` for a ``lift`` config (``dataset_stats`` are not
    used: the saved normaliser, or the caller's ``normalizer_processor`` override, holds the stats).
    """
    preprocessor_overrides = dict(preprocessor_overrides or {})
    postprocessor_overrides = dict(postprocessor_overrides or {})
    # lerobot-train passes the dataset's stats here when fine-tuning from a checkpoint.
    for overrides, name in (
        (preprocessor_overrides, "normalizer_processor"),
        (postprocessor_overrides, "unnormalizer_processor"),
    ):
        if "stats" in (overrides.get(name) or {}):
            overrides[name] = {
                **overrides[name],
                "stats": guard_degenerate_wrench_stats(overrides[name]["stats"], config.force_key),
            }
    grafting = _saved_policy_type(pretrained_path, revision) == "pi05"
    if grafting:
        # pi0.5's tokenizer step is replaced below: never load its (possibly gated) tokenizer.
        tokenizer_step = _tokenizer_step(config)
        preprocessor_overrides.setdefault("tokenizer_processor", {})["tokenizer"] = (
            tokenizer_step.input_tokenizer
        )
    # Each config is checked as LeRobot parses it, before it imports or instantiates anything it names.
    with checked_loading():
        pre, post = load_pretrained_policy_processors(
            pretrained_path,
            revision=revision,
            preprocessor_overrides=preprocessor_overrides,
            postprocessor_overrides=postprocessor_overrides,
            preprocessor_config_filename=preprocessor_config_filename,
            postprocessor_config_filename=postprocessor_config_filename,
            trust_remote_code=config.trust_remote_code,
        )
    pre.to_transition = lift_to_transition(config)
    if not grafting:
        return pre, post
    steps: list[ProcessorStep] = []
    for step in pre.steps:
        if isinstance(step, NormalizerProcessorStep):
            steps.append(_force_input_step(config))
        steps.append(tokenizer_step if type(step) is TokenizerProcessorStep else step)
    if not any(isinstance(s, LIFTForceInputStep) for s in steps):
        raise ValueError(
            f"The pi05 preprocessor of '{pretrained_path}' has no normalizer step to insert LIFT's before"
        )
    lift_pre = PolicyProcessorPipeline(
        steps=steps, name=pre.name, to_transition=lift_to_transition(config), to_output=pre.to_output
    )
    return lift_pre, post
