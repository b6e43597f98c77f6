"""The force-aware LeRobotDataset schema: feature keys, the features dict and the placeholders.

A LIFT dataset is a plain LeRobot v3.0 dataset with three extra per-frame features:

- ``observation.wrench``: float32 (6,), ``fx fy fz tx ty tz``, in the frame named by the feature's
  ``info["frame"]`` (e.g. ``"end_effector"``), downsampled from ``info["sensor_rate_hz"]``;
- ``has_force``: float32 (1,), 1.0 where the wrench was measured, 0.0 where it is the zero placeholder;
- ``intervention``: float32 (1,), 1.0 on human-correction frames.

The metadata lives in the feature's own ``info`` dict (LeRobot keeps per-feature info there, e.g. for
videos), so LeRobot's tools carry it through untouched.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from copy import deepcopy
from typing import Any

import numpy as np
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from lerobot_lift.keys import (
    DEFAULT_WRENCH_FRAME,
    FORCE_KEYS,
    HAS_FORCE,
    INTERVENTION,
    OBS_WRENCH,
    WRENCH_DIM,
    WRENCH_NAMES,
)

# A source may lack the FORCE_KEYS: the mixed dataset fills them from the placeholders.
REQUIRED_KEYS: tuple[str, ...] = (OBS_STATE, ACTION, *FORCE_KEYS)


def check_repo_id(repo_id: str, name: str = "repo_id") -> str:
    """``repo_id`` if the hub would take it as a dataset id (``name`` or ``namespace/name``), else a
    ``ValueError`` naming the field: an id such as ``../../evil`` becomes a path in LeRobot's cache."""
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    try:
        validate_repo_id(repo_id)
    except HFValidationError as e:
        raise ValueError(
            f"{name} {repo_id!r} is not a dataset id ('name' or 'namespace/name'): {e}"
        ) from None
    return repo_id


def camera_key(name: str) -> str:
    """``"wrist"`` -> ``"observation.images.wrist"``; full keys are returned unchanged."""
    return name if name.startswith(OBS_IMAGES + ".") else f"{OBS_IMAGES}.{name}"


def wrench_info(frame: str = DEFAULT_WRENCH_FRAME, sensor_rate_hz: float | None = None) -> dict[str, Any]:
    """The ``info`` dict of the wrench feature: its frame and the rate it was downsampled from."""
    if not isinstance(frame, str) or not frame:
        raise ValueError(f"wrench frame must be a non-empty string, got {frame!r}")
    if sensor_rate_hz is not None and not sensor_rate_hz > 0:
        raise ValueError(f"sensor_rate_hz must be positive or None, got {sensor_rate_hz!r}")
    return {"frame": frame, "sensor_rate_hz": None if sensor_rate_hz is None else float(sensor_rate_hz)}


def wrench_feature(frame: str = DEFAULT_WRENCH_FRAME, sensor_rate_hz: float | None = None) -> dict[str, Any]:
    return {
        "dtype": "float32",
        "shape": (WRENCH_DIM,),
        "names": list(WRENCH_NAMES),
        "info": wrench_info(frame, sensor_rate_hz),
    }


def flag_feature() -> dict[str, Any]:
    """A per-frame 0/1 flag. float32 so that a batch of them multiplies straight into a mask."""
    return {"dtype": "float32", "shape": (1,), "names": None}


def _vector_feature(dim: int, names: Sequence[str] | None, what: str) -> dict[str, Any]:
    if not isinstance(dim, int | np.integer) or dim <= 0:
        raise ValueError(f"{what}_dim must be a positive int, got {dim!r}")
    if names is not None and len(names) != dim:
        raise ValueError(f"{what}_names has {len(names)} names but {what}_dim is {dim}")
    return {"dtype": "float32", "shape": (int(dim),), "names": list(names) if names is not None else None}


def _camera_feature(key: str, shape: Sequence[int], use_videos: bool) -> dict[str, Any]:
    if len(shape) != 3 or not all(isinstance(s, int | np.integer) and s > 0 for s in shape):
        raise ValueError(f"camera {key!r}: expected a (height, width, channels) shape, got {tuple(shape)}")
    h, w, c = (int(s) for s in shape)
    if c not in (1, 3, 4) and h in (1, 3, 4):
        raise ValueError(
            f"camera {key!r}: shape {tuple(shape)} looks channel-first; LeRobot features are "
            f"(height, width, channels), e.g. ({w}, {c}, {h})"
        )
    return {
        "dtype": "video" if use_videos else "image",
        "shape": (h, w, c),
        "names": ["height", "width", "channels"],
    }


