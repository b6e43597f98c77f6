"""Per-key frame offsets for LeRobot datasets.

LeRobot resolves one offset list for images, one for ``observation.state`` and one for every other
``observation.*`` key (``lerobot.datasets.factory.resolve_delta_timestamps``), so asking for the wrench
of frames t..t+H-1 would stack H frames of every other observation too. A config may expose
``per_key_delta_indices: dict[str, list[int]]`` (policy-side keys); :func:`resolve_delta_timestamps`
adds those on top of LeRobot's resolution, and :func:`install` points ``lerobot.datasets.factory`` (which
``lerobot-train``'s ``make_dataset`` / ``make_train_eval_datasets`` call) at it. Configs without the
attribute resolve exactly as LeRobot resolves them.

Padding is LeRobot's: offsets past an episode's end repeat its last frame and set ``<key>_is_pad``.
"""

from __future__ import annotations

from typing import Any

from lerobot.datasets import factory as _dataset_factory

LEROBOT_RESOLVE_DELTA_TIMESTAMPS = getattr(
    _dataset_factory.resolve_delta_timestamps,
    "__wrapped_original__",
    _dataset_factory.resolve_delta_timestamps,
)


def resolve_delta_timestamps(
    cfg: Any, ds_meta: Any, rename_map: dict[str, str] | None = None
) -> dict[str, list[float]] | None:
    """LeRobot's ``resolve_delta_timestamps`` plus ``cfg.per_key_delta_indices``."""
    delta_timestamps = LEROBOT_RESOLVE_DELTA_TIMESTAMPS(cfg, ds_meta, rename_map) or {}
    per_key = getattr(cfg, "per_key_delta_indices", None) or {}
    for key in ds_meta.features:
        indices = per_key.get((rename_map or {}).get(key, key))
        if indices is not None:
            delta_timestamps[key] = [i / ds_meta.fps for i in indices]
    return delta_timestamps or None


resolve_delta_timestamps.__wrapped_original__ = LEROBOT_RESOLVE_DELTA_TIMESTAMPS  # type: ignore[attr-defined]


def install() -> None:
    _dataset_factory.resolve_delta_timestamps = resolve_delta_timestamps
