"""The wrench's normalisation statistics are those of its force frames: one convention for data and policy.

A dataset's ``observation.wrench`` is real only where ``has_force`` = 1; elsewhere it holds the zero
placeholder. Its statistics (per episode, and the dataset's ``meta/stats.json``) are computed over force frames
only, else the placeholders of vision-only frames would drag its mean to zero and shrink its std. With no force
frame at all the wrench gets identity statistics (mean 0, std 1, range [-1, 1]), so the placeholder
normalises to zero under every LeRobot normalisation mode. The data layer writes by this convention
(``lerobot_lift.data.stats``), and the policy checks a dataset against it before training on it
(:func:`wrench_stats_differences`): a tool that aggregates the placeholders in (``lerobot-edit-dataset merge``)
breaks it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
from lerobot.datasets.compute_stats import (
    DEFAULT_QUANTILES,
    aggregate_feature_stats,
    aggregate_stats,
    get_feature_stats,
)

from lerobot_lift.keys import HAS_FORCE, OBS_WRENCH, WRENCH_DIM

Stats = dict[str, dict[str, np.ndarray]]

# How far a dataset's wrench mean / std may be from its force frames' before it counts as other statistics.
STATS_RTOL, STATS_ATOL = 1e-3, 1e-4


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


def force_frame_moments(root: str | Path, key: str = OBS_WRENCH) -> tuple[np.ndarray, np.ndarray, int] | None:
    """Mean, std and count of ``key`` over the force frames of the dataset at ``root``, pooled from its
    episodes' own statistics (``meta/episodes``' ``stats/`` columns, which LeRobot's loader leaves out);
    None without a local episodes table carrying them."""
    wanted = [f"stats/{key}/mean", f"stats/{key}/std", f"stats/{HAS_FORCE}/mean", f"stats/{HAS_FORCE}/count"]
    files = sorted((Path(root) / "meta" / "episodes").glob("*/*.parquet")) if root is not None else []
    rows: list[dict] = []
    for path in files:
        if not set(wanted) <= set(pq.read_schema(path).names):
            return None
        rows.extend(pq.read_table(path, columns=wanted).to_pylist())
    means, variances, counts = [], [], []
    for row in rows:
        n = round(float(np.ravel(row[wanted[2]])[0]) * int(np.ravel(row[wanted[3]])[0]))
        if n > 0:  # an episode without force measured nothing; its wrench stats are the identity's
            means.append(np.asarray(row[wanted[0]], np.float64))
            variances.append(np.asarray(row[wanted[1]], np.float64) ** 2)
            counts.append(n)
    if not rows:
        return None
    if not counts:
        identity = identity_stats()
        return identity["mean"], identity["std"], 0
    # Pooled moments: the mean of the episodes' means, and their variances plus the spread of their means.
    w = np.asarray(counts, np.float64)[:, None] / sum(counts)
    mean = (w * np.stack(means)).sum(0)
    var = (w * (np.stack(variances) + (np.stack(means) - mean) ** 2)).sum(0)
    return mean, np.sqrt(var), sum(counts)


def placeholder_episodes(root: str | Path | None, key: str = OBS_WRENCH) -> list[int]:
    """Episodes whose ``key`` holds only the vision-only placeholder, read from their own statistics: the
    identity statistics the converter writes, or an all-zero wrench (statistics recomputed from the data). No
    real sensor reads exactly zero, or exactly the identity's range, on all six axes for a whole episode."""
    cols = ["episode_index", *(f"stats/{key}/{s}" for s in ("min", "max", "mean", "std"))]
    identity = identity_stats()
    found = []
    for path in sorted((Path(root) / "meta" / "episodes").glob("*/*.parquet")) if root is not None else []:
        if not set(cols) <= set(pq.read_schema(path).names):
            continue
        for row in pq.read_table(path, columns=cols).to_pylist():
            lo, hi, mean, std = (np.asarray(row[c], np.float64) for c in cols[1:])
            zeros = not lo.any() and not hi.any()
            as_identity = all(
                np.array_equal(v, identity[s])
                for v, s in ((lo, "min"), (hi, "max"), (mean, "mean"), (std, "std"))
            )
            if zeros or as_identity:
                found.append(int(row["episode_index"]))
    return found


def wrench_stats_differences(
    stats: Mapping[str, Any] | None, root: str | Path | None, key: str = OBS_WRENCH
) -> list[str]:
    """How a dataset's wrench statistics (``meta/stats.json``) differ from its force frames' (pooled from its
    episodes' own); empty when they agree, or when there is nothing to compare."""
    have = (stats or {}).get(key)
    want = force_frame_moments(root, key)
    if have is None or want is None:
        return []
    problems = []
    for name, expected in zip(("mean", "std"), want[:2], strict=True):
        got = np.asarray(have[name], np.float64).reshape(-1)
        expected = expected.reshape(-1)
        if got.shape != expected.shape or not np.allclose(got, expected, rtol=STATS_RTOL, atol=STATS_ATOL):
            problems.append(
                f"{name} {np.round(got, 3).tolist()} where its {want[2]} force frames' is "
                f"{np.round(expected, 3).tolist()}"
            )
    return problems
