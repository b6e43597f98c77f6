"""Normalisation statistics that know the wrench is only real where ``has_force`` = 1.

Everything but the wrench uses LeRobot's own ``compute_episode_stats`` / ``aggregate_stats``. The wrench
statistics are computed over force frames only: the zero placeholders of vision-only frames would
otherwise drag its mean to zero and shrink its std. With no force frame at all, the wrench gets identity
statistics (mean 0, std 1, range [-1, 1]) so that the zero placeholder normalises to zero under every
LeRobot normalisation mode.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from lerobot.datasets.compute_stats import compute_episode_stats

from lerobot_lift.force_stats import (
    Stats,
    aggregate_episode_stats,
    identity_stats,
    masked_wrench_stats,
    num_force_frames,
)
from lerobot_lift.keys import HAS_FORCE, OBS_WRENCH

__all__ = [
    "Stats",
    "aggregate_episode_stats",
    "episode_stats",
    "identity_stats",
    "masked_wrench_stats",
    "num_force_frames",
]


def episode_stats(buffer: Mapping[str, np.ndarray | list], features: Mapping[str, dict]) -> Stats:
    """LeRobot's per-episode stats, with the wrench computed over force frames when there are any.

    An episode without force frames keeps LeRobot's all-frame wrench stats (all zeros), so its stats
    stay well formed for LeRobot's own tools; dataset-level aggregation then leaves it out.
    """
    stats = compute_episode_stats(dict(buffer), dict(features))
    # LeRobot keeps an integer column's min/max integer for a one-frame episode and float otherwise;
    # one type for every episode keeps the episodes-metadata files mergeable.
    stats = {
        key: {name: v if name == "count" else np.asarray(v, np.float64) for name, v in feature.items()}
        for key, feature in stats.items()
    }
    if OBS_WRENCH in stats and HAS_FORCE in buffer:
        has_force = np.asarray(buffer[HAS_FORCE]).reshape(-1)
        if (has_force == 1.0).any():
            stats[OBS_WRENCH] = masked_wrench_stats(np.asarray(buffer[OBS_WRENCH]), has_force)
    return stats
