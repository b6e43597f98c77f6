"""``lift-convert-vision``: any LeRobotDataset (local or from the hub) -> a vision-only LIFT dataset.

A new dataset is written elsewhere with the three force columns added as placeholders
(:func:`lerobot_lift.data.convert.convert_vision_dataset`). Example::

    lift-convert-vision --repo_id=lerobot/pusht --output_dir=data/pusht_lift
"""
# No `from __future__ import annotations`: LeRobot's `parser.wrap` reads the config type from the annotation.

import logging
from dataclasses import dataclass

from lerobot.configs import parser
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.utils import init_logging

from lerobot_lift.compat.video import quiet_video_backend
from lerobot_lift.data.convert import convert_vision_dataset
from lerobot_lift.keys import DEFAULT_WRENCH_FRAME
from lerobot_lift.threads import pin_threads

logger = logging.getLogger(__name__)


@dataclass
class ConvertVisionConfig:
    # Source dataset: a hub repo id, or any id with `root` pointing at a local copy.
    repo_id: str
    output_dir: str
    root: str | None = None
    revision: str | None = None
    # Repo id of the new dataset (default: "<repo_id>_lift").
    output_repo_id: str | None = None
    # Frame and raw sensor rate the force dataset's wrench uses (recorded in the wrench feature's info).
    wrench_frame: str = DEFAULT_WRENCH_FRAME
    sensor_rate_hz: float | None = None
    push_to_hub: bool = False
    private: bool = False


@parser.wrap()
def convert(cfg: ConvertVisionConfig) -> LeRobotDataset:
    ds = convert_vision_dataset(
        cfg.repo_id,
        cfg.output_dir,
        cfg.output_repo_id,
        root=cfg.root,
        revision=cfg.revision,
        wrench_frame=cfg.wrench_frame,
        sensor_rate_hz=cfg.sensor_rate_hz,
    )
    logger.info(f"Wrote {ds.repo_id}: {ds.num_episodes} episodes, {ds.num_frames} frames at {ds.root}")
    if cfg.push_to_hub:
        ds.push_to_hub(private=cfg.private)
    return ds


def main() -> None:
    init_logging()
    pin_threads()
    quiet_video_backend()
    convert()


if __name__ == "__main__":
    main()
