"""LeRobot's processor pipelines: LIFT's batch keys carried through, saved configs checked as parsed.

``lerobot.processor.converters.batch_to_transition`` keeps only ``observation.*``, ``action``,
``*_is_pad`` and the metadata keys in ``converters._COMPLEMENTARY_KEYS``; anything else is dropped
before the policy sees it. LIFT's per-sample keys (``lerobot_lift.keys.LIFT_BATCH_KEYS``: the force mask,
the D_v / D_f source, the intervention flag) must reach ``policy.forward``, so they are added to that tuple.

``DataProcessorPipeline._load_config`` parses a saved pipeline's JSON, from which LeRobot then imports and
builds steps. It is wrapped so that :func:`checked_configs` can check the very dict LeRobot parsed: a
check of the file before the load would read it a second time, and a synced channel or a moving hub
revision could change it in between. Outside :func:`checked_configs` the wrapper changes nothing.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Any

from lerobot.processor import converters
from lerobot.processor.pipeline import DataProcessorPipeline

# check(config, where): raises to refuse the config LeRobot parsed from ``where``.
ConfigCheck = Callable[[dict[str, Any], str], None]
_CHECKS: ContextVar[tuple[ConfigCheck, ...]] = ContextVar("lift_processor_config_checks", default=())
_LEROBOT_LOAD_CONFIG = DataProcessorPipeline.__dict__["_load_config"]  # a classmethod


def _load_config(cls, model_id: str, config_filename: str, hub_download_kwargs: dict[str, Any]):
    config, base_path = _LEROBOT_LOAD_CONFIG.__func__(cls, model_id, config_filename, hub_download_kwargs)
    checks = _CHECKS.get()
    if checks:
        where = str(model_id if Path(model_id).is_file() else Path(str(model_id)) / config_filename)
        for check in checks:
            check(config, where)
    return config, base_path


@contextmanager
def checked_configs(check: ConfigCheck) -> Iterator[None]:
    """While active (in this thread or task), every processor config LeRobot parses must pass ``check``
    before any step of it is imported or built."""
    installed = DataProcessorPipeline.__dict__.get("_load_config")
    if getattr(installed, "__func__", None) is not _load_config:  # replaced since: it would check nothing
        raise RuntimeError(
            "DataProcessorPipeline._load_config is not lerobot_lift's checking wrapper (was it replaced "
            "after `import lerobot_lift`?); refusing to load a processor config unchecked"
        )
    token = _CHECKS.set((*_CHECKS.get(), check))
    try:
        yield
    finally:
        _CHECKS.reset(token)


def register_complementary_keys(*keys: str) -> None:
    """Carry ``keys`` from the batch through the transition as complementary data. Idempotent."""
    missing = tuple(k for k in keys if k not in converters._COMPLEMENTARY_KEYS)
    if missing:
        converters._COMPLEMENTARY_KEYS = (*converters._COMPLEMENTARY_KEYS, *missing)


def install(batch_keys: Sequence[str] = ()) -> None:
    register_complementary_keys(*batch_keys)
    DataProcessorPipeline._load_config = classmethod(_load_config)
