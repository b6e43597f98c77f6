"""Sim DAgger through ``lift_dagger`` on LeRobot's sim robot, against the direct env loop it replaced.

Both collect D_f with the same tiny LIFT (an untrained stage one at the preset's image size), the same
corrector rules and the same seeds, run in alternation (direct, strategy, direct, ...) with a fresh D_f each
time, so load and drift hit both alike. The direct loop is the project's former actor: per step the policy
proposes, the scripted corrector may take over, corrections are written by ``ForceEpisodeRecorder``. Only the
collection loop is timed (not loading the policy or building LeRobot's rollout context). Printed: online
samples (D_f frames) per minute of each, and their ratio (goal: the strategy >= 0.8x the direct loop).

Run::

    MUJOCO_GL=egl python benchmarks/dagger_actor.py                 # book, 64 px, 3 rounds
    python benchmarks/dagger_actor.py --task hanoi_ring --rounds 2 --rollouts 3
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch
from _common import device_name, print_table, save_results, setup_threads


def stage_one(root: Path, task: str, image_size: int) -> tuple[Path, Path]:
    """D_v (2 scripted handheld episodes) and an untrained tiny LIFT normalised by its stats."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    from lerobot_lift.scripts.lift_collect import CollectConfig, collect
    from lerobot_lift.scripts.lift_dagger import save_tiny_policy

    dv = root / "dv"
    collect(
        CollectConfig(
            task=task,
            embodiment="handheld",
            num_episodes=2,
            root=str(dv),
            repo_id="local/dv",
            image_size=image_size,
            use_videos=False,
        )
    )
    policy = root / "stage1"
    save_tiny_policy(policy, LeRobotDatasetMetadata("local/dv", root=dv), image_size)
    return dv, policy


def run_direct(cfg, policy_dir: Path) -> tuple[int, float]:
    """The former actor's loop on the env; (D_f frames, seconds of the loop)."""
    from lerobot_lift.data.frames import dataset_frame
    from lerobot_lift.data.recorder import ForceEpisodeRecorder
    from lerobot_lift.online.bundle import PolicyBundle
    from lerobot_lift.online.corrector import ScriptedCorrector
    from lerobot_lift.online.dagger import ensure_online_dataset
    from lerobot_lift.sim import make_env
    from lerobot_lift.sim.experts import make_expert

    ensure_online_dataset(cfg)
    bundle = PolicyBundle.load(policy_dir, 0)
    env = make_env(cfg.task, **cfg.env, max_episode_steps=cfg.actor.max_steps)
    corrector = ScriptedCorrector(
        make_expert(env), cfg.actor.corrector, safety_threshold=env.unwrapped.safety_wrench_threshold
    )
    recorder = ForceEpisodeRecorder.open(cfg.online_root)
    text = env.unwrapped.task_description
    start = time.perf_counter()
    for r in range(cfg.actor.max_rollouts):
        bundle.policy.reset()
        corrector.reset()
        obs, info = env.reset(seed=cfg.actor.seed + r)
        in_segment, segment = False, 0
        while True:
            proposal = bundle.act(obs, text)
            decision = corrector.step(env, obs, proposal, info)
            if decision.take_over:
                recorder.add_frame(
                    dataset_frame(obs, decision.action, text, has_force=True, intervention=True)
                )
                in_segment, action = True, decision.action
            else:
                if in_segment:
                    recorder.save_episode({"rollout": r, "segment": segment, "reason": "handback"})
                    segment += 1
                    in_segment = False
                    bundle.policy.reset()
                action = proposal
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        if in_segment:
            recorder.save_episode({"rollout": r, "segment": segment, "reason": info.get("reason")})
    seconds = time.perf_counter() - start
    frames = int(recorder.meta.total_frames)
    recorder.finalize()
    env.close()
    return frames, seconds


def run_strategy(cfg) -> tuple[int, float]:
    """``lift_dagger`` on LeRobot's sim robot, as lift-dagger's actor runs it; (D_f frames, seconds of run())."""
    from lerobot.rollout import build_rollout_context, create_strategy

    from lerobot_lift.online.dagger import ensure_online_dataset
    from lerobot_lift.rollout.actor import rollout_config

    ensure_online_dataset(cfg)
    rc = rollout_config(cfg)
    ctx = build_rollout_context(rc, threading.Event())
    strategy = create_strategy(rc.strategy)
    try:
        strategy.setup(ctx)
        start = time.perf_counter()
        strategy.run(ctx)
        seconds = time.perf_counter() - start
    finally:
        strategy.teardown(ctx)
    return int(strategy.dataset.recorder.meta.total_frames), seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="book_insertion")
    parser.add_argument("--image_size", type=int, default=64)
    parser.add_argument("--rollouts", type=int, default=4)
    parser.add_argument("--max_steps", type=int, default=60)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    setup_threads(args.threads)
    from lerobot_lift.online.config import DAggerConfig

    root = Path(tempfile.mkdtemp(prefix="dagger_actor_bench_"))
    dv, policy = stage_one(root, args.task, args.image_size)
    rates: dict[str, list[float]] = {"direct loop": [], "lift_dagger (sim robot)": []}
    frames: dict[str, list[int]] = {k: [] for k in rates}
    for k in range(args.rounds):
        for name in rates:
            cfg = DAggerConfig.from_dict(
                {
                    "name": "bench",
                    "task": args.task,
                    "workdir": str(root / f"{k}_{name.split()[0]}"),
                    "offline": {"repo_id": "local/dv", "root": str(dv)},
                    "initial_policy": str(policy),
                    "env": {"image_size": args.image_size},
                    "actor": {
                        "max_rollouts": args.rollouts,
                        "max_steps": args.max_steps,
                        "max_online_samples": None,
                        "seed": 1000,
                    },
                }
            )
            torch.manual_seed(0)
            n, seconds = run_direct(cfg, policy) if name == "direct loop" else run_strategy(cfg)
            rates[name].append(60 * n / seconds)
            frames[name].append(n)
            print(f"round {k + 1}/{args.rounds} {name}: {n} samples in {seconds:.1f} s", flush=True)
    median = {name: statistics.median(r) for name, r in rates.items()}
    ratio = median["lift_dagger (sim robot)"] / median["direct loop"]
    rows = [
        (name, f"{median[name]:.0f} online samples / min (rounds: {', '.join(f'{r:.0f}' for r in rs)})")
        for name, rs in rates.items()
    ]
    rows.append(("strategy / direct loop", f"{ratio:.2f}x (goal >= 0.8x)"))
    rows.append(("same samples both ways", str(frames["direct loop"] == frames["lift_dagger (sim robot)"])))
    print_table(f"sim DAgger, {args.task}, {args.image_size} px, {device_name()}", rows)
    path = save_results(
        "dagger_actor",
        {
            "task": args.task,
            "image_size": args.image_size,
            "rollouts": args.rollouts,
            "max_steps": args.max_steps,
            "device": device_name(),
            "samples_per_minute": rates,
            "frames": frames,
            "median": median,
            "ratio": ratio,
            "load_average": os.getloadavg(),
        },
    )
    print(f"-> {path}")


if __name__ == "__main__":
    main()
