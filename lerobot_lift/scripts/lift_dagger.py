"""``lift-dagger --config run.json``: the online DAgger loop as two processes, with live progress.

    lift-dagger --config configs/dagger/lift.json --dry-run     # print the plan
    lift-dagger --config configs/dagger/lift.json               # run (resumes if the workdir has state)
    lift-dagger --config ... --set actor.max_online_samples=500 --set workdir=outputs/x
    lift-dagger --config configs/dagger/lift.json --tiny        # from zero: builds a tiny D_v and policy

The actor (rollouts, corrections, D_f) and the learner (lift-train on D_v + D_f, checkpoint pushes) are
separate processes that share only files (:mod:`lerobot_lift.online.dagger`). Either can be killed and
restarted on its own (``--only actor`` / ``--only learner``); the run continues where it was.

The dry run and the run refuse a config whose D_v or stage-one policy is missing, naming the path and the
command that makes it. ``--tiny`` needs neither: it collects a few D_v episodes (``lift-collect``'s
:func:`~lerobot_lift.scripts.lift_collect.collect`) and starts from an untrained tiny LIFT, both kept under
``<workdir>/tiny/``, with budgets of a minute's smoke run (``TINY_SETS``; ``--set`` still overrides them).
"""

import argparse
import json
import shutil
import sys
from pathlib import Path

from lerobot_lift.compat.video import quiet_video_backend
from lerobot_lift.online.config import DAggerConfig, DAggerConfigError, force_data_embodiment
from lerobot_lift.online.dagger import RESOLVED_CONFIG, WorkdirLockedError, plan, run, run_threads
from lerobot_lift.online.learner import resume_config
from lerobot_lift.online.status import finished
from lerobot_lift.threads import apply_threads

# --tiny: budgets of a smoke run (two DAgger rounds, two checkpoint pushes); --set overrides any of them.
TINY_SETS = [
    "learner.steps=20",
    "learner.batch_size=4",
    "learner.push_every=5",
    "actor.max_online_samples=60",
    "actor.samples_per_checkpoint=30",
    "actor.max_steps=30",
    "actor.max_rollouts=null",
]
TINY_EPISODES = 2  # per dataset


def tiny_inputs(cfg: DAggerConfig) -> list[str]:
    """``--set`` items pointing ``cfg`` at a tiny D_v, stage-one policy (and, offline, force data) under
    ``<workdir>/tiny/``."""
    base = cfg.root / "tiny"
    dv = {"repo_id": f"local/{cfg.task}_tiny_dv", "root": str(base / "dv")}
    sets = [f"offline={json.dumps(dv)}", f"initial_policy={base / 'stage1'}"]
    if cfg.offline_force_data is not None:  # named as the preset's, so that its embodiment is kept
        name = Path(cfg.offline_force_data.root or cfg.offline_force_data.repo_id).name
        force = {"repo_id": f"local/{cfg.task}_tiny_{name}", "root": str(base / name)}
        sets.append(f"offline_force_data={json.dumps(force)}")
    return sets


def _collect_tiny(cfg: DAggerConfig, root: Path, repo_id: str, embodiment: str, seed: int) -> None:
    """Scripted-expert episodes into ``root`` unless it holds some; a dataset half-written by a kill is redone."""
    from lerobot_lift.scripts.lift_collect import CollectConfig, collect

    info = root / "meta" / "info.json"
    if info.is_file() and json.loads(info.read_text()).get("total_episodes", 0) > 0:
        return
    shutil.rmtree(root, ignore_errors=True)
    print(f"lift-dagger --tiny: collecting {TINY_EPISODES} {embodiment} episodes into {root}", flush=True)
    collect(
        CollectConfig(
            task=cfg.task,
            embodiment=embodiment,
            num_episodes=TINY_EPISODES,
            root=str(root),
            repo_id=repo_id,
            seed=seed,
            image_size=cfg.square_image_size(),
            wrench_noise_std=float(cfg.env.get("wrench_noise_std", 0.05)),
            use_videos=False,
        )
    )


