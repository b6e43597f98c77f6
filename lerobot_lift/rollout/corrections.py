"""D_f for LeRobot's DAgger loop: the frames it hands its dataset, recorded in LIFT's force schema.

LeRobot's DAgger strategy writes ``{observation.state, observation.images.*, action, task, intervention}``
frames to ``ctx.data.dataset``. :class:`CorrectionDataset` stands in for that dataset: it takes the wrench
out of the state (the robot's float features all arrive there), stores ``intervention`` and ``has_force``
as the float flags of :mod:`lerobot_lift.data.schema`, and writes through
:class:`~lerobot_lift.data.recorder.ForceEpisodeRecorder`, so that every correction is one atomic episode
that a learner reading the growing D_f sees whole.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from lerobot_lift.data.frames import force_fields
from lerobot_lift.data.recorder import ForceEpisodeRecorder
from lerobot_lift.data.schema import lift_schema
from lerobot_lift.data.validation import LIFTDatasetError
from lerobot_lift.keys import DEFAULT_WRENCH_FRAME, INTERVENTION
from lerobot_lift.wrench_state import LIFTWrenchFromStateStep


def correction_features(
    rollout_features: Mapping[str, Mapping[str, Any]], split: LIFTWrenchFromStateStep, use_videos: bool
) -> dict[str, dict[str, Any]]:
    """The LIFT features of D_f for a rollout's dataset features (cameras, state, action)."""
    cameras = {
        key: tuple(ft["shape"])
        for key, ft in rollout_features.items()
        if key.startswith(f"{OBS_IMAGES}.") and ft["dtype"] in ("image", "video")
    }
    state_names = split.kept_names
    action_names = list(rollout_features[ACTION]["names"])
    return lift_schema(
        cameras,
        state_dim=len(state_names),
        action_dim=len(action_names),
        use_videos=use_videos,
        state_names=state_names,
        action_names=action_names,
    )


def _differences(
    expected: Mapping[str, Mapping[str, Any]], found: Mapping[str, Mapping[str, Any]]
) -> list[str]:
    problems = []
    for key, ft in expected.items():
        have = found.get(key)
        if have is None:
            problems.append(f"{key!r} missing")
        elif tuple(have["shape"]) != tuple(ft["shape"]) or (
            ft.get("names") is not None and list(have.get("names") or []) != list(ft["names"])
        ):
            problems.append(
                f"{key!r} is {tuple(have['shape'])} {have.get('names')}, the robot gives "
                f"{tuple(ft['shape'])} {ft.get('names')}"
            )
    return problems


class CorrectionDataset:
    """What LeRobot's DAgger strategy needs of its dataset, recording into a LIFT D_f.

    ``episode_info()`` is stored with each saved episode (e.g. the checkpoint step the policy ran).
    """

    writer = None  # no LeRobot writer: ``VideoEncodingManager`` only finalizes

    def __init__(
        self,
        recorder: ForceEpisodeRecorder,
        split: LIFTWrenchFromStateStep,
        episode_info: Callable[[], dict[str, Any]] = dict,
    ):
        self.recorder = recorder
        self.split = split
        self.episode_info = episode_info

    @classmethod
    def open_or_create(
        cls,
        root: str | Path,
        repo_id: str,
        rollout_features: Mapping[str, Mapping[str, Any]],
        split: LIFTWrenchFromStateStep,
        *,
        fps: float,
        robot_type: str | None,
        use_videos: bool = True,
        wrench_frame: str = DEFAULT_WRENCH_FRAME,
        sensor_rate_hz: float | None = None,
        episode_info: Callable[[], dict[str, Any]] = dict,
    ) -> CorrectionDataset:
        """Append to the D_f at ``root``, or create it; an existing one must have the robot's features."""
        if not float(fps).is_integer():
            raise ValueError(f"--fps must be a whole number of frames per second for a dataset, got {fps}")
        features = correction_features(rollout_features, split, use_videos)
        root = Path(root)
        if root.exists() and any(root.iterdir()):
            recorder = ForceEpisodeRecorder.open(root, repo_id)
            problems = _differences(features, recorder.features)
            if not math.isclose(recorder.fps, fps):
                problems.append(f"it records at {recorder.fps} fps, the rollout at {fps:g}")
            if problems:
                recorder.finalize()
                raise LIFTDatasetError(
                    f"Cannot append corrections to the D_f at {root}: " + "; ".join(problems)
                )
        else:
            recorder = ForceEpisodeRecorder.create(
                repo_id,
                root,
                fps=int(fps),
                features=features,
                robot_type=robot_type,
                wrench_frame=wrench_frame,
                sensor_rate_hz=sensor_rate_hz,
            )
        return cls(recorder, split, episode_info)

    # ----- what DAggerStrategy and VideoEncodingManager use -------------------------------------------
    @property
    def root(self) -> Path:
        return self.recorder.root

    @property
    def num_episodes(self) -> int:
        return self.recorder.num_episodes

    def add_frame(self, frame: Mapping[str, Any]) -> None:
        """One DAgger frame; a non-finite wrench (a sensor dropout) is stored as no force, has_force = 0."""
        state, wrench = self.split.split(np.asarray(frame[OBS_STATE], dtype=np.float32))
        # LeRobot's DAgger tags its frames under the same key, as a bool.
        intervention = bool(np.asarray(frame[INTERVENTION]).reshape(-1)[0])
        out = {k: v for k, v in frame.items() if k not in (OBS_STATE, INTERVENTION)}
        out[OBS_STATE] = state
        out.update(force_fields(wrench, has_force=bool(np.isfinite(wrench).all()), intervention=intervention))
        self.recorder.add_frame(out)

    def save_episode(self, info: dict[str, Any] | None = None) -> int | None:
        """Commit the correction recorded since the last save, with ``info`` (default: ``episode_info()``);
        its episode index, or None when there is nothing to save."""
        if not self.recorder.pending_frames:
            return None
        return self.recorder.save_episode(self.episode_info() if info is None else info)

    def finalize(self) -> None:
        self.recorder.finalize()

    def push_to_hub(self, tags: list[str] | None = None, private: bool = False) -> None:
        from lerobot.datasets import LeRobotDataset

        LeRobotDataset(self.recorder.repo_id, root=self.recorder.root).push_to_hub(tags=tags, private=private)
