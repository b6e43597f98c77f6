"""The DAgger learner process: ``lift-train`` (LeRobot's training loop) on D_v + the growing D_f.

It polls D_f for new episodes at every step (``--sampler.refresh_every=1``) and publishes a checkpoint to
the actor's channel every ``push_every`` steps: LeRobot saves a checkpoint at ``save_freq`` and then
points its ``last`` link at it (``update_last_checkpoint``); the one hook added here
(:func:`lerobot_lift.compat.train_loop.after_last_checkpoint`) publishes that checkpoint to the
:class:`~lerobot_lift.online.checkpoints.CheckpointChannel` right after. LeRobot's trackio logging is off
unless ``learner.trackio`` is set.

Restarting resumes LeRobot's own checkpoint (``--resume``): optimiser, scheduler, step and the sampler's
position continue. Multi-GPU: ``accelerate launch ... -m lerobot_lift.online.learner --config ...``
(``lift-dagger`` does this when ``learner.accelerate_args`` is set); only the main process publishes.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
from pathlib import Path

from lerobot_lift.online.checkpoints import CheckpointChannel
from lerobot_lift.online.config import DAggerConfig

logger = logging.getLogger(__name__)


def resume_config(cfg: DAggerConfig) -> Path | None:
    """The learner's own last LeRobot checkpoint config, if a previous run left one."""
    path = cfg.learner_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    return path if path.exists() else None


def _cli_value(value) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(str(v) for v in value) + "]"
    return str(value)


def learner_args(cfg: DAggerConfig) -> list[str]:
    """``lift-train`` arguments for this run (a resume when a previous learner left a checkpoint)."""
    lc = cfg.learner
    resume = resume_config(cfg)
    if resume is not None:
        return [f"--config_path={resume}", "--resume=true", f"--steps={lc.steps}"]
    args = [
        f"--policy.path={cfg.initial_policy}",
        "--policy.push_to_hub=false",
        f"--policy.device={cfg.device}",
        *(f"--policy.{k}={_cli_value(v)}" for k, v in cfg.policy_overrides.items()),
        f"--dataset.repo_id={cfg.offline.repo_id}",
        *([f"--dataset.root={cfg.offline.root}"] if cfg.offline.root else []),
        "--dataset.video_backend=pyav",
        *_mix_args(cfg),
        f"--steps={lc.steps}",
        f"--batch_size={lc.batch_size}",
        f"--save_freq={lc.push_every}",
        f"--num_workers={lc.num_workers}",
        f"--seed={lc.seed}",
        f"--output_dir={cfg.learner_dir}",
        "--log_freq=10",
        f"--trackio.enable={_cli_value(lc.trackio)}",
        *lc.extra_args,
    ]
    return args


def _mix_args(cfg: DAggerConfig) -> list[str]:
    second = cfg.second_dataset()
    if second is None:  # D_v alone (the offline handheld baseline)
        return []
    lc = cfg.learner
    return [
        f"--online.repo_id={second.repo_id}",
        f"--online.root={second.root}",
        f"--sampler.kind={lc.sampler}",
        f"--sampler.online_ratio={lc.online_ratio}",
        "--sampler.refresh_every=1",
        f"--sampler.trace_path={cfg.learner_trace}",
    ]


def install_publisher(channel: CheckpointChannel, keep: int = 5) -> None:
    """After LeRobot updates its ``last`` checkpoint link, publish that checkpoint to the actor."""
    from lerobot_lift.compat.train_loop import after_last_checkpoint

    def publish(checkpoint_dir: Path) -> None:
        published = channel.publish(
            checkpoint_dir / "pretrained_model", step=int(checkpoint_dir.name), keep=keep
        )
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
        cfg.learner_trace.write_text("".join(line + "\n" for line in kept))


def _trace_step(line: str) -> int | None:
    try:
        return int(json.loads(line)["step"])
    except (ValueError, KeyError, TypeError):
        return None


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="LIFT online DAgger learner (see lift-dagger)")
    parser.add_argument("--config", required=True)
    args = parser.parse_args(argv)
    cfg = DAggerConfig.load(args.config)
    import torch

    torch.set_num_threads(cfg.threads())
    prepare_restart(cfg)
    install_publisher(CheckpointChannel(cfg.channel_root), keep=cfg.learner.keep_checkpoints)
    from lerobot.configs import parser
    from lerobot.utils.import_utils import register_third_party_plugins

    from lerobot_lift.online.training import LiftTrainPipelineConfig, run

    @parser.wrap()
    def train(train_cfg: LiftTrainPipelineConfig) -> None:
        run(train_cfg)

    sys.argv = ["lift-train", *learner_args(cfg)]
    register_third_party_plugins()
    train()


if __name__ == "__main__":
    main()
