"""The online DAgger run as two processes, with live progress (``lift-dagger``).

The actor (rollouts, corrections, D_f) and the learner (lift-train on D_v + D_f, checkpoint pushes) are
separate processes that share only files: D_f's dataset directory and the checkpoint channel. The same
layout works across machines on a shared filesystem. Either can be killed and restarted on its own
(``--only actor`` / ``--only learner``); the run continues where it was. The run ends when the actor has
spent its budget; the learner is then stopped, its last checkpoint kept. A learner that exits with an error
is restarted (``learner.max_restarts`` times, each logged) while the actor keeps running; past that, or
when the actor fails, the other process is stopped (the learner with SIGINT, the actor with SIGTERM; the actor
then saves its open segment).
The command is :mod:`lerobot_lift.scripts.lift_dagger`.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from lerobot_lift.data.recorder import ForceEpisodeRecorder
from lerobot_lift.data.schema import lift_schema
from lerobot_lift.keys import DEFAULT_WRENCH_FRAME, ENV_PIXELS
from lerobot_lift.online.config import DAggerConfig
from lerobot_lift.online.learner import resume_config
from lerobot_lift.online.progress import BackgroundEvaluation, PeriodicEvaluator
from lerobot_lift.online.status import run_status, summary_lines
from lerobot_lift.online.workdir_lock import WorkdirLock, WorkdirLockedError, workdir_locks
from lerobot_lift.sim import make_env
from lerobot_lift.sim.layout import ACTION_NAMES, ROBOT_TYPE, STATE_NAMES
from lerobot_lift.threads import Threads, child_env, decide

RESOLVED_CONFIG = "dagger_config.json"

__all__ = [
    "RESOLVED_CONFIG",
    "WorkdirLock",
    "WorkdirLockedError",
    "commands",
    "ensure_online_dataset",
    "plan",
    "run",
    "run_threads",
]


def ensure_online_dataset(cfg: DAggerConfig) -> None:
    """Create an empty D_f with the LIFT schema of the task's observations, unless it exists."""
    if (cfg.online_root / "meta" / "info.json").exists():
        return
    env = make_env(cfg.task, **cfg.env)
    try:
        cameras = {cam: space.shape for cam, space in env.observation_space[ENV_PIXELS].spaces.items()}
    finally:
        env.close()
    features = lift_schema(
        cameras,
        state_dim=len(STATE_NAMES),
        action_dim=len(ACTION_NAMES),
        use_videos=False,
        state_names=list(STATE_NAMES),
        action_names=list(ACTION_NAMES),
    )
    recorder = ForceEpisodeRecorder.create(
        cfg.online_repo_id,
        cfg.online_root,
        fps=10,
        features=features,
        robot_type=ROBOT_TYPE,
        wrench_frame=DEFAULT_WRENCH_FRAME,
        use_videos=False,
    )
    recorder.finalize()


def commands(cfg: DAggerConfig, config_path: Path) -> dict[str, list[str]]:
    learner = [sys.executable, "-m", "lerobot_lift.online.learner", "--config", str(config_path)]
    if cfg.learner.accelerate_args is not None:
        learner = [
            sys.executable,
            "-m",
            "accelerate.commands.launch",
            *cfg.learner.accelerate_args,
            "-m",
            "lerobot_lift.online.learner",
            "--config",
            str(config_path),
        ]
    actor = [sys.executable, "-m", "lerobot_lift.rollout.actor", "--config", str(config_path)]
    return {"learner": learner, "actor": actor}


def _roles(cfg: DAggerConfig, only: str | None) -> list[str]:
    """The processes the run starts: both, or ``only`` one (the learner alone offline)."""
    if cfg.mode == "offline":
        only = "learner"
    return [name for name in ("learner", "actor") if only in (None, name)]


def run_threads(cfg: DAggerConfig, only: str | None = None) -> Threads:
    """The torch threads of each process of the run: the actor, the learner and ``lift-dagger``'s own (it
    scores checkpoints in a thread while they run). ``cfg.torch_threads`` if set, for each; else the
    rule's count (:mod:`lerobot_lift.threads`) divided among the processes that run at once."""
    evaluates = cfg.mode == "online" and bool(cfg.evaluation.every)
    return decide(cfg.torch_threads, share=len(_roles(cfg, only)) + evaluates, explicit_name="torch_threads")


def plan(cfg: DAggerConfig, config_path: Path) -> str:
    """What :func:`run` would do, in words: paths, budgets, the two processes."""
    a, lc = cfg.actor, cfg.learner
    second = cfg.second_dataset()
    lines = [
        f"LIFT {cfg.mode} post-training run '{cfg.name}' on task {cfg.task} (env {cfg.env or 'defaults'})",
        f"  workdir            {cfg.root}",
        f"  stage-one policy   {cfg.initial_policy}  overrides {cfg.policy_overrides or '-'}",
        f"  D_v (offline)      {cfg.offline.repo_id} at {cfg.offline.root}",
        f"  D_f (online)       {cfg.online_repo_id} at {cfg.online_root} (created empty if missing)"
        if cfg.mode == "online"
        else f"  force data         {second.repo_id + ' at ' + str(second.root) if second else 'none (D_v only)'}",
        f"  checkpoint channel {cfg.channel_root} (push every {lc.push_every} learner steps)",
        f"  actor budget       rollouts {a.max_rollouts or '-'}, online samples {a.max_online_samples or '-'},"
        f" {a.max_steps or 'task limit'} steps per rollout, corrector {a.corrector}",
        f"  learner            {lc.steps} steps, batch {lc.batch_size}, {lc.sampler.kind} sampler"
        f" (online ratio {lc.sampler.online_ratio}), policy overrides {lc.policy_overrides or '-'},"
        f" {'resumes ' + str(resume_config(cfg)) if resume_config(cfg) else 'fresh'}",
        f"  evaluation         every {cfg.evaluation.every} learner steps, {cfg.evaluation.rollouts} rollouts"
        f" without corrector -> {cfg.root / 'evaluation.png'}"
        if cfg.evaluation.every and cfg.mode == "online"
        else "  evaluation         off (evaluation.every=N scores the newest checkpoint every N learner steps)",
        "  processes:",
    ]
    for name, cmd in commands(cfg, config_path).items():
        if cfg.mode == "online" or name == "learner":
            lines.append(f"    {name}: {' '.join(cmd)}")
    return "\n".join(lines)


