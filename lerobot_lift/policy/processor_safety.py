"""Refuse a checkpoint's processor config that names anything but a registered processor step.

LeRobot builds a saved pipeline from its JSON: a step's ``registry_name`` is looked up in
``ProcessorStepRegistry``, a step's ``class`` is *imported* (any ``lerobot.*`` module, and any module at
all with ``trust_remote_code``). A checkpoint can come from a synced channel or the hub, so before LeRobot
reads one, every step is checked against an allow-list: the names in ``ProcessorStepRegistry`` (LeRobot's
steps and the project's own, registered when their modules are imported) and those classes' own import
paths. Anything else is refused by name, before any module is imported or any step instantiated.

The check runs on the dict LeRobot itself parsed (:func:`checked_loading`), so a file changed between a
check and the load cannot slip through; :func:`check_processor_configs` checks the files ahead of a load
(``LIFTPolicy.from_pretrained``, whose processors are loaded next), for an early refusal.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

from lerobot.processor import ProcessorStepRegistry
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

from lerobot_lift.compat.processor import checked_configs

PROCESSOR_CONFIG_FILES = (
    f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json",
    f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json",
)


class UnsafeProcessorConfigError(ValueError):
    """A saved processor config names a step outside the allow-list."""


def allowed_steps() -> tuple[set[str], set[str]]:
    """(registry names, class import paths) a saved processor config may name."""
    registry = dict(ProcessorStepRegistry._registry)
    paths = {f"{cls.__module__}.{cls.__qualname__}" for cls in registry.values()}
    return set(registry), paths


def refused_steps(config: Any) -> list[str]:
    """What in a parsed processor config is not an allowed step, one entry per step, by index and name."""
    if not isinstance(config, dict) or not isinstance(config.get("steps"), list):
        return ["the config has no 'steps' list"]
    names, paths = allowed_steps()
    refused = []
    for i, step in enumerate(config["steps"]):
        if not isinstance(step, dict):
            refused.append(f"step {i}: not an object ({type(step).__name__})")
        elif "registry_name" in step:  # LeRobot looks this up first and ignores "class"
            if step["registry_name"] not in names:
                refused.append(f"step {i}: registry_name {step['registry_name']!r} is not registered")
        elif step.get("class") not in paths:
            refused.append(f"step {i}: class {step.get('class')!r} is not a registered processor step")
    return refused


def check_config(config: Any, where: str) -> None:
    """Raise :class:`UnsafeProcessorConfigError` if the parsed processor ``config`` (read from ``where``)
    names a step outside the allow-list."""
    refused = refused_steps(config)
    if refused:
        raise UnsafeProcessorConfigError(
            f"{where} names processor steps outside the allow-list (steps registered in LeRobot's "
            f"ProcessorStepRegistry, LeRobot's and LIFT's): {'; '.join(refused)}. Nothing of it was "
            "imported. Register a custom step with @ProcessorStepRegistry.register in an installed plugin."
        )


def checked_loading() -> AbstractContextManager[None]:
    """Within it, LeRobot builds a saved pipeline only from a config that passed :func:`check_config`."""
    return checked_configs(check_config)


def check_processor_configs(
    pretrained_path: str | Path,
    filenames: Iterable[str] = PROCESSOR_CONFIG_FILES,
    revision: str | None = None,
) -> None:
    """Raise :class:`UnsafeProcessorConfigError` if a processor config of ``pretrained_path`` (a local
    directory or a hub repo id) names a step outside the allow-list. A file missing from a local directory
    is left to LeRobot's own error; one that cannot be fetched from the hub to be checked is refused."""
    for filename in filenames:
        file = _config_file(pretrained_path, filename, revision)
        if file is None:
            continue
        try:
            config = json.loads(file.read_text())
        except (OSError, ValueError) as e:
            raise UnsafeProcessorConfigError(f"{file} is not a readable processor config: {e}") from e
        check_config(config, str(file))


def _config_file(pretrained_path: str | Path, filename: str, revision: str | None) -> Path | None:
    local = Path(pretrained_path)
    if local.is_dir():
        file = local / filename
        return file if file.is_file() else None
    from huggingface_hub import hf_hub_download

    try:  # the file LeRobot downloads next (from the cache when it is there)
        return Path(hf_hub_download(repo_id=str(pretrained_path), filename=filename, revision=revision))
    except Exception as e:  # unchecked means unloaded: fail closed
        raise UnsafeProcessorConfigError(
            f"Cannot check {filename} of {pretrained_path!s} (no such local directory, and the hub gave: {e})"
        ) from e


__all__ = [
    "PROCESSOR_CONFIG_FILES",
    "UnsafeProcessorConfigError",
    "check_config",
    "check_processor_configs",
    "checked_loading",
    "refused_steps",
]
