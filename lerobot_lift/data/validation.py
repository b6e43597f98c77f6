"""Checks that a dataset follows the LIFT schema, run by training at start-up.

Every problem is reported with the key it concerns, so a broken dataset fails at start-up with a
message that says what to fix, not with a shape error deep inside the model.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pyarrow as pa

from lerobot_lift.data.schema import feature_problems
from lerobot_lift.keys import FORCE_KEYS, HAS_FORCE, INTERVENTION, OBS_WRENCH, WRENCH_DIM


class LIFTDatasetError(ValueError):
    """A dataset does not follow the LIFT schema; the message names the key(s)."""


def flag_problems(key: str, values: np.ndarray) -> list[str]:
    values = np.asarray(values).reshape(-1)
    bad = ~np.isin(values, (0.0, 1.0))
    if bad.any():
        return [f"key {key!r} must be 0 or 1, found {values[bad][0]!r} in {int(bad.sum())} frame(s)"]
    return []


def nonfinite_problems(frame: Mapping[str, Any], features: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Float features of one frame that hold NaN or Inf, by key.

    The force keys are left to :func:`wrench_problems` (a wrench means nothing without ``has_force``)
    and :func:`flag_problems`; NaN anywhere else ends up in the dataset stats and then in every
    normalised batch.
    """
    problems = []
    for key, value in frame.items():
        ft = features.get(key)
        if key in FORCE_KEYS or ft is None or not str(ft["dtype"]).startswith("float"):
            continue
        values = np.asarray(value, dtype=np.float64).reshape(-1)
        bad = ~np.isfinite(values)
        if bad.any():
            problems.append(
                f"key {key!r} is NaN or Inf ({values[bad][0]!r} at index {int(np.flatnonzero(bad)[0])})"
            )
    return problems


def stats_problems(stats: Mapping[str, Mapping[str, Any]] | None) -> list[str]:
    """Dataset stats that are NaN or Inf, by key and statistic (they would normalise every batch to NaN)."""
    problems = []
    for key, key_stats in (stats or {}).items():
        bad = []
        for name, value in key_stats.items():
            arr = np.asarray(value)
            if arr.dtype.kind in "fc" and not np.isfinite(arr).all():
                bad.append(name)
        if bad:
            problems.append(
                f"stats of key {key!r} are NaN or Inf ({', '.join(sorted(bad))}); a frame holds a "
                "non-finite value: fix the frames and recompute the stats"
            )
    return problems


def wrench_problems(
    wrench: np.ndarray,
    has_force: np.ndarray,
    locate: Any = None,
) -> list[str]:
    """Wrench/mask consistency of a block of frames (``wrench`` (N, 6), ``has_force`` (N,)).

    ``locate(i)`` turns a row number into a human-readable position for the message.
    """
    problems = []
    wrench = np.asarray(wrench).reshape(-1, WRENCH_DIM)
    force = np.asarray(has_force).reshape(-1) == 1.0
    where = (lambda i: f" (first at {locate(i)})") if locate is not None else (lambda i: "")

    nonfinite = force & ~np.isfinite(wrench).all(axis=1)
    if nonfinite.any():
        first = int(np.flatnonzero(nonfinite)[0])
        problems.append(
            f"key {OBS_WRENCH!r} is NaN or Inf in {int(nonfinite.sum())} frame(s) with "
            f"{HAS_FORCE!r} = 1{where(first)}"
        )
    not_placeholder = ~force & (wrench != 0).any(axis=1)
    if not_placeholder.any():
        first = int(np.flatnonzero(not_placeholder)[0])
        problems.append(
            f"key {OBS_WRENCH!r} is not the zero placeholder in {int(not_placeholder.sum())} frame(s) with "
            f"{HAS_FORCE!r} = 0{where(first)}"
        )
    return problems


def _columns(hf_dataset, keys: list[str]) -> pa.Table:
    # with_format("arrow") applies any row selection, so this reads exactly the dataset's frames.
    return hf_dataset.with_format("arrow", columns=keys)[:]


