"""Issue 12: the full loop under faults. ``lift-dagger`` on the sim; its learner and then its actor are
killed with SIGKILL at seeded points; the run is restarted; every online frame and rollout is counted
against what the actor logged: none lost, none duplicated."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from lift_test_utils import REPO_ROOT, sim_dataset, untrained_stage_one

from lerobot_lift.online.config import DAggerConfig
from lerobot_lift.online.rollout_log import read_jsonl

pytestmark = pytest.mark.slow

ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "PYTHONUNBUFFERED": "1"}
SEED = 12
ROLLOUTS = 6
TIMEOUT = 1200  # per wait: a guard against hangs; on a busy machine a process start can take minutes


def _children(pid: int) -> dict[int, str]:
    """Direct children of ``pid``: their pid and command line."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            ppid = int(stat[stat.rindex(")") + 2 :].split()[1])
            if ppid == pid:
                found[int(entry.name)] = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError):
            continue
    return found


def _child(pid: int, module: str) -> int:
    found = [p for p, cmd in _children(pid).items() if module in cmd]
    assert found, f"lift-dagger ({pid}) runs no {module}"
    return found[0]


def _wait_for(predicate, what: str, proc: subprocess.Popen | None = None) -> None:
    deadline = time.time() + TIMEOUT
    while not predicate():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"lift-dagger exited ({proc.returncode}) before {what}")
        if time.time() > deadline:
            raise TimeoutError(f"{what}: not reached in {TIMEOUT} s")
        time.sleep(0.2)


def _saved_episodes(cfg: DAggerConfig) -> int:
    """D_f's committed episodes (its info.json is the commit point)."""
    try:
        return json.loads((cfg.online_root / "meta" / "info.json").read_text())["total_episodes"]
    except (OSError, ValueError):
        return 0


@pytest.fixture(scope="module")
def config(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("dagger_faults")
    dv = sim_dataset(root / "dv", embodiment="handheld", episodes=2)
    stage1 = untrained_stage_one(root / "stage1", dv)
    data = json.loads((REPO_ROOT / "configs" / "dagger" / "lift.json").read_text())
    data.update(
        workdir=str(root / "run"),
        offline={"repo_id": "local/dv", "root": str(dv)},
        initial_policy=str(stage1),
        env={"image_size": 32},
    )
    data["learner"].update(steps=24, batch_size=2, push_every=5, max_restarts=2)
    # A free-running actor (no DAgger rounds): its progress does not wait on the learner's.
    data["actor"].update(
        max_rollouts=ROLLOUTS, max_online_samples=None, max_steps=30, samples_per_checkpoint=None
    )
    path = root / "run.json"
    path.write_text(json.dumps(data))
    return path


def test_learner_and_actor_killed_at_seeded_points_lose_and_duplicate_no_frame_or_rollout(config):
    rng = random.Random(SEED)
    # Past its first checkpoint (step 5), so it resumes; well before its last (24), so it is still running.
    kill_learner_at_step = rng.randint(6, 10)
    kill_actor_after_rollouts = rng.randint(1, 3)
    cfg = DAggerConfig.load(config)
    exe = Path(sys.executable).parent / "lift-dagger"
    out = config.parent / "first_run.out"
    with open(out, "w") as stdout:
        run = subprocess.Popen(
            [str(exe), f"--config={config}", "--interval=0.5"],
            env=ENV,
            stdout=stdout,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        trace, log = cfg.learner_trace, cfg.actor_dir / "rollouts.jsonl"
        _wait_for(
            lambda: any(r["step"] >= kill_learner_at_step for r in read_jsonl(trace)), "learner step", run
        )
        os.kill(_child(run.pid, "lerobot_lift.online.learner"), signal.SIGKILL)
        _wait_for(lambda: "restarting it (1/2)" in out.read_text(), "learner restart", run)
        _wait_for(lambda: len(read_jsonl(log)) >= kill_actor_after_rollouts, "actor rollouts", run)
        # Killed once a segment of the running rollout is saved (it then has no log line), or two
        # rollouts later if none is; both must lose and repeat nothing.
        _wait_for(
            lambda: (
                _saved_episodes(cfg) > sum(len(r["episodes"]) for r in read_jsonl(log))
                or len(read_jsonl(log)) >= kill_actor_after_rollouts + 2
            ),
            "actor kill point",
            run,
        )
        os.kill(_child(run.pid, "lerobot_lift.rollout.actor"), signal.SIGKILL)
        assert run.wait(timeout=TIMEOUT) == 1  # an actor failure stops the run (the learner by SIGINT)
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
    logged_before = read_jsonl(log)

    second = subprocess.run(
        [str(exe), f"--config={config}", "--interval=0.5"],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=2 * TIMEOUT,
    )
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]

    from lerobot.datasets import LeRobotDataset

    from lerobot_lift.data.recorder import episode_info

    records = read_jsonl(log)
    assert records[: len(logged_before)] == logged_before  # the log is only appended to
    assert [r["rollout"] for r in records] == list(range(ROLLOUTS))  # each rollout logged once, none skipped
    ds = LeRobotDataset("local/x", root=cfg.online_root)
    keys = [
        (episode_info(ds.meta, e)["rollout"], episode_info(ds.meta, e)["segment"])
        for e in range(ds.num_episodes)
    ]
    assert len(keys) == len(set(keys))  # no segment saved twice
    logged = sorted(e for r in records for e in r["episodes"])
    assert logged == list(range(ds.num_episodes))  # every D_f episode named by exactly one logged rollout
    for r in records:
        assert all(episode_info(ds.meta, e)["rollout"] == r["rollout"] for e in r["episodes"])
    lengths = list(ds.meta.episodes["length"])
    assert ds.num_frames == sum(lengths) == len(ds.hf_dataset)  # frames: none lost, none duplicated
    assert records[-1]["online_samples"] == ds.num_frames
    steps = [r["step"] for r in read_jsonl(cfg.learner_trace)]
    assert steps == list(range(1, len(steps) + 1))  # the learner's steps, each once across its restarts
