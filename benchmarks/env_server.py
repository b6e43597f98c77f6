"""The lift env stepped by ``lerobot-env-server`` over loopback against the same env in this process.

For each task, a server subprocess serves it (Zenoh on ``tcp/127.0.0.1``, raw frames) and a local
``LocalVectorEnv`` runs beside it; the same seeds and the same random actions go to both, alternating which
steps first, each step timed. Printed per task and batch size: steps per second of each and their ratio
(every env of the batch counts), and whether the two returned the same observations, rewards and metrics.

Run::

    MUJOCO_GL=egl python benchmarks/env_server.py                         # 3 tasks, n_envs 1 and 4, 60 steps
    MUJOCO_GL=egl python benchmarks/env_server.py --tasks book_insertion --steps 20
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
from _common import device_name, print_table, save_results, setup_threads

from lerobot_lift.threads import child_env


def _endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _serve(env_cfg, root: Path, threads: int) -> tuple[subprocess.Popen, str]:
    from lerobot_lift.sim.server_config import dump, server_config

    endpoint = _endpoint()
    config = root / f"{env_cfg.task}.yaml"
    config.write_text(dump(server_config(env_cfg, endpoint=endpoint)))
    log_path = root / f"{env_cfg.task}.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            [str(Path(sys.executable).parent / "lerobot-env-server"), f"--config_path={config}"],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=child_env(threads),
        )
    while "Serving gym task" not in log_path.read_text():
        if proc.poll() is not None:
            raise SystemExit(log_path.read_text()[-3000:])
        time.sleep(0.2)
    return proc, endpoint


def _same(a, b) -> bool:
    obs_a, *rest_a, info_a = a
    obs_b, *rest_b, info_b = b
    return (
        all(np.array_equal(obs_a[k], obs_b[k]) for k in obs_b)
        and all(np.array_equal(x, y) for x, y in zip(rest_a, rest_b, strict=True))
        and all(np.array_equal(info_a["metrics"][k], info_b["metrics"][k]) for k in info_b["metrics"])
    )


def measure(task: str, n_envs: int, steps: int, image_size: int, root: Path, threads: int) -> dict:
    from lerobot.envs.configs import EnvClientConfig
    from lerobot.envs.factory import make_task_env

    from lerobot_lift.sim.lerobot_env import LIFTEnvConfig

    def cfg(**kw):
        # Long episodes, so that no env ends inside the timed steps (a finished env does no work).
        return LIFTEnvConfig(task=task, image_size=image_size, episode_length=10 * steps, **kw)

    proc, endpoint = _serve(cfg(), root, threads)
    try:
        remote = make_task_env(cfg(server=EnvClientConfig(endpoint=endpoint)), n_envs=n_envs)
        local = make_task_env(cfg(), n_envs=n_envs)
        seeds = list(range(n_envs))
        same = _same(remote.reset(seed=seeds), local.reset(seed=seeds))
        # Small random actions: the arm keeps moving and the scene stays in contact-free space.
        actions = np.random.default_rng(0).uniform(-0.2, 0.2, (steps, n_envs, 7)).astype(np.float32)
        times: dict[str, list[float]] = {"local": [], "remote": []}
        for t, action in enumerate(actions):
            order = (
                (("local", local), ("remote", remote)) if t % 2 else (("remote", remote), ("local", local))
            )
            out = {}
            for name, env in order:
                start = time.perf_counter()
                out[name] = env.step(action)
                times[name].append(time.perf_counter() - start)
            same = same and _same(out["remote"], out["local"])
        remote.close()
        local.close()
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    local_s, remote_s = statistics.median(times["local"]), statistics.median(times["remote"])
    return {
        "task": task,
        "n_envs": n_envs,
        "steps": steps,
        "local_steps_per_s": n_envs / local_s,
        "remote_steps_per_s": n_envs / remote_s,
        "remote_over_local": local_s / remote_s,
        "wire_ms_per_step": 1000 * (remote_s - local_s),
        "identical": bool(same),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=["towel_fold", "book_insertion", "hanoi_ring"])
    parser.add_argument("--n_envs", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--image_size", type=int, default=64)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    setup_threads(args.threads)
    root = Path(tempfile.mkdtemp(prefix="env_server_"))
    rows = []
    for task in args.tasks:
        for n in args.n_envs:
            r = measure(task, n, args.steps, args.image_size, root, args.threads)
            rows.append(r)
            print(
                f"{task} n_envs={n}: local {r['local_steps_per_s']:.1f} steps/s, remote "
                f"{r['remote_steps_per_s']:.1f} steps/s ({r['remote_over_local']:.2f}x), identical={r['identical']}",
                flush=True,
            )
    print_table(
        f"lift env, lerobot-env-server on loopback vs in process, {args.image_size} px, {device_name()}",
        [
            (
                f"{r['task']} x{r['n_envs']}",
                f"{r['local_steps_per_s']:.1f} -> {r['remote_steps_per_s']:.1f} env steps/s "
                f"(remote/local {r['remote_over_local']:.2f}x, wire +{r['wire_ms_per_step']:.1f} ms/step, "
                f"identical {r['identical']})",
            )
            for r in rows
        ],
    )
    path = save_results(
        "env_server",
        {"device": device_name(), "image_size": args.image_size, "threads": args.threads, "rows": rows},
    )
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
