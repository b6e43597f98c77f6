"""Per-key frame offsets for LeRobot datasets.

LeRobot applies one ``observation_delta_indices`` to every ``observation.*`` key, so asking for the
wrench of frames t..t+H-1 would also decode H images per sample. A config may expose
``per_key_delta_indices: dict[str, list[int]]``; :func:`resolve_delta_timestamps` adds those keys on top
of LeRobot's own resolution. :func:`install` points ``lerobot.datasets.factory`` (which
``lerobot-train``'s ``make_dataset`` calls) at it. Configs without the attribute resolve exactly as before.

Padding is LeRobot's: offsets past an episode's end repeat its last frame and set ``<key>_is_pad``.
"""

from __future__ import annotations

from typing import Any

from lerobot.datasets import factory as _dataset_factory

_original_resolve = getattr(
    _dataset_factory.resolve_delta_timestamps,
    "__wrapped_original__",
    _dataset_factory.resolve_delta_timestamps,
)


def resolve_delta_timestamps(cfg: Any, ds_meta: Any) -> dict[str, list[float]] | None:
    delta_timestamps = _original_resolve(cfg, ds_meta) or {}
    for key, indices in (getattr(cfg, "per_key_delta_indices", None) or {}).items():
        if key in ds_meta.features:
            delta_timestamps[key] = [i / ds_meta.fps for i in indices]
    return delta_timestamps or None


resolve_delta_timestamps.__wrapped_original__ = _original_resolve  # type: ignore[attr-defined]


def install() -> None:
    """Route ``lerobot.datasets.factory.resolve_delta_timestamps`` through the per-key version."""
    _dataset_factory.resolve_delta_timestamps = resolve_delta_timestamps
