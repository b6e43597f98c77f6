"""Carry LIFT's per-sample batch keys through LeRobot's processor pipelines.

``lerobot.processor.converters.batch_to_transition`` keeps only ``observation.*``, ``action``,
``*_is_pad`` and the metadata keys in ``converters._COMPLEMENTARY_KEYS``; anything else is dropped
before the policy sees it. ``has_force`` (the force mask), ``source`` (D_v / D_f) and ``intervention``
must reach ``policy.forward``, so they are added to that tuple.
"""

from __future__ import annotations

from lerobot.processor import converters

LIFT_BATCH_KEYS: tuple[str, ...] = ("has_force", "source", "intervention")


def register_complementary_keys(*keys: str) -> None:
    """Carry ``keys`` from the batch through the transition as complementary data. Idempotent."""
    missing = tuple(k for k in keys if k not in converters._COMPLEMENTARY_KEYS)
    if missing:
        converters._COMPLEMENTARY_KEYS = (*converters._COMPLEMENTARY_KEYS, *missing)


def install() -> None:
    register_complementary_keys(*LIFT_BATCH_KEYS)
