"""The learner process killed at chosen points (SIGKILL from inside, where the fault is): between LeRobot's
checkpoint write and its ``last`` link update, and in the middle of publishing a checkpoint. The restarted
learner resumes from the newest whole checkpoint and republishes what the channel lacks, saying so."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from lift_test_utils import run_learner_in_process

from lerobot_lift.online.checkpoints import CheckpointChannel
from lerobot_lift.online.config import DAggerConfig
from lerobot_lift.online.rollout_log import read_jsonl

pytestmark = pytest.mark.slow

STEPS, PUSH = 12, 4


def _config(tmp_path: Path, stage: dict) -> Path:
    cfg = DAggerConfig.from_dict(
        {
            "name": "t",
            "task": "book_insertion",
            "mode": "offline",
            "workdir": str(tmp_path / "run"),
            "offline": {"repo_id": "local/dv", "root": str(stage["dv"])},
            # A second dataset, so that batches are mixed and each step is traced (D_v again will do).
            "offline_force_data": {"repo_id": "local/dv_again", "root": str(stage["dv"])},
            "initial_policy": str(stage["stage1"]),
            "env": {"image_size": 32},
            "learner": {
                "steps": STEPS,
                "batch_size": 2,
                "push_every": PUSH,
                "policy_overrides": {"optimizer_lr": 1e-3},
            },
        }
    )
    path = tmp_path / "run.json"
    cfg.save(path)
    return path


def _learner(config: Path, kill: str = "") -> subprocess.CompletedProcess:
    """The learner's main, after ``kill`` (code patching the point where it SIGKILLs itself)."""
    code = (
        "import os, signal\n"
        + textwrap.dedent(kill)
        + ("\nfrom lerobot_lift.online.learner import main\nmain(['--config', " + repr(str(config)) + "])\n")
    )
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=1800)


def test_a_learner_killed_between_a_checkpoint_and_its_link_resumes_from_that_checkpoint(
    tmp_path, book_stage_one
):
    config = _config(tmp_path, book_stage_one)
    cfg = DAggerConfig.load(config)
    killed = _learner(
        config,
        f"""
        from lerobot.scripts import lerobot_train
        real = lerobot_train.update_last_checkpoint
        def update_last_checkpoint(checkpoint_dir):
            if int(checkpoint_dir.name) == {2 * PUSH}:  # LeRobot unlinks "last", then the process dies
                (checkpoint_dir.parent / "last").unlink()
                os.kill(os.getpid(), signal.SIGKILL)
            real(checkpoint_dir)
        lerobot_train.update_last_checkpoint = update_last_checkpoint
        """,
    )
    assert killed.returncode == -9, killed.stderr[-3000:]
    checkpoints = cfg.learner_dir / "checkpoints"
    assert not (checkpoints / "last").exists() and (checkpoints / f"{2 * PUSH:06d}").is_dir()
    assert CheckpointChannel(cfg.channel_root).latest().step == PUSH  # step 8 never reached the channel

    log = run_learner_in_process(config)  # the restart: the learner's main as lift-dagger runs it, in process
    assert f"resuming from the newest whole checkpoint, step {2 * PUSH}" in log
    assert "Resuming" in log  # LeRobot's resume of that checkpoint, not a start from step 0
    assert f"republished step {2 * PUSH}" in log
    steps = [r["step"] for r in read_jsonl(cfg.learner_trace)]
    assert steps == list(range(1, STEPS + 1))  # each step once, none from 0 again
    assert CheckpointChannel(cfg.channel_root).latest().step == STEPS


def test_a_learner_killed_mid_publish_republishes_that_step_on_restart(tmp_path, book_stage_one):
    config = _config(tmp_path, book_stage_one)
    cfg = DAggerConfig.load(config)
    killed = _learner(
        config,
        f"""
        import shutil
        from lerobot_lift.online import checkpoints
        real = checkpoints.CheckpointChannel.publish
        def publish(self, pretrained_dir, step, keep=3):
            if step == {PUSH}:  # half copied into the channel's temporary directory, then the kill
                tmp = self.root / f".tmp_{{self.dirname(step)}}_{{os.getpid()}}"
                shutil.copytree(pretrained_dir, tmp / "pretrained_model", dirs_exist_ok=True)
                os.kill(os.getpid(), signal.SIGKILL)
            return real(self, pretrained_dir, step, keep)
        checkpoints.CheckpointChannel.publish = publish
        """,
    )
    assert killed.returncode == -9, killed.stderr[-3000:]
    assert CheckpointChannel(cfg.channel_root).latest() is None  # the half-copied step never verifies
    # The next run starts by making the channel whole again, before it trains on.
    log = run_learner_in_process(config)
    assert f"republished step {PUSH}" in log
    channel = CheckpointChannel(cfg.channel_root)
    assert channel.latest().step == STEPS and channel.verify(channel.root / channel.dirname(PUSH)) is not None
    assert not list(channel.root.glob(".tmp_*"))
    assert json.loads(
        (cfg.learner_dir / "checkpoints" / "last" / "training_state" / "training_step.json").read_text()
    )