def _tail(path: Path, n: int = 40) -> str:
    return "\n".join(path.read_text(errors="replace").splitlines()[-n:]) if path.exists() else ""


def run(
    cfg: DAggerConfig,
    config_path: Path,
    only: str | None = None,
    interval: float = 5.0,
    threads: int | None = None,
) -> int:
    """Start the run's processes and follow them; refused (:class:`WorkdirLockedError`) while another
    run drives the same process in this workdir. Writes the resolved config to ``config_path`` first.
    ``threads``: each process's torch threads (default :func:`run_threads`'s)."""
    roles = _roles(cfg, only)
    # Locked before anything in the workdir is written: a refused run changes nothing.
    with workdir_locks(cfg.root, roles) as locks:
        cfg.save(config_path)
        if cfg.mode == "online":
            ensure_online_dataset(cfg)
        return _run_locked(cfg, config_path, roles, interval, [lock.fd for lock in locks], threads)


def _run_locked(
    cfg: DAggerConfig,
    config_path: Path,
    roles: list[str],
    interval: float,
    lock_fds: list[int | None],
    threads: int | None = None,
) -> int:
    only = roles[0] if len(roles) == 1 else None
    if threads is None:
        threads = run_threads(cfg, only).n
    cmds = commands(cfg, config_path)
    logs = {name: cfg.root / f"{name}.log" for name in roles}

    def start(name: str) -> subprocess.Popen:
        with open(logs[name], "a") as log:
            # The children inherit the lock: the workdir stays locked while any process of this run lives.
            return subprocess.Popen(
                cmds[name],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=child_env(threads, {**os.environ, "PYTHONUNBUFFERED": "1"}),  # its share of the cores
                pass_fds=[fd for fd in lock_fds if fd is not None],
            )

    procs = {name: start(name) for name in cmds if name in roles}
    restarts = 0
    tty = sys.stdout.isatty()
    code = 0
    evaluator = PeriodicEvaluator(cfg) if cfg.mode == "online" and cfg.evaluation.every else None
    evaluation = BackgroundEvaluation(evaluator) if evaluator is not None else None

    def show(scored: dict | None) -> None:
        if scored is not None:
            print(
                f"\nevaluation: step {scored['step']} ({scored['online_samples']} samples): score "
                f"{scored['mean_score']:.2f}, success {scored['success_rate']:.0%} -> {evaluator.plot}",
                flush=True,
            )

    try:
        while True:
            line = run_status(cfg).line()
            print(("\r" + line) if tty else line, end="" if tty else "\n", flush=True)
            show(evaluation.poll() if evaluation is not None else None)
            finished = {name: p.poll() for name, p in procs.items() if p.poll() is not None}
            failed = {name: rc for name, rc in finished.items() if rc != 0}
            actor_running = "actor" in procs and procs["actor"].poll() is None
            if (
                "learner" in failed
                and restarts < cfg.learner.max_restarts
                and (actor_running or only == "learner")
            ):
                # It resumes from its last checkpoint; the actor keeps collecting meanwhile.
                restarts += 1
                print(
                    f"\nlearner exited with {failed.pop('learner')}; restarting it "
                    f"({restarts}/{cfg.learner.max_restarts}); last lines of {logs['learner']}:\n"
                    f"{_tail(logs['learner'], 10)}",
                    flush=True,
                )
                procs["learner"] = start("learner")
                finished.pop("learner")
            if failed:
                for name, rc in failed.items():
                    print(f"\n{name} exited with {rc}; last lines of {logs[name]}:\n{_tail(logs[name])}")
                code = 1
                break
            if "actor" in finished or (only == "learner" and "learner" in finished):
                break
            time.sleep(interval)
    except KeyboardInterrupt:
        code = 130
    finally:
        for name, p in procs.items():
            if p.poll() is None:
                # The actor (LeRobot's rollout) stops on the first of SIGINT / SIGTERM and exits at once on a
                # second, saving its open correction either way; the learner saves on KeyboardInterrupt.
                p.send_signal(signal.SIGTERM if name == "actor" else signal.SIGINT)
        for p in procs.values():
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
    if evaluation is not None and code == 0:
        show(evaluation.finish())
        show(evaluator.maybe_run())  # the last checkpoint, if it is due
    print("\n" + run_status(cfg).line())
    for line in summary_lines(cfg):
        print(line)
    return code