def data_problems(hf_dataset) -> list[str]:
    """Per-frame checks of the force columns of a loaded HF dataset."""
    if hf_dataset is None or len(hf_dataset) == 0:
        return []
    names = set(hf_dataset.column_names)
    if not {OBS_WRENCH, HAS_FORCE}.issubset(names):
        return []
    table = _columns(hf_dataset, [k for k in (OBS_WRENCH, HAS_FORCE, INTERVENTION) if k in names])
    wrench = table.column(OBS_WRENCH).combine_chunks().flatten().to_numpy(zero_copy_only=False)
    if wrench.size != len(table) * WRENCH_DIM:
        return [
            f"key {OBS_WRENCH!r} has {wrench.size // max(len(table), 1)} values per frame; expected {WRENCH_DIM}"
        ]
    has_force = table.column(HAS_FORCE).to_numpy(zero_copy_only=False)

    def locate(i: int) -> str:
        row = hf_dataset.with_format(None)[i]
        return f"episode {row['episode_index']}, frame {row['frame_index']}"

    problems = flag_problems(HAS_FORCE, has_force)
    if INTERVENTION in table.column_names:
        problems += flag_problems(INTERVENTION, table.column(INTERVENTION).to_numpy(zero_copy_only=False))
    problems += wrench_problems(wrench, has_force, locate)
    return problems


def compatibility_problems(
    features_a: Mapping[str, Mapping[str, Any]],
    fps_a: int,
    features_b: Mapping[str, Mapping[str, Any]],
    fps_b: int,
    names: tuple[str, str] = ("D_v", "D_f"),
) -> list[str]:
    """Can these two datasets be mixed? Shared keys must agree; only the force keys may be missing."""
    a, b = names
    problems = []
    if fps_a != fps_b:
        problems.append(f"fps mismatch: {a} has fps {fps_a} but {b} has fps {fps_b}")
    for key in sorted(set(features_a) | set(features_b)):
        if key in features_a and key in features_b:
            fa, fb = features_a[key], features_b[key]
            shape_a, shape_b = tuple(fa.get("shape", ())), tuple(fb.get("shape", ()))
            if shape_a != shape_b:
                problems.append(f"key {key!r} has shape {shape_a} in {a} but {shape_b} in {b}")
            video = {"image", "video"}
            same_kind = fa.get("dtype") == fb.get("dtype") or {fa.get("dtype"), fb.get("dtype")} <= video
            if not same_kind:
                problems.append(
                    f"key {key!r} has dtype {fa.get('dtype')!r} in {a} but {fb.get('dtype')!r} in {b}"
                )
        elif key not in FORCE_KEYS:
            owner, other = (a, b) if key in features_a else (b, a)
            problems.append(
                f"key {key!r} is in {owner} but missing from {other}; only {list(FORCE_KEYS)} "
                "can be filled with placeholders"
            )
    return problems


def _describe(ds) -> str:
    return f"{getattr(ds, 'repo_id', '?')} at {getattr(ds, 'root', '?')}"


def validate_lift_dataset(ds, other=None, *, allow_missing_force_keys: bool = False) -> None:
    """Raise :class:`LIFTDatasetError` if ``ds`` (a loaded ``LeRobotDataset``) breaks the LIFT schema.

    Checks: every required key is present with the schema's dtype and shape; ``has_force`` and
    ``intervention`` are 0/1; the wrench is finite where ``has_force`` = 1 and exactly the zero
    placeholder where ``has_force`` = 0; the dataset stats are finite (NaN stats would normalise
    every batch to NaN). With ``other`` (D_f, when ``ds`` is D_v), also checks that the two can be
    mixed: same fps, same shapes for shared keys, no missing key but the force keys.
    ``allow_missing_force_keys`` accepts a ``ds`` with no force keys at all (a vision dataset that
    was not converted; the mixed dataset fills the placeholders); ``other`` is always checked fully.
    """
    problems = [
        f"{_describe(ds)}: {p}"
        for p in feature_problems(ds.meta.features, allow_missing_force_keys=allow_missing_force_keys)
    ]
    if not problems:
        problems += [f"{_describe(ds)}: {p}" for p in data_problems(_loaded_hf(ds))]
        problems += [f"{_describe(ds)}: {p}" for p in stats_problems(ds.meta.stats)]
    if other is not None:
        if hasattr(other, "hf_dataset") or hasattr(other, "meta"):
            other_problems = feature_problems(other.meta.features)
            if not other_problems:
                other_problems = data_problems(_loaded_hf(other)) + stats_problems(other.meta.stats)
            problems += [f"{_describe(other)}: {p}" for p in other_problems]
        problems += compatibility_problems(ds.meta.features, ds.meta.fps, other.meta.features, other.meta.fps)
    if problems:
        raise LIFTDatasetError("Invalid LIFT dataset:\n  - " + "\n  - ".join(problems))


def _loaded_hf(ds):
    # Growing datasets may have no frames yet; plain LeRobotDatasets load their frames here.
    if getattr(ds, "num_frames", 1) == 0:
        return None
    return ds.hf_dataset
