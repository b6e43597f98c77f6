"""Small synthetic datasets (random but reproducible) for tests, benchmarks and examples.

``make_vision_dataset`` writes a plain LeRobot dataset with LeRobot's own API (no force keys);
``make_force_dataset`` writes a LIFT D_f with :class:`ForceEpisodeRecorder`. Both are deterministic in
``seed``, and :func:`frame_values` regenerates any frame's values, so tests can check what they read
against what was written without keeping copies around.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from lerobot.configs import RGBEncoderConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_lift.data.recorder import ForceEpisodeRecorder
from lerobot_lift.data.schema import camera_key, lift_schema
from lerobot_lift.keys import FORCE_KEYS, HAS_FORCE, INTERVENTION, OBS_WRENCH, WRENCH_DIM

DEFAULT_CAMERAS = {"wrist": (32, 32, 3)}


def frame_values(
    seed: int,
    episode: int,
    frame: int,
    cameras: dict[str, tuple[int, int, int]] = DEFAULT_CAMERAS,
    state_dim: int = 4,
    action_dim: int = 3,
    force: bool = True,
) -> dict:
    """The values of one synthetic frame (no ``task``)."""
    rng = np.random.default_rng([seed, episode, frame])
    values = {camera_key(c): rng.integers(0, 256, size=shape, dtype=np.uint8) for c, shape in cameras.items()}
    values[OBS_STATE] = rng.normal(size=state_dim).astype(np.float32)
    values[ACTION] = rng.normal(size=action_dim).astype(np.float32)
    if force:
        values[OBS_WRENCH] = rng.normal(scale=5.0, size=WRENCH_DIM).astype(np.float32)
        values[HAS_FORCE] = np.ones(1, dtype=np.float32)
        values[INTERVENTION] = np.ones(1, dtype=np.float32)
    return values


def make_vision_dataset(
    root: str | Path,
    lengths: Sequence[int] = (6, 5),
    *,
    repo_id: str = "synthetic/d_v",
    fps: int = 10,
    cameras: dict[str, tuple[int, int, int]] = DEFAULT_CAMERAS,
    state_dim: int = 4,
    action_dim: int = 3,
    use_videos: bool = False,
    seed: int = 0,
    task: str = "vision task",
    robot_type: str = "synthetic",
) -> LeRobotDataset:
    """A vision-only LeRobot dataset written with LeRobot's own ``create`` / ``add_frame`` API."""
    features = {
        k: v
        for k, v in lift_schema(cameras, state_dim, action_dim, use_videos=use_videos).items()
        if k not in FORCE_KEYS
    }
    ds = LeRobotDataset.create(
        repo_id,
        fps=fps,
        features=features,
        root=root,
        robot_type=robot_type,
        use_videos=use_videos,
        rgb_encoder=RGBEncoderConfig(vcodec="h264") if use_videos else None,
    )
    for ep, length in enumerate(lengths):
        for i in range(length):
            ds.add_frame(
                {**frame_values(seed, ep, i, cameras, state_dim, action_dim, force=False), "task": task}
            )
        ds.save_episode()
    ds.finalize()
    return LeRobotDataset(repo_id, root=root, video_backend="pyav")


def record_force_episode(
    rec: ForceEpisodeRecorder,
    episode: int,
    length: int,
    *,
    seed: int = 1,
    cameras: dict[str, tuple[int, int, int]] = DEFAULT_CAMERAS,
    state_dim: int = 4,
    action_dim: int = 3,
    task: str = "force task",
    info: dict | None = None,
) -> int:
    for i in range(length):
        rec.add_frame({**frame_values(seed, episode, i, cameras, state_dim, action_dim), "task": task})
    return rec.save_episode(info)


def make_force_dataset(
    root: str | Path,
    lengths: Sequence[int] = (4, 5),
    *,
    repo_id: str = "synthetic/d_f",
    fps: int = 10,
    cameras: dict[str, tuple[int, int, int]] = DEFAULT_CAMERAS,
    state_dim: int = 4,
    action_dim: int = 3,
    use_videos: bool = False,
    seed: int = 1,
    task: str = "force task",
) -> Path:
    """A LIFT force dataset (``has_force`` = ``intervention`` = 1) written with the recorder."""
    features = lift_schema(cameras, state_dim, action_dim, use_videos=use_videos)
    encoder = RGBEncoderConfig(vcodec="h264") if use_videos else None
    with ForceEpisodeRecorder.create(
        repo_id, root, fps, features, robot_type="synthetic", sensor_rate_hz=1000.0, video_encoder=encoder
    ) as rec:
        for ep, length in enumerate(lengths):
            record_force_episode(
                rec,
                ep,
                length,
                seed=seed,
                cameras=cameras,
                state_dim=state_dim,
                action_dim=action_dim,
                task=task,
            )
    return Path(root)
