"""``lift-dagger``'s actor: LeRobot's ``lerobot-rollout`` with ``lift_dagger`` on its sim robot.

The run config (:class:`~lerobot_lift.online.config.DAggerConfig`) becomes the ``RolloutConfig`` of

    lerobot-rollout --strategy.type=lift_dagger --strategy.input_device=teleop \\
        --robot.type=sim --robot.env.type=lift --robot.env.task=<task> --teleop.type=lift_sim_operator \\
        --policy.path=<initial_policy> --fps=10 ...

and runs through LeRobot's own rollout entry point (:func:`lerobot.scripts.lerobot_rollout.rollout`): its
context, its signal handling (a first SIGINT or SIGTERM stops the loop after saving the open correction, a
second exits), its logging. :func:`command` prints the same run as that command line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import shlex
from pathlib import Path
from typing import Any

import draccus
from lerobot.configs import PreTrainedConfig
from lerobot.inference import SyncInferenceConfig
from lerobot.robots.sim_robot import SimRobotConfig
from lerobot.rollout.configs import RolloutConfig

from lerobot_lift.compat.video import quiet_video_backend
from lerobot_lift.online.config import DAggerConfig, DAggerConfigError
from lerobot_lift.policy.configuration_lift import with_overrides
from lerobot_lift.rollout.sim_operator import LIFTSimOperatorConfig
from lerobot_lift.rollout.strategy import LIFTDAggerStrategyConfig
from lerobot_lift.sim.lerobot_env import LIFTEnvConfig
from lerobot_lift.sim.scene import CONTROL_HZ
from lerobot_lift.sim.tasks import TASKS
from lerobot_lift.threads import pin_threads

logger = logging.getLogger(__name__)

ROBOT_ID = "lift_sim"
# LIFTEnv keyword -> the lift env type's field (--robot.env.<field>), where the names differ.
_ENV_FIELDS = {"max_episode_steps": "episode_length"}


def env_config(cfg: DAggerConfig) -> LIFTEnvConfig:
    """The sim robot's env (``--robot.env.*``) from the run's ``env`` (LIFTEnv keywords) and actor settings."""
    fields = {f.name for f in dataclasses.fields(LIFTEnvConfig)} - {"features", "features_map", "server"}
    values: dict[str, Any] = {"task": cfg.task}
    for key, value in cfg.env.items():
        name = _ENV_FIELDS.get(key, key)
        if name not in fields:
            raise DAggerConfigError(
                f"env.{key} is not an option of the sim robot's env (--robot.env.<field> of the lift env type: "
                f"{sorted(fields - {'task', 'fps'})})"
            )
        if name == "image_size":
            height, width = cfg.image_hw()
            if height != width:
                raise DAggerConfigError(
                    f"env.image_size is {height}x{width}; the sim robot's camera (--robot.env.image_size) is square"
                )
            value = height
        elif name == "cameras" and not isinstance(value, str):
            value = ",".join(value)
        values[name] = value
    if cfg.actor.max_steps is not None:
        values["episode_length"] = cfg.actor.max_steps
    return LIFTEnvConfig(**values)


def strategy_config(cfg: DAggerConfig) -> LIFTDAggerStrategyConfig:
    a = cfg.actor
    return LIFTDAggerStrategyConfig(
        input_device="teleop",
        smooth_handover=False,
        online_root=str(cfg.online_root),
        online_repo_id=cfg.online_repo_id,
        use_videos=False,
        channel_root=str(cfg.channel_root),
        log_dir=str(cfg.actor_dir),
        max_online_samples=a.max_online_samples,
        max_rollouts=a.max_rollouts,
        seed=a.seed,
        first_checkpoint_timeout_s=a.first_checkpoint_timeout_s,
        samples_per_checkpoint=a.samples_per_checkpoint,
        film_every=a.film_every,
        trackio_name=cfg.name if a.trackio else None,
    )


def _rollout_settings(cfg: DAggerConfig) -> dict:
    """Every ``RolloutConfig`` field of the actor but the policy (which needs the checkpoint read)."""
    env = env_config(cfg)
    calibration = cfg.actor_dir / "calibration"  # LeRobot's devices want one; the sim needs none
    return {
        "robot": SimRobotConfig(env=env, id=ROBOT_ID, calibration_dir=calibration),
        "teleop": LIFTSimOperatorConfig(
            corrector=cfg.actor.corrector, id=ROBOT_ID, calibration_dir=calibration
        ),
        "strategy": strategy_config(cfg),
        "inference": SyncInferenceConfig(),
        "fps": CONTROL_HZ,
        "task": env.instruction or TASKS[cfg.task].description,
        "device": cfg.device,
        "play_sounds": False,
        "return_to_initial_position": False,
        "status_interval_s": 0.0,
    }


def rollout_config(cfg: DAggerConfig) -> RolloutConfig:
    """The ``lerobot-rollout`` run of the actor of ``cfg``."""
    policy = with_overrides(PreTrainedConfig.from_pretrained(cfg.initial_policy), dict(cfg.policy_overrides))
    policy.pretrained_path = cfg.initial_policy
    return RolloutConfig(policy=policy, **_rollout_settings(cfg))


def command(cfg: DAggerConfig) -> str:
    """The actor as the ``lerobot-rollout`` command line a user would type (``--policy.*`` overrides included)."""
    rc = _rollout_settings(cfg)  # the checkpoint is named, not read: a dry run prints it before any exists
    args = ["lerobot-rollout"]
    for prefix in ("strategy", "robot", "teleop"):
        args += _flags(prefix, rc[prefix])
    args.append(f"--policy.path={cfg.initial_policy}")
    args += [f"--policy.{k}={_value(v)}" for k, v in sorted(cfg.policy_overrides.items())]
    args += [
        f"--fps={rc['fps']:g}",
        f"--task={rc['task']}",
        f"--device={rc['device']}",
        "--play_sounds=false",
    ]
    args += ["--return_to_initial_position=false", f"--status_interval_s={rc['status_interval_s']:g}"]
    return " ".join(shlex.quote(a) for a in args)


def _flags(prefix: str, obj: Any) -> list[str]:
    """``--prefix.field=value`` for every field that differs from its default (nested dataclasses flattened)."""
    out = [f"--{prefix}.type={obj.type}"] if isinstance(obj, draccus.ChoiceRegistry) else []
    for f in dataclasses.fields(obj):
        if f.name in ("features", "features_map") or not f.init:
            continue
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            out += _flags(f"{prefix}.{f.name}", value)
            continue
        default = f.default if f.default is not dataclasses.MISSING else None
        if f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        if value != default:
            out.append(f"--{prefix}.{f.name}={_value(value)}")
    return out


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (list, tuple, dict)):
        return json.dumps(value)
    return str(value)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="LIFT online DAgger actor (see lift-dagger)")
    parser.add_argument("--config", required=True)
    args = parser.parse_args(argv)
    quiet_video_backend()
    cfg = DAggerConfig.load(args.config)
    # The config's torch_threads if set, else the share lift-dagger gave this process (OMP_NUM_THREADS).
    pin_threads(cfg.torch_threads, explicit_name="torch_threads")
    from lerobot.scripts.lerobot_rollout import rollout

    rc = rollout_config(cfg)
    Path(cfg.actor_dir).mkdir(parents=True, exist_ok=True)
    logger.info("actor: %s", command(cfg))
    rollout(rc)


if __name__ == "__main__":
    main()
