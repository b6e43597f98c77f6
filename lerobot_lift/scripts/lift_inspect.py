"""``lift-inspect``: one episode of a force dataset as a PNG: the wrist frames, the wrench, the masks under them.

Top row: camera frames spaced evenly over the episode; under them, on one time axis, the forces
(fx fy fz, N), the torques (tx ty tz, N m), and the ``has_force`` and ``intervention`` masks. Example::

    lift-inspect --root=data/book_robot --episode=0 --out=book_ep0.png
"""
# No `from __future__ import annotations`: LeRobot's `parser.wrap` reads the config type from the annotation.

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.configs import parser
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.utils import init_logging

from lerobot_lift.compat.video import quiet_video_backend
from lerobot_lift.data.integrity import check_local
from lerobot_lift.data.recorder import episode_info
from lerobot_lift.data.schema import camera_key
from lerobot_lift.data.validation import LIFTDatasetError
from lerobot_lift.keys import ENV_REASON, FORCE_KEYS, HAS_FORCE, INTERVENTION, OBS_WRENCH, WRENCH_NAMES
from lerobot_lift.threads import pin_threads

logger = logging.getLogger(__name__)


@dataclass
class InspectConfig:
    # Local dataset directory (required).
    root: str | None = None
    # The dataset's repo id (default: local/<the root's folder name>).
    repo_id: str | None = None
    # Episode to draw.
    episode: int = 0
    # PNG to write (default: <root>/inspect/episode_<episode>.png).
    out: str | None = None
    # Camera to show (default: wrist, or the dataset's first camera).
    camera: str | None = None
    # Camera frames along the top, spaced evenly over the episode.
    num_frames: int = 8

    def __post_init__(self) -> None:
        if self.root is None:
            raise ValueError("root is required: the local directory of the dataset to inspect")
        if self.num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {self.num_frames}")


@dataclass
class EpisodeTrace:
    """What the figure shows of one episode, read from the dataset."""

    title: str
    camera: str
    seconds: np.ndarray  # (T,)
    wrench: np.ndarray  # (T, 6)
    has_force: np.ndarray  # (T,)
    intervention: np.ndarray  # (T,)
    frame_steps: list[int]  # episode steps of the frames shown
    frames: list[np.ndarray]  # (H, W, 3) uint8


def _camera(ds: LeRobotDataset, name: str | None) -> str:
    cameras = list(ds.meta.camera_keys)
    if not cameras:
        raise LIFTDatasetError(f"{ds.repo_id} has no camera")
    if name is None:
        return camera_key("wrist") if camera_key("wrist") in cameras else cameras[0]
    if camera_key(name) not in cameras:
        raise LIFTDatasetError(f"{ds.repo_id} has no camera {name!r}; it has {cameras}")
    return camera_key(name)


def _hwc_uint8(image: Any) -> np.ndarray:
    array = np.asarray(image)
    if array.ndim == 3 and array.shape[0] in (1, 3):  # LeRobot gives (C, H, W) in [0, 1]
        array = array.transpose(1, 2, 0)
    if array.dtype != np.uint8:
        array = (np.clip(array, 0.0, 1.0) * 255).round().astype(np.uint8)
    return array


