"""The lift env on LeRobot's env server: ``lerobot-env-server`` configs made from :class:`LIFTEnvConfig`.

LeRobot's env server runs the lift tasks through its gym integration (the sim is a gymnasium env that importing
``lerobot_lift`` registers), so its config is the env config's own ``sim_settings()``: what a client's
``--env.type=lift`` options describe is what the server runs, and LeRobot's client checks the two agree.
One server serves one task::

    python -m lerobot_lift.sim.server_config --task=book_insertion --out=book.yaml [--image_size=96 ...]
    lerobot-env-server --config_path=book.yaml                       # or configs/env/server/book_insertion.yaml
    lerobot-eval --env.type=lift --env.task=book_insertion --env.server.endpoint=tcp/127.0.0.1:7448 ...

Any other ``LIFTEnvConfig`` field is a ``--<field>=<value>`` option here, and must be given the same on the
client's ``--env.*`` (LeRobot refuses a server whose simulator differs, and warns where only options do).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import draccus
import yaml

from lerobot_lift.sim.lerobot_env import LIFTEnvConfig

DEPLOYMENT = "lift"  # LeRobot's client looks a server up under the env type unless told otherwise
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7448"  # LeRobot's default


def server_config(
    env: LIFTEnvConfig, deployment: str = DEPLOYMENT, endpoint: str = DEFAULT_ENDPOINT
) -> dict[str, Any]:
    """The ``lerobot-env-server`` config (its YAML, as a dict) that serves ``env``'s task."""
    return {
        "sim": env.sim_settings(),
        "deployment": deployment,
        "zenoh": {"listen_endpoints": [endpoint]},
    }


def dump(config: dict[str, Any]) -> str:
    return yaml.safe_dump(config, sort_keys=False)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", required=True, help="towel_fold, book_insertion or hanoi_ring")
    parser.add_argument("--deployment", default=DEPLOYMENT)
    parser.add_argument("--endpoint", default=DEFAULT_ENDPOINT, help="where the server listens")
    parser.add_argument("--out", help="the YAML to write (default: print it)")
    args, env_args = parser.parse_known_args(argv)
    env = draccus.parse(LIFTEnvConfig, args=[f"--task={args.task}", *env_args])
    text = dump(server_config(env, args.deployment, args.endpoint))
    if args.out:
        Path(args.out).write_text(text)
        print(f"server_config: wrote {args.out}; serve it with: lerobot-env-server --config_path={args.out}")
    else:
        print(text, end="")


if __name__ == "__main__":
    main()
