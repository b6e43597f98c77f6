"""Issues 12 and 37: the full loop under faults. ``lift-dagger`` on the sim, its learner, its actor or both
killed with SIGKILL at seeded points, ten times, and restarted; every online frame and rollout is counted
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
from lift_test_utils import REPO_ROOT, wait_until_run_gone

from lerobot_lift.online.config import DAggerConfig
from lerobot_lift.online.rollout_log import read_jsonl

pytestmark = pytest.mark.slow

ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "PYTHONUNBUFFERED": "1"}
SEED = 12
# The rounds' actor budget, never reached in them: each of the ten kills lands in a running run (a budget
# reached mid-rounds ended the later rounds' runs before their kill). The last run's budget: FINAL_ROLLOUTS
# more than the rounds logged, that it resumes and finishes.
ROUND_ROLLOUTS = 10_000
FINAL_ROLLOUTS = 2
# Nor this, however fast the machine (a learner not stopped trains about ten steps a second here, and waits
# on nothing while an actor starts): a learner kill needs a learner with steps to go.
LEARNER_STEPS = 100_000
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


def _wait_for(predicate, what: str, proc: subprocess.Popen | None = None) -> None:
    deadline = time.time() + TIMEOUT
    while not predicate():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"lift-dagger exited ({proc.returncode}) before {what}")
        if time.time() > deadline:
            raise TimeoutError(f"{what}: not reached in {TIMEOUT} s")
        time.sleep(0.2)


@pytest.fixture(scope="module")
def config(tmp_path_factory, book_stage_one) -> Path:
    root = tmp_path_factory.mktemp("dagger_faults")
    dv, stage1 = book_stage_one["dv"], book_stage_one["stage1"]  # read-only: the run writes its workdir
    data = json.loads((REPO_ROOT / "configs" / "dagger" / "lift.json").read_text())
    data.update(
        workdir=str(root / "run"),
        offline={"repo_id": "local/dv", "root": str(dv)},
        initial_policy=str(stage1),
        env={"image_size": 32},
    )
    data["learner"].update(steps=LEARNER_STEPS, batch_size=2, push_every=5, max_restarts=2)
    # A free-running actor (no DAgger rounds): its progress does not wait on the learner's.
    data["actor"].update(
        max_rollouts=ROUND_ROLLOUTS, max_online_samples=None, max_steps=20, samples_per_checkpoint=None
    )
    path = root / "run.json"
    path.write_text(json.dumps(data))
    return path


def _learner_step(cfg: DAggerConfig) -> int:
    last = cfg.learner_dir / "checkpoints" / "last"
    return int(last.resolve().name) if last.exists() else 0


def test_ten_rounds_of_seeded_kills_lose_and_duplicate_no_frame_or_rollout(config):
    """``lift-dagger`` on the sim, killed (SIGKILL) ten times at seeded points: its learner, its actor, or both
    with lift-dagger itself, then restarted; a last run finishes the budget. Every committed frame reads back,
    none twice; every rollout is logged once; the learner's steps and checkpoints never go back. Each kill
    lands in a running run, after progress of the process it kills."""
    rng = random.Random(SEED)
    cfg = DAggerConfig.load(config)
    exe = Path(sys.executable).parent / "lift-dagger"
    trace, log = cfg.learner_trace, cfg.actor_dir / "rollouts.jsonl"
    checkpoint_steps, logged_before = [], []
    for round_ in range(10):
        victim = rng.choice(["learner", "actor", "both"])
        out = config.parent / f"round_{round_}.out"
        steps0, rollouts0 = len(read_jsonl(trace)), len(read_jsonl(log))
        with open(out, "w") as stdout:
            run = subprocess.Popen(
                [str(exe), f"--config={config}", "--interval=0.5"],
                env=ENV,
                stdout=stdout,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        try:
            # A seeded point: some progress of the one to kill, then a seeded delay.
            progress = (log, rollouts0) if victim == "actor" else (trace, steps0)
            if victim != "actor":
                assert len(read_jsonl(trace)) < LEARNER_STEPS, f"round {round_}: the learner is done"
            _wait_for(  # fails if lift-dagger exits first: the kill is in a running run
                lambda path=progress[0], n=progress[1]: len(read_jsonl(path)) > n,
                f"round {round_}: progress of the {victim}",
                proc=run,
            )
            time.sleep(rng.uniform(0.0, 1.5))
            assert run.poll() is None, (
                f"round {round_}: lift-dagger exited ({run.returncode}) before the kill"
            )
            if victim == "both":
                os.killpg(run.pid, signal.SIGKILL)
            else:
                children = _children(run.pid)
                module = f"lerobot_lift.{'online.learner' if victim == 'learner' else 'rollout.actor'}"
                victims = [p for p, cmd in children.items() if module in cmd]
                assert victims, f"round {round_}: no {victim} process to kill"
                for pid in victims:
                    os.kill(pid, signal.SIGKILL)
                time.sleep(rng.uniform(0.0, 1.0))
        finally:
            if run.poll() is None:
                os.killpg(run.pid, signal.SIGKILL)
            run.wait(timeout=TIMEOUT)
            wait_until_run_gone(cfg.workdir, timeout=TIMEOUT)  # the next round starts on a dead run
        records = read_jsonl(log)
        assert records[: len(logged_before)] == logged_before  # the log is only appended to
        logged_before = records
        checkpoint_steps.append(_learner_step(cfg))

    # The last run's budgets: FINAL_ROLLOUTS more rollouts; two more learner pushes past its checkpoint (not
    # the rest of LEARNER_STEPS: a learner not stopped trains ten steps a second, a checkpoint each half).
    budget = len(logged_before) + FINAL_ROLLOUTS
    sets = [
        f"actor.max_rollouts={budget}",
        f"learner.steps={_learner_step(cfg) + 2 * cfg.learner.push_every}",
    ]
    final = subprocess.run(
        [str(exe), f"--config={config}", "--interval=0.5", *(a for s in sets for a in ("--set", s))],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=4 * TIMEOUT,
    )
    assert final.returncode == 0, final.stdout[-3000:] + final.stderr[-3000:]
    checkpoint_steps.append(_learner_step(cfg))
    assert checkpoint_steps == sorted(checkpoint_steps)  # the learner's checkpoints never went back

    from lerobot.datasets import LeRobotDataset

    from lerobot_lift.data.recorder import episode_info

    records = read_jsonl(log)
    assert records[: len(logged_before)] == logged_before
    assert [r["rollout"] for r in records] == list(range(len(records)))  # each rollout once, none skipped
    assert len(records) >= budget  # the last run resumed and finished its budget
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
    for i in range(ds.num_frames):  # every committed frame reads back
        assert ds[i]["intervention"].item() == 1.0
    assert records[-1]["online_samples"] == ds.num_frames
    steps = [r["step"] for r in read_jsonl(cfg.learner_trace)]
    assert steps == list(range(1, len(steps) + 1))  # the learner's steps, each once across its restarts
