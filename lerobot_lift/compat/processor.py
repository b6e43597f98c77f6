"""LeRobot's processor pipelines: a saved pipeline's config checked as LeRobot parses it, while LIFT loads one.

``DataProcessorPipeline._load_config`` parses a saved pipeline's JSON, from which LeRobot then imports and
builds steps. Inside :func:`checked_configs` (LIFT loading its processors) it is wrapped so that the check sees
the very dict LeRobot parsed: a check of the file before the load would read it a second time, and a synced
channel or a moving hub revision could change it in between. Outside it, LeRobot's own method is in place.
Upstream, a ``config_check`` argument to ``DataProcessorPipeline.from_pretrained`` would replace it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Any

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


_LOCK = threading.RLock()
_installed = 0


@contextmanager
def checked_configs(check: ConfigCheck) -> Iterator[None]:
    """While active (in this thread or task), every processor config LeRobot parses must pass ``check``
    before any step of it is imported or built. LeRobot's ``_load_config`` is wrapped for as long as any such
    block is active (re-entrant, any thread), and restored after."""
    global _installed
    token = _CHECKS.set((*_CHECKS.get(), check))
    with _LOCK:
        if _installed == 0:
            DataProcessorPipeline._load_config = classmethod(_load_config)
        _installed += 1
    try:
        yield
    finally:
        _CHECKS.reset(token)
        with _LOCK:
            _installed -= 1
            if _installed == 0:
                DataProcessorPipeline._load_config = _LEROBOT_LOAD_CONFIG
