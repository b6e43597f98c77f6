"""Normalisation statistics that know the wrench is only real where ``has_force`` = 1.

Everything but the wrench uses LeRobot's own ``compute_episode_stats`` / ``aggregate_stats``. The wrench
statistics are computed over force frames only: the zero placeholders of vision-only frames would
otherwise drag its mean to zero and shrink its std. With no force frame at all, the wrench gets identity
statistics (mean 0, std 1, range [-1, 1]) so that the zero placeholder normalises to zero under every
LeRobot normalisation mode.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np
from lerobot.datasets.compute_stats import (
    DEFAULT_QUANTILES,
    aggregate_feature_stats,
    aggregate_stats,
    compute_episode_stats,
    get_feature_stats,
)

from lerobot_lift.keys import HAS_FORCE, OBS_WRENCH, WRENCH_DIM

Stats = dict[str, dict[str, np.ndarray]]


def identity_stats(dim: int = WRENCH_DIM, count: int = 1) -> dict[str, np.ndarray]:
    # A positive count keeps LeRobot's count-weighted aggregation (e.g. merging two vision datasets)
    # finite: aggregating identity stats gives identity stats.
    stats = {
        "min": -np.ones(dim),
        "max": np.ones(dim),
        "mean": np.zeros(dim),
        "std": np.ones(dim),
        "count": np.array([count]),
    }
    for q in DEFAULT_QUANTILES:
        # Symmetric around zero so QUANTILES / QUANTILE10 normalisation also maps 0 to 0.
        stats[f"q{int(q * 100):02d}"] = np.full(dim, -1.0 if q < 0.5 else (0.0 if q == 0.5 else 1.0))
    return stats


def masked_wrench_stats(wrench: np.ndarray, has_force: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of ``wrench`` (N, 6) over the frames where ``has_force`` (N,) is 1."""
    wrench = np.asarray(wrench, dtype=np.float64).reshape(-1, WRENCH_DIM)
    mask = np.asarray(has_force).reshape(-1) == 1.0
    if not mask.any():
        return identity_stats(WRENCH_DIM, count=max(len(mask), 1))
    return get_feature_stats(wrench[mask], axis=0, keepdims=False)


def num_force_frames(episode_stats: Mapping[str, Mapping[str, np.ndarray]]) -> int:
    """Force frames of one episode, read back from its ``has_force`` mean and count."""
    hf = episode_stats.get(HAS_FORCE)
    if hf is None:
        return 0
    return round(float(np.asarray(hf["mean"]).reshape(-1)[0]) * int(np.asarray(hf["count"]).reshape(-1)[0]))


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


def aggregate_episode_stats(stats_list: Iterable[Stats]) -> Stats:
    """Dataset stats from per-episode stats; the wrench only from episodes that measured force."""
    stats_list = list(stats_list)
    if not stats_list:
        return {}
    stats = aggregate_stats(stats_list)
    if OBS_WRENCH in stats:
        with_force = [s[OBS_WRENCH] for s in stats_list if OBS_WRENCH in s and num_force_frames(s) > 0]
        if with_force:
            stats[OBS_WRENCH] = aggregate_feature_stats(with_force)
        else:
            stats[OBS_WRENCH] = identity_stats(WRENCH_DIM, count=int(stats[OBS_WRENCH]["count"][0]))
    return stats
