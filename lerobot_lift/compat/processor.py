"""Carry LIFT's per-sample batch keys through LeRobot's processor pipelines.

``lerobot.processor.converters.batch_to_transition`` keeps only ``observation.*``, ``action``,
``*_is_pad`` and the metadata keys in ``converters._COMPLEMENTARY_KEYS``; anything else is dropped
before the policy sees it. LIFT's per-sample keys (``lerobot_lift.keys.LIFT_BATCH_KEYS``: the force mask,
the D_v / D_f source, the intervention flag) must reach ``policy.forward``, so they are added to that tuple.
"""

from __future__ import annotations

from collections.abc import Sequence

from lerobot.processor import converters


def register_complementary_keys(*keys: str) -> None:
    """Carry ``keys`` from the batch through the transition as complementary data. Idempotent."""
    missing = tuple(k for k in keys if k not in converters._COMPLEMENTARY_KEYS)
    if missing:
        converters._COMPLEMENTARY_KEYS = (*converters._COMPLEMENTARY_KEYS, *missing)


def install(batch_keys: Sequence[str] = ()) -> None:
    register_complementary_keys(*batch_keys)
