"""Speed of the lift sim on one CPU core, as ratios.

* **Real-time factor** (RTF) of policy-rate steps with wrist rendering: simulated seconds per wall second, while the
  scripted expert's (pre-recorded) actions drive the task through its contacts. Goals: >= 20x for book_insertion
  and hanoi_ring, >= 2x for towel_fold.
* **Env overhead** over raw ``mj_step`` for the same physics: each control step runs once through
  ``env.step`` (no rendering) and once as 50 bare ``mj_step`` calls from the identical saved state; the median
  per-step ratio is reported. Goal: <= 1.3x for the rigid tasks.

Run::

    MUJOCO_GL=egl python benchmarks/sim_speed.py            # all tasks, wrist 64 and 224 px
    python benchmarks/sim_speed.py --tasks hanoi_ring --steps 50 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

# One core, including Mesa's software rasteriser threads; set before anything loads GL.
os.environ.setdefault("LP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from lerobot_lift.data.fsutil import write_text_beside
from lerobot_lift.sim.env import LIFTEnv
from lerobot_lift.sim.experts import make_expert
from lerobot_lift.sim.registration import TASK_NAMES

STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


def expert_actions(task: str, steps: int, seed: int) -> list[np.ndarray]:
    """The expert's actions for one episode (replayed from the start when it ends early)."""
    env = LIFTEnv(task, obs_type="state")
    expert = make_expert(task)
    env.reset(seed=seed)
    expert.reset()
    actions = []
    while len(actions) < steps:
        action = expert.act(env)
        actions.append(action)
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset(seed=seed)
            expert.reset()
    env.close()
    return actions


def rtf_with_rendering(task: str, actions: list[np.ndarray], image_size: int, seed: int) -> float:
    env = LIFTEnv(task, image_size=image_size, cameras=("wrist",))
    env.reset(seed=seed)
    wall = 0.0
    for action in actions:
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        wall += time.perf_counter() - start
        if terminated or truncated:
            env.reset(seed=seed)
    env.close()
    return len(actions) / 10.0 / wall


def env_overhead(task: str, actions: list[np.ndarray], seed: int) -> tuple[float, float, float]:
    """Median env ms and raw ms per control step for identical physics, and the median per-step ratio.

    Both are timed back to back on every step, and medians shrug off bursts from other processes.
    """
    env = LIFTEnv(task, obs_type="state")
    env.reset(seed=seed)
    m, d = env.model, env.data
    size = mujoco.mj_stateSize(m, STATE_SPEC)
    before, after = np.empty(size), np.empty(size)
    t_env, t_raw = [], []
    for action in actions:
        mujoco.mj_getState(m, d, before, STATE_SPEC)
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        t_env.append(time.perf_counter() - start)
        mujoco.mj_getState(m, d, after, STATE_SPEC)
        ctrl = d.ctrl.copy()
        # Same start state, same controls: the bare physics of that control step.
        mujoco.mj_setState(m, d, before, STATE_SPEC)
        d.ctrl[:] = ctrl
        start = time.perf_counter()
        mujoco.mj_step(m, d, nstep=env.n_substeps)
        t_raw.append(time.perf_counter() - start)
        mujoco.mj_setState(m, d, after, STATE_SPEC)
        mujoco.mj_forward(m, d)
        if terminated or truncated:
            env.reset(seed=seed)
    env.close()
    t_env, t_raw = np.array(t_env), np.array(t_raw)
    return 1e3 * float(np.median(t_env)), 1e3 * float(np.median(t_raw)), float(np.median(t_env / t_raw))


def main() -> None:
    parser = argparse.ArgumentParser(description="lift sim speed (ratios) on one core")
    parser.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), choices=TASK_NAMES)
    parser.add_argument("--steps", type=int, default=100, help="control steps per measurement")
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 224], help="wrist image sizes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3, help="real-time factors are the median of repeats")
    parser.add_argument("--core", type=int, default=0, help="CPU core to pin to (-1: do not pin)")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args()
    if args.core >= 0 and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.core})

    results = {}
    header = f"{'task':<16}" + "".join(f"{'RTF ' + str(s) + 'px':>12}" for s in args.sizes)
    print(header + f"{'env ms':>10}{'raw ms':>10}{'env/raw':>10}")
    for task in args.tasks:
        actions = expert_actions(task, args.steps, args.seed)
        rtf = {
            s: float(
                np.median([rtf_with_rendering(task, actions, s, args.seed) for _ in range(args.repeats)])
            )
            for s in args.sizes
        }
        env_ms, raw_ms, ratio = env_overhead(task, actions, args.seed)
        results[task] = {"rtf": rtf, "env_ms_per_step": env_ms, "raw_ms_per_step": raw_ms, "overhead": ratio}
        row = f"{task:<16}" + "".join(f"{rtf[s]:>11.1f}x" for s in args.sizes)
        print(row + f"{env_ms:>10.2f}{raw_ms:>10.2f}{ratio:>9.2f}x", flush=True)
    if args.json:
        write_text_beside(Path(args.json), json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
