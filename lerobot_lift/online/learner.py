"""The DAgger learner process: ``lift-train`` (LeRobot's training loop) on D_v + the growing D_f.

Its ``lift-train`` config is built in process from the run's :class:`~lerobot_lift.online.config.DAggerConfig`
(:func:`train_config`; no command line in between). It polls D_f for new episodes at every step
(``learner.sampler.refresh_every``, 1 by default) and publishes a checkpoint to the actor's channel every
``push_every`` steps: LeRobot saves a checkpoint at ``save_freq`` and then points its ``last`` link at it
(``update_last_checkpoint``); the one hook added here
(:func:`lerobot_lift.compat.train_loop.after_last_checkpoint`) publishes that checkpoint to the
:class:`~lerobot_lift.online.checkpoints.CheckpointChannel` right after. LeRobot's trackio logging is off
unless ``learner.trackio`` is set.

Restarting resumes LeRobot's own checkpoint (its ``--resume``): optimiser, scheduler, step and the
sampler's position continue. Multi-GPU: ``accelerate launch ... -m lerobot_lift.online.learner --config ...``
(``lift-dagger`` does this when ``learner.accelerate_args`` is set); only the main process publishes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from lerobot.configs import DatasetConfig, PreTrainedConfig, TrackioConfig
from lerobot.utils.import_utils import register_third_party_plugins

from lerobot_lift.compat.train_loop import after_last_checkpoint
from lerobot_lift.compat.video import quiet_video_backend
from lerobot_lift.data import fsutil
from lerobot_lift.online.checkpoints import CheckpointChannel
from lerobot_lift.online.config import DAggerConfig
from lerobot_lift.online.training import LiftTrainPipelineConfig, OnlineDatasetConfig, run
from lerobot_lift.policy.configuration_lift import with_overrides

logger = logging.getLogger(__name__)


def resume_config(cfg: DAggerConfig) -> Path | None:
    """The learner's own last LeRobot checkpoint config, if a previous run left one."""
    path = cfg.learner_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    return path if path.exists() else None


def policy_config(path: str | Path, overrides: Mapping[str, Any]) -> PreTrainedConfig:
    """A checkpoint's policy config with ``overrides`` applied and checked, as ``--policy.<field>=...`` would be."""
    updated = with_overrides(PreTrainedConfig.from_pretrained(path), overrides)
    updated.pretrained_path = Path(path)
    return updated


def train_config(cfg: DAggerConfig) -> LiftTrainPipelineConfig:
    """This run's ``lift-train`` config: LeRobot's resume of the learner's own last checkpoint if there is
    one, else a fresh start from the stage-one policy on D_v mixed with :meth:`DAggerConfig.second_dataset`."""
    lc = cfg.learner
    resume = resume_config(cfg)
    if resume is not None:
        train = LiftTrainPipelineConfig.from_pretrained(resume)
        train.resume = True
        train.steps = lc.steps
        train.checkpoint_path = resume.parent.parent  # what LeRobot resolves --config_path=<resume> to
        return train
    overrides = {**cfg.policy_overrides, **lc.policy_overrides, "device": cfg.device, "push_to_hub": False}
    second = cfg.second_dataset()
    return LiftTrainPipelineConfig(
        dataset=DatasetConfig(repo_id=cfg.offline.repo_id, root=cfg.offline.root, video_backend="pyav"),
        policy=policy_config(cfg.initial_policy, overrides),
        # Without a second dataset: D_v alone (the offline handheld baseline), lerobot-train as is.
        online=None if second is None else OnlineDatasetConfig(second.repo_id, second.root),
        sampler=dataclasses.replace(lc.sampler, trace_path=str(cfg.learner_trace)),
        steps=lc.steps,
        batch_size=lc.batch_size,
        save_freq=lc.push_every,
        num_workers=lc.num_workers,
        seed=lc.seed,
        output_dir=cfg.learner_dir,
        log_freq=10,
        trackio=TrackioConfig(enable=lc.trackio),
        peft=lc.peft,
    )


def install_publisher(channel: CheckpointChannel, keep: int = 5) -> None:
    """After LeRobot updates its ``last`` checkpoint link, publish that checkpoint to the actor."""

    def publish(checkpoint_dir: Path) -> None:
        step = int(checkpoint_dir.name)
        published = channel.publish(checkpoint_dir / "pretrained_model", step=step, keep=keep)
        if published is None:
            logger.warning(
                "learner: checkpoint step %d is quarantined in %s; not published", step, channel.root
            )
        else:
            logger.info("learner: published checkpoint step %d to %s", published.step, channel.root)

    after_last_checkpoint(publish)


def prepare_restart(cfg: DAggerConfig) -> None:
    """Make a restarted learner consistent with the checkpoint it resumes from.

    Without a checkpoint nothing was kept, so a stale output directory (which LeRobot refuses) is
    removed; with one, trace lines past its step (work the kill threw away) are dropped.
    """
    resume = resume_config(cfg)
    if resume is None:
        if cfg.learner_dir.exists():
            shutil.rmtree(cfg.learner_dir)
        cfg.learner_trace.unlink(missing_ok=True)
        return
    step = int(resume.resolve().parent.parent.name)
    if cfg.learner_trace.exists():
        kept = [
            line
            for line in cfg.learner_trace.read_text().splitlines()
            if line.strip() and _trace_step(line) is not None and _trace_step(line) <= step
        ]
        fsutil.write_text_beside(cfg.learner_trace, "".join(line + "\n" for line in kept), durable=True)


def _trace_step(line: str) -> int | None:
    try:
        return int(json.loads(line)["step"])
    except (ValueError, KeyError, TypeError):
        return None


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="LIFT online DAgger learner (see lift-dagger)")
    parser.add_argument("--config", required=True)
    args = parser.parse_args(argv)
    quiet_video_backend()
    cfg = DAggerConfig.load(args.config)
    torch.set_num_threads(cfg.threads())
    prepare_restart(cfg)
    install_publisher(CheckpointChannel(cfg.channel_root), keep=cfg.learner.keep_checkpoints)
    register_third_party_plugins()
    run(train_config(cfg))


if __name__ == "__main__":
    main()