def lift_schema(
    cameras: Mapping[str, tuple[int, int, int]],
    state_dim: int,
    action_dim: int,
    use_videos: bool = True,
    state_names: Sequence[str] | None = None,
    action_names: Sequence[str] | None = None,
    *,
    wrench_frame: str = DEFAULT_WRENCH_FRAME,
    sensor_rate_hz: float | None = None,
) -> dict[str, dict[str, Any]]:
    """The LeRobot features dict of a LIFT dataset.

    Args:
        cameras: camera name (``"wrist"``) or full key -> (height, width, channels).
        state_dim / action_dim: sizes of ``observation.state`` and ``action`` (float32).
        use_videos: store cameras as ``"video"`` (mp4) or ``"image"`` (png in parquet).
        state_names / action_names: optional per-dimension names.
        wrench_frame / sensor_rate_hz: recorded in ``features["observation.wrench"]["info"]``.
    """
    features: dict[str, dict[str, Any]] = {}
    for name, shape in cameras.items():
        key = camera_key(name)
        features[key] = _camera_feature(key, shape, use_videos)
    features[OBS_STATE] = _vector_feature(state_dim, state_names, "state")
    features[ACTION] = _vector_feature(action_dim, action_names, "action")
    features[OBS_WRENCH] = wrench_feature(wrench_frame, sensor_rate_hz)
    features[HAS_FORCE] = flag_feature()
    features[INTERVENTION] = flag_feature()
    return features


def force_features(frame: str = DEFAULT_WRENCH_FRAME, sensor_rate_hz: float | None = None) -> dict[str, dict]:
    """The three force-schema features alone (what the converter adds to a vision dataset)."""
    return {
        OBS_WRENCH: wrench_feature(frame, sensor_rate_hz),
        HAS_FORCE: flag_feature(),
        INTERVENTION: flag_feature(),
    }


def expected_feature(key: str) -> dict[str, Any] | None:
    """dtype/shape the schema fixes for ``key`` (``None`` for keys whose shape the user chooses)."""
    if key == OBS_WRENCH:
        return {"dtype": "float32", "shape": (WRENCH_DIM,)}
    if key in (HAS_FORCE, INTERVENTION):
        return {"dtype": "float32", "shape": (1,)}
    return None


def partial_force_problems(features: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """A wrench without ``has_force`` or the reverse: the placeholders cannot fill such a schema right.

    Filling the missing half would either keep ``has_force`` = 1 over a zero wrench (a measured zero
    force that never was) or set ``has_force`` = 0 over a real wrench (its force lost).
    """
    if (OBS_WRENCH in features) == (HAS_FORCE in features):
        return []
    present, missing = (OBS_WRENCH, HAS_FORCE) if OBS_WRENCH in features else (HAS_FORCE, OBS_WRENCH)
    remove = (
        f"lerobot-edit-dataset --operation.type remove_feature --operation.feature_names \"['{present}']\""
    )
    if present == HAS_FORCE:
        fix = f"if it has no force, remove {present!r} ({remove}) and add the force keys with `lift-convert-vision`"
    else:
        fix = (
            f"add {HAS_FORCE!r} (1 where the wrench was measured, e.g. with LeRobot's "
            "dataset_tools.add_features); or, if the wrench was never measured, remove it "
            f"({remove}) and add the force keys with `lift-convert-vision`"
        )
    return [
        f"partial force schema: key {present!r} is present but {missing!r} is missing, so the "
        f"placeholders cannot be filled in; {fix}"
    ]


def feature_problems(
    features: Mapping[str, Mapping[str, Any]], allow_missing_force_keys: bool = False
) -> list[str]:
    """Schema problems of a features dict, one message per problem, each naming its key.

    ``allow_missing_force_keys`` accepts a vision-only dataset that lacks the force keys altogether
    (the mixed dataset fills them with placeholders); keys that are present must still be right, and a
    wrench must come with its ``has_force`` (:func:`partial_force_problems`).
    """
    problems = partial_force_problems(features) if allow_missing_force_keys else []
    for key in REQUIRED_KEYS:
        if key not in features and not (allow_missing_force_keys and key in FORCE_KEYS):
            problems.append(f"missing key {key!r}: a LIFT dataset needs {list(REQUIRED_KEYS)}")
    for key, ft in features.items():
        expected = expected_feature(key)
        if expected is None:
            continue
        shape = tuple(ft.get("shape", ()))
        if shape != expected["shape"] or ft.get("dtype") != expected["dtype"]:
            problems.append(
                f"key {key!r} has dtype {ft.get('dtype')!r} and shape {shape}; "
                f"expected dtype {expected['dtype']!r} and shape {expected['shape']}"
            )
    if OBS_WRENCH in features:
        names = features[OBS_WRENCH].get("names")
        if names is not None and list(names) != list(WRENCH_NAMES):
            problems.append(f"key {OBS_WRENCH!r} has names {names}; expected {list(WRENCH_NAMES)}")
    return problems


def placeholder(key: str, feature: Mapping[str, Any]) -> np.ndarray:
    """The value a frame without that measurement stores: zeros (no wrench, no force, no intervention)."""
    return np.zeros(tuple(feature["shape"]), dtype=np.dtype(feature["dtype"]))


def with_wrench_info(
    features: Mapping[str, Mapping[str, Any]], frame: str, sensor_rate_hz: float | None
) -> dict[str, dict[str, Any]]:
    """A copy of ``features`` whose wrench feature records ``frame`` and ``sensor_rate_hz``."""
    out = deepcopy(dict(features))
    if OBS_WRENCH in out:
        info = dict(out[OBS_WRENCH].get("info") or {})
        info.update(wrench_info(frame, sensor_rate_hz))
        out[OBS_WRENCH] = {**out[OBS_WRENCH], "info": info}
    return out
