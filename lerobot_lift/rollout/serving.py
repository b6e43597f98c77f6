"""A LIFT policy behind LeRobot's policy server, for the sim robot or a robot: the server's config.

``lerobot-policy-server`` needs the observations and action it serves spelled out (``--features``,
``--action_feature``) exactly as the robot client reports them. For LeRobot's sim robot of the lift env they
are its descriptor's: the wrist camera, ``observation.state`` with the arm's 7 components and the wrench's 6,
and the 7 end-effector delta commands, under the semantics ``lift-delta-v1`` at 10 Hz::

    python -m lerobot_lift.rollout.serving --task=book_insertion --image_size=64 \\
        --policy_path=outputs/.../pretrained_model --listen=tcp/0.0.0.0:7447 > server.yaml
    lerobot-policy-server --config_path=server.yaml
    lerobot-rollout --strategy.type=lift_dagger ... --robot.type=sim --robot.env.type=lift \\
        --inference.type=remote --inference.endpoint=tcp/<server>:7447 --inference.deployment=lift \\
        --inference.semantics=lift-delta-v1 --inference.chunk_merge=append

A reactive LIFT is served one refreshed action per request (``LIFTPolicy.chunk_inference_spec``), so the
client must append each reply (``--inference.chunk_merge=append``), not align it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from typing import Any

DEPLOYMENT = "lift"


def _spec(feature: Any) -> dict[str, Any]:
    spec = dataclasses.asdict(feature)
    spec["shape"] = list(spec["shape"])
    spec["names"] = list(spec["names"])
    return spec


def sim_server_config(
    task: str,
    policy_path: str,
    listen: str,
    *,
    image_size: int = 64,
    device: str = "cpu",
    deployment: str = DEPLOYMENT,
    idle_timeout_s: float = 10.0,
    action_deadline_s: float = 5.0,
    warmup_calls: int = 2,
) -> dict[str, Any]:
    """``lerobot-policy-server``'s config (as its ``--config_path`` file) serving ``policy_path`` to the sim
    robot of the lift env's ``task``: the features and action of its descriptor, built without a simulator."""
    from lerobot.envs.factory import make_task_env

    from lerobot_lift.sim.lerobot_env import LIFTEnvConfig

    env = make_task_env(LIFTEnvConfig(task=task, image_size=image_size), None, None)
    try:
        descriptor = env.descriptor
    finally:
        env.close()
    return {
        "deployment": deployment,
        "semantics": descriptor.semantics,
        "robot_type": descriptor.robot_type,
        "model": {"repo_or_path": str(policy_path), "device": device},
        "execution": {
            "supported_modes": ["chunk"],
            "action_fps": descriptor.fps,
            "idle_timeout_s": idle_timeout_s,
            "action_deadline_s": action_deadline_s,
            "warmup_calls": warmup_calls,
        },
        "zenoh": {"listen_endpoints": [listen]},
        "features": [_spec(f) for f in descriptor.features],
        "action_feature": _spec(descriptor.action_feature),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description="lerobot-policy-server's config for LIFT on the lift sim robot"
    )
    parser.add_argument("--task", required=True)
    parser.add_argument("--policy_path", required=True)
    parser.add_argument("--listen", default="tcp/127.0.0.1:7447")
    parser.add_argument("--image_size", type=int, default=64)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    config = sim_server_config(
        args.task, args.policy_path, args.listen, image_size=args.image_size, device=args.device
    )
    print(json.dumps(config, indent=1))  # YAML is a superset of JSON: draccus reads it as --config_path


if __name__ == "__main__":
    main()
