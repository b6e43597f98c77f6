"""``lift-collect``: record scripted-expert episodes of a sim task into a LIFT (force-schema) LeRobotDataset.

Two embodiments, as in the paper:

- ``robot``: the stage-two force-enabled robot (its wrist phone camera); ``observation.wrench`` is the sim's F/T
  reading, ``has_force`` = 1;
- ``handheld``: the stage-one handheld device, with its own camera pose and lens and no force sensor; the wrench
  is the zero placeholder, ``has_force`` = 0. The person carrying it still feels the contact, so the expert
  acts with force; only the recording lacks it.

Each frame stores the observation at step t and the command (relative action) sent at t, like the paper's
"robot commands rather than robot states". Example::

    lift-collect --task=book_insertion --embodiment=robot --num_episodes=20 --image_size=64 \\
        --root=data/book_robot --repo_id=local/book_robot
"""
# No `from __future__ import annotations`: LeRobot's `parser.wrap` reads the config type from the annotation.

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lerobot.configs import parser
from lerobot.configs.video import RGBEncoderConfig
from lerobot.utils.utils import init_logging
from tqdm import tqdm

from lerobot_lift.compat.video import quiet_video_backend
from lerobot_lift.data.frames import dataset_frame
from lerobot_lift.data.recorder import MIN_SVTAV1_SIZE, ForceEpisodeRecorder
from lerobot_lift.data.schema import lift_schema
from lerobot_lift.keys import DEFAULT_WRENCH_FRAME, ENV_REASON, ENV_SCORE
from lerobot_lift.sim.experts import make_expert
from lerobot_lift.sim.layout import ACTION_DIM, ACTION_NAMES, EMBODIMENTS, ROBOT_TYPE, STATE_DIM, STATE_NAMES
from lerobot_lift.sim.registration import GYM_IDS, MAX_EPISODE_STEPS, make_env
from lerobot_lift.sim.tasks import TASKS
from lerobot_lift.threads import pin_threads

logger = logging.getLogger(__name__)


@dataclass
class CollectConfig:
    # One of towel_fold, book_insertion, hanoi_ring.
    task: str = "book_insertion"
    # "robot" (force recorded, has_force=1) or "handheld" (vision only: has_force=0, zero wrench).
    embodiment: str = "robot"
    # Episodes the expert attempts (only successes are saved unless --keep_failures=true).
    num_episodes: int = 10
    # Local dataset directory (required); it must not exist yet, unless --append=true adds to the LIFT dataset there.
    root: str | None = None
    # The dataset's repo id (its name on the hub with --push_to_hub=true).
    repo_id: str = "local/lift_sim"
    # Add episodes to the dataset already at --root.
    append: bool = False
    # Episode i is reset with seed `seed + i` (add `num_episodes` when appending to keep seeds distinct).
    seed: int = 0
    # Camera images are image_size x image_size px; train and evaluate at the same size (--env.image_size).
    image_size: int = 64
    # Comma-separated subset of wrist,front.
    cameras: str = "wrist"
    # Steps before an episode is cut (10 Hz; 1200 = the paper's 2 minutes).
    episode_length: int = MAX_EPISODE_STEPS
    # White noise on the wrench's forces (N; torques get 0.05 m times it).
    wrench_noise_std: float = 0.05
    # Keep the expert's failed episodes too (default: only successes are saved).
    keep_failures: bool = False
    # Store the camera frames as videos (false: PNG images).
    use_videos: bool = True
    # Video codec; default LeRobot's (libsvtav1), or h264 for frames below 32 px, which SVT-AV1 cannot encode.
    vcodec: str | None = None
    # The paper's shifted conditions: a blue towel (towel_fold),
    blue_towel: bool = False
    # another tablecloth (any task),
    alt_tablecloth: bool = False
    # purple light (any task),
    purple_light: bool = False
    # a grey book (book_insertion).
    grey_book: bool = False
    # Upload the dataset to the hub as --repo_id when done.
    push_to_hub: bool = False
    # Make the uploaded dataset private.
    private: bool = False

    def __post_init__(self) -> None:
        if self.task not in GYM_IDS:
            raise ValueError(f"task must be one of {list(GYM_IDS)}, got {self.task!r}")
        if self.embodiment not in EMBODIMENTS:
            raise ValueError(f"embodiment must be one of {EMBODIMENTS}, got {self.embodiment!r}")
        if self.root is None:
            raise ValueError("root is required: the local directory of the dataset to write")
        if self.num_episodes < 1:
            raise ValueError(f"num_episodes must be >= 1, got {self.num_episodes}")


def _cameras(cfg: CollectConfig) -> tuple[str, ...]:
    return tuple(c.strip() for c in cfg.cameras.split(",") if c.strip())


class CollectRootError(FileExistsError):
    """``--root`` holds a dataset without ``--append=true``, or none with it."""


