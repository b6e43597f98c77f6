"""Switch a running policy to a newer checkpoint in place: its weights and its normaliser statistics.

A control loop that holds the policy and its pipelines (LeRobot's rollout engine does) cannot be handed new
objects mid-run, so a checkpoint is copied *into* them:

- the weights, by the rule of ``from_pretrained`` (``grafting.load_weights``: every name and shape checked
  before anything is written), or for a PEFT policy the adapter, checked the same way;
- the state of every stateful processor step (the normaliser and unnormaliser statistics).

Everything else must be as in the running checkpoint: the config (except the fields that name or publish a
checkpoint, :data:`IGNORED_CONFIG_FIELDS`) and the kinds of stateful processor steps. Anything else raises
:class:`CheckpointMismatchError` naming what differs, before anything is changed. A learner's checkpoints, and a
learner's first checkpoint against the stage-one checkpoint it started from, differ only in what is copied.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import draccus
from lerobot.configs import PreTrainedConfig
from lerobot.policies.factory import make_pre_post_processors
from lerobot.processor import PolicyProcessorPipeline, ProcessorStep
from safetensors.torch import load_file

from lerobot_lift.online.bundle import nonfinite_tensors
from lerobot_lift.policy.configuration_lift import TRAINING_ONLY_FIELDS
from lerobot_lift.policy.grafting import CheckpointKeyError, load_weights, resolve_weights_file

ADAPTER_WEIGHTS = "adapter_model.safetensors"
# Where a checkpoint came from or goes to, what the runtime sets itself and how it was trained: not how
# the policy computes (a learner may train at another rate than the stage one it starts from).
IGNORED_CONFIG_FIELDS = frozenset(
    {
        "pretrained_path",
        "push_to_hub",
        "repo_id",
        "private",
        "tags",
        "license",
        "device",
        "action_feature_names",
    }
    | TRAINING_ONLY_FIELDS
)


class CheckpointMismatchError(ValueError):
    """A checkpoint that cannot replace the running one in place; the message says what differs."""


def config_differences(running: PreTrainedConfig, new: PreTrainedConfig) -> list[str]:
    """``field: running -> new`` for every config field that differs, but :data:`IGNORED_CONFIG_FIELDS`."""
    if running.type != new.type:
        return [f"type: {running.type!r} -> {new.type!r}"]
    a, b = draccus.encode(running), draccus.encode(new)
    keys = sorted((set(a) | set(b)) - IGNORED_CONFIG_FIELDS)
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in keys if a.get(k) != b.get(k)]


def _stateful(pipeline: PolicyProcessorPipeline) -> list[ProcessorStep]:
    return [step for step in pipeline.steps if step.state_dict()]


def _processor_states(running: PolicyProcessorPipeline, new: PolicyProcessorPipeline, what: str) -> list:
    """(running step, new state) pairs, after checking that the steps and their tensors correspond."""
    mine, theirs = _stateful(running), _stateful(new)
    kinds = [type(s).__name__ for s in mine], [type(s).__name__ for s in theirs]
    if kinds[0] != kinds[1]:
        raise CheckpointMismatchError(
            f"the {what}'s stateful steps differ: running {kinds[0]}, checkpoint {kinds[1]}"
        )
    pairs = []
    for step, other in zip(mine, theirs, strict=True):
        have, get = step.state_dict(), other.state_dict()
        shapes = {k: tuple(v.shape) for k, v in have.items()}, {k: tuple(v.shape) for k, v in get.items()}
        if shapes[0] != shapes[1]:
            raise CheckpointMismatchError(
                f"the {what}'s {type(step).__name__} state differs: running {shapes[0]}, checkpoint {shapes[1]}"
            )
        pairs.append((step, get))
    return pairs


def _is_peft(policy: Any) -> bool:
    from peft import PeftModel

    return isinstance(policy, PeftModel)


def _load_adapter(policy: Any, checkpoint: Path) -> None:
    from peft import get_peft_model_state_dict, set_peft_model_state_dict

    file = checkpoint / ADAPTER_WEIGHTS
    if not file.is_file():
        raise CheckpointMismatchError(
            f"the running policy is a PEFT adapter but {checkpoint} has no {ADAPTER_WEIGHTS}"
        )
    weights = load_file(str(file))
    own = {k: tuple(v.shape) for k, v in get_peft_model_state_dict(policy).items()}
    got = {k: tuple(v.shape) for k, v in weights.items()}
    if own != got:
        wrong = sorted(set(own) ^ set(got)) + sorted(k for k in set(own) & set(got) if own[k] != got[k])
        raise CheckpointKeyError(f"Adapter {file} does not match the running adapter: {wrong[:20]}")
    set_peft_model_state_dict(policy, weights)


def swap_in_place(
    policy: Any,
    preprocessor: PolicyProcessorPipeline,
    postprocessor: PolicyProcessorPipeline,
    running_config: PreTrainedConfig,
    checkpoint: str | Path,
) -> PreTrainedConfig:
    """Copy ``checkpoint`` (a ``pretrained_model`` directory) into the running policy and pipelines.

    ``running_config`` is the running checkpoint's own saved config. Returns the new checkpoint's, the one
    to compare the next swap against. Raises :class:`CheckpointMismatchError` or
    :class:`~lerobot_lift.policy.grafting.CheckpointKeyError` before changing anything.
    """
    checkpoint = Path(checkpoint)
    bad = nonfinite_tensors(checkpoint)
    if bad:
        raise CheckpointMismatchError(f"{checkpoint} has NaN/Inf in {len(bad)} tensor(s): {bad[:5]}")
    new_config = PreTrainedConfig.from_pretrained(checkpoint)
    differences = config_differences(running_config, new_config)
    if differences:
        raise CheckpointMismatchError(
            f"{checkpoint} differs from the running checkpoint in {differences}; restart on it instead"
        )
    # Loaded on the CPU: only their state is used, and load_state_dict puts it where the running steps are.
    pre, post = make_pre_post_processors(
        new_config,
        pretrained_path=str(checkpoint),
        preprocessor_overrides={"device_processor": {"device": "cpu"}},
        postprocessor_overrides={"device_processor": {"device": "cpu"}},
    )
    states = _processor_states(preprocessor, pre, "preprocessor") + _processor_states(
        postprocessor, post, "postprocessor"
    )
    if _is_peft(policy):
        _load_adapter(policy, checkpoint)
    else:
        load_weights(policy, new_config, load_file(resolve_weights_file(checkpoint)))
    for step, state in states:
        step.load_state_dict(state)
    policy.reset()
    return new_config