def build_tiny_inputs(cfg: DAggerConfig) -> None:
    """D_v (handheld), the offline force data if the preset has one (robot), and an untrained tiny LIFT
    normalised by D_v's stats, each unless it is there."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    _collect_tiny(cfg, Path(cfg.offline.root), cfg.offline.repo_id, "handheld", seed=0)
    if cfg.offline_force_data is not None:
        ref = cfg.offline_force_data
        _collect_tiny(cfg, Path(ref.root), ref.repo_id, force_data_embodiment(cfg), seed=100)
    out = Path(cfg.initial_policy)
    if not (out / "config.json").is_file():
        print(f"lift-dagger --tiny: an untrained tiny LIFT policy into {out}", flush=True)
        meta = LeRobotDatasetMetadata(cfg.offline.repo_id, root=cfg.offline.root)
        save_tiny_policy(out, meta, cfg.square_image_size())


def save_tiny_policy(out: Path, meta, image_size: int) -> None:
    """A fresh tiny LIFT made from ``meta``'s features, as ``lerobot-train`` makes one, with its processors."""
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_lift.policy.configuration_lift import LIFTConfig
    from lerobot_lift.policy.tiny import TINY_SETTINGS

    # Stage one's settings in the sim experiments: L = 0 (the sim acts synchronously), force scaled up.
    config = LIFTConfig(
        **{**TINY_SETTINGS, "image_resolution": (image_size, image_size)},
        latency_offset=0,
        force_scale=10.0,
        optimizer_lr=1e-3,
        push_to_hub=False,
    )
    policy = make_policy(config, ds_meta=meta)
    pre, post = make_pre_post_processors(config, dataset_stats=meta.stats)
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    for obj in (policy, pre, post):
        obj.save_pretrained(tmp)
    tmp.rename(out)  # whole or absent: a kill leaves no half-saved policy where the run looks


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
    parser.add_argument(
        "--tiny",
        action="store_true",
        help="run from zero at the tiny size: build a few D_v episodes and an untrained tiny policy "
        "under <workdir>/tiny/ (workdir: the preset's + '_tiny' unless set), with a smoke run's budgets",
    )
    args = parser.parse_args(argv)
    try:
        cfg = DAggerConfig.load(args.config, args.set)
        if args.tiny:
            sets = list(TINY_SETS)
            if not any(item.startswith("workdir=") for item in args.set):
                sets.append(f"workdir={cfg.workdir.rstrip('/')}_tiny")  # the preset's real run stays apart
            sets += tiny_inputs(DAggerConfig.load(args.config, [*sets, *args.set]))
            cfg = DAggerConfig.load(args.config, [*sets, *args.set])  # the user's --set still wins
            cfg.square_image_size()
    except DAggerConfigError as e:
        parser.error(str(e))  # exits 2 before anything is started or written, also under --dry-run
    config_path = cfg.root / RESOLVED_CONFIG
    if not args.tiny:
        missing = cfg.missing_inputs(resumes=resume_config(cfg) is not None)
        if missing:  # before anything is started or written
            for line in missing:
                print(f"lift-dagger: {line}", file=sys.stderr)
            print(
                "lift-dagger: examples/reproduce_sim.py makes these at the presets' paths; or run from zero "
                f"at the tiny size: lift-dagger --config {args.config} --tiny",
                file=sys.stderr,
            )
            sys.exit(2)
    if args.dry_run:
        print(plan(cfg, config_path))
        if cfg.mode == "online" and (Path(cfg.initial_policy) / "config.json").is_file():
            from lerobot_lift.rollout.actor import command

            try:
                print(f"  the actor, as the lerobot-rollout command it runs in process:\n    {command(cfg)}")
            except DAggerConfigError as e:
                print(f"  the actor cannot run this config: {e}")
        if args.tiny:
            print(
                f"  --tiny: D_v ({TINY_EPISODES} scripted episodes) and an untrained tiny LIFT are made at the "
                "paths above where missing"
            )
        return
    done = finished(cfg) if args.only is None else None
    if done:  # a rerun of a finished run (a --tiny one included) starts nothing
        print(
            f"lift-dagger: the run in {cfg.root} is done ({done}). More learner steps on this D_f: raise "
            f"learner.steps and run with --only learner; a new run: another workdir (--set workdir=...)"
        )
        return
    quiet_video_backend()  # detected once here; the learner and the actor inherit the answer
    threads = apply_threads(run_threads(cfg, args.only))  # this process's (its evaluation), each child's
    if args.tiny:
        build_tiny_inputs(cfg)
    try:
        code = run(cfg, config_path, args.only, args.interval, threads)
    except WorkdirLockedError as e:
        print(f"lift-dagger: {e}", file=sys.stderr)
        code = 3
    sys.exit(code)


if __name__ == "__main__":
    main()