def check_root(cfg: CollectConfig) -> None:
    """Refuse a ``--root`` that does not fit ``--append``, in one line naming the flag to use."""
    root = Path(cfg.root)
    has_data = root.is_dir() and any(root.iterdir())
    if has_data and not cfg.append:
        raise CollectRootError(
            f"{root} already holds a dataset: add --append=true (with a --seed past the seeds used so far) "
            "to add episodes to it, or choose another --root"
        )
    if cfg.append and not (root / "meta" / "info.json").is_file():
        raise CollectRootError(
            f"--append=true needs a LIFT dataset at {root}, and there is none: drop --append"
        )


def _open_recorder(cfg: CollectConfig) -> ForceEpisodeRecorder:
    vcodec = cfg.vcodec or ("h264" if cfg.image_size < MIN_SVTAV1_SIZE else None)
    encoder = RGBEncoderConfig(vcodec=vcodec) if vcodec else None
    if cfg.append:
        return ForceEpisodeRecorder.open(cfg.root, cfg.repo_id, video_encoder=encoder)
    size = (cfg.image_size, cfg.image_size, 3)
    features = lift_schema(
        cameras={cam: size for cam in _cameras(cfg)},
        state_dim=STATE_DIM,
        action_dim=ACTION_DIM,
        use_videos=cfg.use_videos,
        state_names=list(STATE_NAMES),
        action_names=list(ACTION_NAMES),
    )
    return ForceEpisodeRecorder.create(
        cfg.repo_id,
        cfg.root,
        fps=10,
        features=features,
        robot_type=ROBOT_TYPE,
        wrench_frame=DEFAULT_WRENCH_FRAME,
        # The control-rate wrench averages the physics-rate (500 Hz) sensor stream; none for the handheld.
        sensor_rate_hz=1.0 / TASKS[cfg.task].timestep if cfg.embodiment == "robot" else None,
        video_encoder=encoder,
    )


def collect(cfg: CollectConfig) -> dict[str, float]:
    """Record ``cfg.num_episodes`` expert episodes; return a summary (episodes saved, success rate, mean score)."""
    check_root(cfg)
    env = make_env(
        cfg.task,
        image_size=cfg.image_size,
        cameras=_cameras(cfg),
        embodiment=cfg.embodiment,
        wrench_noise_std=cfg.wrench_noise_std,
        blue_towel=cfg.blue_towel,
        alt_tablecloth=cfg.alt_tablecloth,
        purple_light=cfg.purple_light,
        grey_book=cfg.grey_book,
        max_episode_steps=cfg.episode_length,
    )
    expert = make_expert(cfg.task)
    rec = _open_recorder(cfg)
    # The handheld device has no force sensor: its frames store the zero placeholder, has_force = 0.
    has_force = cfg.embodiment == "robot"
    task_text = env.unwrapped.task_description
    scores, successes, saved = [], [], 0
    bar = tqdm(range(cfg.num_episodes), desc=f"lift-collect {cfg.task} ({cfg.embodiment})", unit="ep")
    try:
        for i in bar:
            obs, info = env.reset(seed=cfg.seed + i)
            expert.reset()
            while True:
                action = expert.act(env)
                rec.add_frame(dataset_frame(obs, action, task_text, has_force=has_force, intervention=False))
                obs, _, terminated, truncated, info = env.step(action)
                if terminated or truncated:
                    break
            scores.append(float(info[ENV_SCORE]))
            successes.append(bool(info["is_success"]))
            if info["is_success"] or cfg.keep_failures:
                rec.save_episode(
                    {
                        ENV_REASON: info.get(ENV_REASON),
                        ENV_SCORE: info[ENV_SCORE],
                        "seed": cfg.seed + i,
                        "embodiment": cfg.embodiment,
                    }
                )
                saved += 1
            else:
                rec.discard_episode()
            bar.set_postfix(saved=saved, success=f"{np.mean(successes):.0%}", score=f"{np.mean(scores):.2f}")
    finally:
        rec.finalize()
        env.close()
    summary = {
        "episodes_saved": saved,
        "success_rate": float(np.mean(successes)),
        "mean_score": float(np.mean(scores)),
    }
    logger.info(f"Wrote {saved} episodes of {cfg.task} ({cfg.embodiment}) to {Path(cfg.root)}: {summary}")
    if cfg.push_to_hub and saved:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        LeRobotDataset(cfg.repo_id, root=cfg.root).push_to_hub(private=cfg.private)
    return summary


@parser.wrap()
def collect_cli(cfg: CollectConfig) -> dict[str, float]:
    return collect(cfg)


def main() -> None:
    init_logging()
    pin_threads()
    quiet_video_backend()
    try:
        collect_cli()
    except CollectRootError as e:  # a usage mistake: one line, no traceback
        raise SystemExit(f"lift-collect: {e}") from None


if __name__ == "__main__":
    main()
