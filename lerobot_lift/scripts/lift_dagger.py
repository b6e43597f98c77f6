"""``lift-dagger --config run.json``: the online DAgger loop as two processes, with live progress.

    lift-dagger --config configs/dagger/lift.json --dry-run     # print the plan
    lift-dagger --config configs/dagger/lift.json               # run (resumes if the workdir has state)
    lift-dagger --config ... --set actor.max_online_samples=500 --set workdir=outputs/x

The actor (rollouts, corrections, D_f) and the learner (lift-train on D_v + D_f, checkpoint pushes) are
separate processes that share only files (:mod:`lerobot_lift.online.dagger`). Either can be killed and
restarted on its own (``--only actor`` / ``--only learner``); the run continues where it was.
"""

import argparse
import sys

from lerobot_lift.compat.video import quiet_video_backend
from lerobot_lift.online.config import DAggerConfig, DAggerConfigError
from lerobot_lift.online.dagger import RESOLVED_CONFIG, WorkdirLockedError, plan, run


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--config", required=True, help="a DAgger run config (JSON), e.g. configs/dagger/lift.json"
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config field, e.g. learner.steps=80 (draccus syntax; JSON values allowed)",
    )
    parser.add_argument("--dry-run", action="store_true", help="print the plan and exit")
    parser.add_argument("--only", choices=["actor", "learner"], help="(re)start one process only")
    parser.add_argument("--interval", type=float, default=5.0, help="seconds between progress lines")
    args = parser.parse_args(argv)
    try:
        cfg = DAggerConfig.load(args.config, args.set)
    except DAggerConfigError as e:
        parser.error(str(e))  # exits 2 before anything is started or written, also under --dry-run
    config_path = cfg.root / RESOLVED_CONFIG
    if args.dry_run:
        print(plan(cfg, config_path))
        return
    quiet_video_backend()  # detected once here; the learner and the actor inherit the answer
    try:
        code = run(cfg, config_path, args.only, args.interval)
    except WorkdirLockedError as e:
        print(f"lift-dagger: {e}", file=sys.stderr)
        code = 3
    sys.exit(code)


if __name__ == "__main__":
    main()
