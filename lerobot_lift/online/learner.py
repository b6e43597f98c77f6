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

from lerobot.configs import DatasetConfig, PreTrainedConfig, TrackioConfig
from lerobot.configs.train import TRAIN_CONFIG_NAME
from lerobot.utils.constants import LAST_CHECKPOINT_LINK, TRAINING_STEP
from lerobot.utils.import_utils import register_third_party_plugins
from safetensors import SafetensorError, safe_open

from lerobot_lift.compat.train_loop import after_last_checkpoint
from lerobot_lift.compat.video import quiet_video_backend
from lerobot_lift.data import fsutil
from lerobot_lift.online.checkpoints import CheckpointChannel
from lerobot_lift.online.config import DAggerConfig
from lerobot_lift.online.training import LIFTTrainPipelineConfig, OnlineDatasetConfig, run
from lerobot_lift.policy.configuration_lift import with_overrides
from lerobot_lift.threads import pin_threads

logger = logging.getLogger(__name__)


def resume_config(cfg: DAggerConfig) -> Path | None:
    """The learner's own last LeRobot checkpoint config, if a previous run left one: ``last``'s, or where that
    link is missing (a kill between LeRobot's checkpoint write and its link update) the newest whole one."""
    path = cfg.learner_dir / "checkpoints" / LAST_CHECKPOINT_LINK / "pretrained_model" / TRAIN_CONFIG_NAME
    if path.exists():
        return path
    whole = whole_checkpoints(cfg)
    return whole[-1] / "pretrained_model" / TRAIN_CONFIG_NAME if whole else None


def whole_checkpoints(cfg: DAggerConfig) -> list[Path]:
    """The learner's checkpoint directories that LeRobot finished writing, oldest first: the train config,
    readable weights and the training state's step file (written last)."""
    found = []
    for path in sorted((cfg.learner_dir / "checkpoints").glob("[0-9]*")):
        if path.is_symlink() or not path.is_dir() or not path.name.isdigit():
            continue
        model = path / "pretrained_model"
        try:
            json.loads((model / TRAIN_CONFIG_NAME).read_text())
            json.loads((path / "training_state" / TRAINING_STEP).read_text())
            weights = next(
                f for f in (model / "model.safetensors", model / "adapter_model.safetensors") if f.is_file()
            )
            with safe_open(str(weights), framework="pt"):
                pass
        except (OSError, ValueError, StopIteration, SafetensorError):
            continue
        found.append(path)
    return found


def policy_config(path: str | Path, overrides: Mapping[str, Any]) -> PreTrainedConfig:
    """A checkpoint's policy config with ``overrides`` applied and checked, as ``--policy.<field>=...`` would be."""
    updated = with_overrides(PreTrainedConfig.from_pretrained(path), overrides)
    updated.pretrained_path = Path(path)
    return updated


def train_config(cfg: DAggerConfig) -> LIFTTrainPipelineConfig:
    """This run's ``lift-train`` config: LeRobot's resume of the learner's own last checkpoint if there is
    one, else a fresh start from the stage-one policy on D_v mixed with :meth:`DAggerConfig.second_dataset`."""
    lc = cfg.learner
    resume = resume_config(cfg)
    if resume is not None:
        train = LIFTTrainPipelineConfig.from_pretrained(resume)
        train.resume = True
        train.steps = lc.steps
        train.checkpoint_path = resume.parent.parent  # what LeRobot resolves --config_path=<resume> to
        return train
    overrides = {**cfg.policy_overrides, **lc.policy_overrides, "device": cfg.device, "push_to_hub": False}
    second = cfg.second_dataset()
    return LIFTTrainPipelineConfig(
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


def prepare_restart(cfg: DAggerConfig, channel: CheckpointChannel | None = None) -> None:
    """Make a restarted learner consistent with the checkpoint it resumes from, saying what it did.

    - no whole checkpoint: nothing was kept, so a stale output directory (which LeRobot refuses) and the
      trace are removed, and the learner starts at step 0;
    - ``last`` missing (a kill between LeRobot's checkpoint write and its link update): it is pointed at the
      newest whole checkpoint, and a half-written newer one is removed;
    - trace lines past the resumed step (work the kill threw away) are dropped;
    - the resumed checkpoint is published again if the channel lacks it (a kill mid-publish), so the actor
      does not wait for the next push.
    """
    checkpoints = cfg.learner_dir / "checkpoints"
    link = checkpoints / LAST_CHECKPOINT_LINK
    whole = whole_checkpoints(cfg)
    if not link.exists() and whole:
        newest = whole[-1]
        if link.is_symlink():
            link.unlink()
        link.symlink_to(newest.name)
        logger.warning(
            "learner: its checkpoint link %s was missing (killed between a checkpoint and its link); resuming "
            "from the newest whole checkpoint, step %d",
            link,
            int(newest.name),
        )
    resume = resume_config(cfg)
    if resume is None:
        if cfg.learner_dir.exists() or cfg.learner_trace.exists():
            logger.warning(
                "learner: no whole checkpoint in %s; starting from step 0 (its output and trace removed)",
                checkpoints,
            )
        if cfg.learner_dir.exists():
            shutil.rmtree(cfg.learner_dir)
        cfg.learner_trace.unlink(missing_ok=True)
        return
    resumed = resume.resolve().parent.parent
    step = int(resumed.name)
    for path in checkpoints.glob("[0-9]*"):
        if path.name.isdigit() and int(path.name) > step and not path.is_symlink():
            logger.warning("learner: removing %s, a checkpoint LeRobot did not finish writing", path)
            shutil.rmtree(path, ignore_errors=True)
    if cfg.learner_trace.exists():
        kept = [
            line
            for line in cfg.learner_trace.read_text().splitlines()
            if line.strip() and _trace_step(line) is not None and _trace_step(line) <= step
        ]
        fsutil.write_text_beside(cfg.learner_trace, "".join(line + "\n" for line in kept), durable=True)
    latest = channel.latest() if channel is not None else None
    if (
        channel is not None
        and (latest is None or latest.step < step)
        and channel.publish(resumed / "pretrained_model", step, keep=cfg.learner.keep_checkpoints)
    ):
        logger.warning("learner: republished step %d, which the channel lacked (a kill mid-publish)", step)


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
    # The config's torch_threads if set, else the share lift-dagger gave this process (OMP_NUM_THREADS).
    pin_threads(cfg.torch_threads, explicit_name="torch_threads")
    channel = CheckpointChannel(cfg.channel_root)
    prepare_restart(cfg, channel)
    install_publisher(channel, keep=cfg.learner.keep_checkpoints)
    register_third_party_plugins()
    run(train_config(cfg))


if __name__ == "__main__":
    main()