def read_episode(
    ds: LeRobotDataset, episode: int, camera: str | None = None, num_frames: int = 8
) -> EpisodeTrace:
    """The wrench, masks and ``num_frames`` camera frames of ``episode``; a dataset without force is refused."""
    missing = [k for k in FORCE_KEYS if k not in ds.meta.features]
    if missing:
        raise LIFTDatasetError(
            f"{ds.repo_id} is not a force dataset: it has no {missing} (lift-convert-vision adds the placeholders)"
        )
    if not 0 <= episode < ds.meta.total_episodes:
        raise LIFTDatasetError(f"{ds.repo_id} has episodes 0..{ds.meta.total_episodes - 1}, not {episode}")
    cam = _camera(ds, camera)
    row = ds.meta.episodes[episode]
    start, stop = int(row["dataset_from_index"]), int(row["dataset_to_index"])
    columns = ds.hf_dataset.select(range(start, stop)).with_format("numpy")
    wrench = np.stack(columns[OBS_WRENCH]).astype(np.float32).reshape(-1, len(WRENCH_NAMES))
    steps = np.linspace(0, stop - start - 1, min(num_frames, stop - start)).round().astype(int)
    frames = [_hwc_uint8(ds[start + int(s)][cam]) for s in steps]
    info = episode_info(ds, episode)
    task = ds.meta.episodes[episode].get("tasks") or []
    end = f", ended: {info[ENV_REASON]}" if info.get(ENV_REASON) else ""
    title = f"{ds.repo_id}, episode {episode} ({stop - start} frames{end}): {', '.join(task)}"
    return EpisodeTrace(
        title=title,
        camera=cam,
        seconds=np.arange(stop - start) / ds.meta.fps,
        wrench=wrench,
        has_force=np.asarray(columns[HAS_FORCE], dtype=np.float32).reshape(-1),
        intervention=np.asarray(columns[INTERVENTION], dtype=np.float32).reshape(-1),
        frame_steps=[int(s) for s in steps],
        frames=frames,
    )


def save_figure(trace: EpisodeTrace, path: str | Path) -> Path:
    """Draw ``trace`` to a PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")  # no display needed
    import matplotlib.pyplot as plt

    n = len(trace.frames)
    fig = plt.figure(figsize=(max(8.0, 1.6 * n), 9.0))
    grid = fig.add_gridspec(4, n, height_ratios=[1.3, 1.2, 1.2, 0.6], hspace=0.45)
    for i, (step, frame) in enumerate(zip(trace.frame_steps, trace.frames, strict=True)):
        ax = fig.add_subplot(grid[0, i])
        ax.imshow(frame)
        ax.set_title(f"t={trace.seconds[step]:.1f}s", fontsize=8)
        ax.axis("off")
    t = trace.seconds
    forces = fig.add_subplot(grid[1, :])
    torques = fig.add_subplot(grid[2, :], sharex=forces)
    masks = fig.add_subplot(grid[3, :], sharex=forces)
    for j, name in enumerate(WRENCH_NAMES):
        (forces if j < 3 else torques).plot(t, trace.wrench[:, j], label=name, linewidth=1)
    forces.set_ylabel("force (N)")
    torques.set_ylabel("torque (N m)")
    masks.step(t, trace.has_force, where="post", label=HAS_FORCE)
    masks.step(t, trace.intervention + 0.02, where="post", label=INTERVENTION)  # lifted: both visible at 1
    masks.set_ylim(-0.1, 1.2)
    masks.set_yticks([0, 1])
    masks.set_xlabel("time (s)")
    for ax in (forces, torques, masks):
        ax.legend(loc="upper right", fontsize=7, ncol=3)
        ax.grid(alpha=0.3)
        for step in trace.frame_steps:  # where the frames above were taken
            ax.axvline(t[step], color="grey", linewidth=0.5, alpha=0.5)
    fig.suptitle(f"{trace.title}\n{trace.camera}", fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def inspect_episode(cfg: InspectConfig) -> Path:
    root = Path(cfg.root)
    repo_id = cfg.repo_id or f"local/{root.name}"
    check_local(root)  # a damaged or incomplete local dataset is named, not looked for on the hub
    ds = LeRobotDataset(repo_id, root=root, video_backend=quiet_video_backend())
    trace = read_episode(ds, cfg.episode, cfg.camera, cfg.num_frames)
    out = save_figure(trace, cfg.out or root / "inspect" / f"episode_{cfg.episode}.png")
    logger.info(f"Wrote {out}")
    return out


@parser.wrap()
def inspect_cli(cfg: InspectConfig) -> Path:
    return inspect_episode(cfg)


def main() -> None:
    init_logging()
    pin_threads()
    try:
        inspect_cli()
    except LIFTDatasetError as e:  # the dataset, not the code: one line
        raise SystemExit(f"lift-inspect: {e}") from None


if __name__ == "__main__":
    main()
