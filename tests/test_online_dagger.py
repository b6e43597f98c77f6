"""Issue 6: the online DAgger system end to end (actor + learner processes), faults, sampler, presets.

An undisturbed online run of ``lift-dagger`` (its records, its swaps): test_online_dagger_cli.py's tiny run."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from lift_test_utils import REPO_ROOT, run_learner_in_process, sim_dataset, wait_until_run_gone

from lerobot_lift.online.checkpoints import CheckpointChannel
from lerobot_lift.online.config import DAggerConfig
from lerobot_lift.online.rollout_log import read_jsonl

pytestmark = pytest.mark.slow

ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "PYTHONUNBUFFERED": "1"}


@pytest.fixture(scope="module")
def assets(tmp_path_factory, book_stage_one):
    """D_v and the stage-one policy: the suite's (book_stage_one, read-only: the runs write only their
    workdirs); robot demos for lift_offline's force data. pi05_offline's handheld force data is D_v again
    (under its own repo id): any handheld dataset will do for one learner step."""
    root = tmp_path_factory.mktemp("dagger_assets")
    demos = sim_dataset(root / "demos", embodiment="robot", episodes=2, seed=100)
    return {**book_stage_one, "demos": demos, "extra": book_stage_one["dv"]}


def _config(assets, workdir: Path, preset: str = "lift", **changes) -> Path:
    data = json.loads((REPO_ROOT / "configs" / "dagger" / f"{preset}.json").read_text())
    data.update(
        workdir=str(workdir),
        offline={"repo_id": "local/dv", "root": str(assets["dv"])},
        initial_policy=str(assets["stage1"]),
        env={"image_size": 32},
    )
    data["learner"].update(steps=60, batch_size=4, push_every=15, policy_overrides={"optimizer_lr": 1e-3})
    data["actor"].update(max_online_samples=150, max_steps=80, samples_per_checkpoint=50)
    if data.get("offline_force_data"):
        ref, name = (assets["demos"], "demos") if preset == "lift_offline" else (assets["extra"], "extra")
        data["offline_force_data"] = {"repo_id": f"local/{name}", "root": str(ref)}
    for key, value in changes.items():
        node = data
        *path, last = key.split("__")
        for k in path:
            node = node[k]
        node[last] = value
    path = workdir.parent / f"{workdir.name}.json"
    workdir.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))
    return path


def _learner(config: Path) -> str:
    """The learner alone, to completion, in this process (its ``main``); returns its log. Its entry point
    as a process: the learners that lift-dagger starts in the runs here and in test_online_dagger_faults.py,
    and the first, killed learner below."""
    return run_learner_in_process(config)


def _online_frames(workdir: Path):
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/x", root=workdir / "online")
    return (
        ds,
        np.asarray(ds.hf_dataset["intervention"]).reshape(-1),
        np.asarray(ds.hf_dataset["has_force"]).reshape(-1),
    )


def _wait_for(predicate, timeout: float = 1200) -> None:  # a guard against hangs, not a timing
    deadline = time.time() + timeout
    while not predicate():
        if time.time() > deadline:
            raise TimeoutError("condition not reached")
        time.sleep(0.5)


def test_actor_killed_and_restarted_loses_and_duplicates_nothing(assets, tmp_path):
    workdir = tmp_path / "run"
    config = _config(assets, workdir, actor__max_online_samples=250, actor__samples_per_checkpoint=None)
    exe = Path(sys.executable).parent / "lift-dagger"
    first = subprocess.Popen(
        [str(exe), f"--config={config}", "--only=actor", "--interval=1"],
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    log = workdir / "actor" / "rollouts.jsonl"
    _wait_for(lambda: len(read_jsonl(log)) >= 2)
    os.killpg(first.pid, signal.SIGKILL)  # the CLI and its actor, mid-rollout
    first.wait()
    wait_until_run_gone(workdir)  # its actor too: a restart while it lives is refused as a second run
    before = read_jsonl(log)
    # The restart: lift-dagger's main in this process (its command's start is the first run's), which starts
    # the actor process as the command does.
    from lerobot_lift.scripts import lift_dagger

    with pytest.raises(SystemExit) as restarted:
        lift_dagger.main([f"--config={config}", "--only=actor", "--interval=2"])
    assert restarted.value.code == 0, (workdir / "actor.log").read_text()[-3000:]
    after = read_jsonl(log)
    indices = [r["rollout"] for r in after]
    assert indices == list(range(len(after)))  # continues where it was, no rollout repeated
    assert after[: len(before)] == before
    samples = [r["online_samples"] for r in after]
    assert samples == sorted(samples) and samples[-1] >= 250  # the sample count continues

    from lerobot_lift.data.recorder import episode_info

    ds, intervention, _ = _online_frames(workdir)
    keys = [
        (episode_info(ds.meta, e)["rollout"], episode_info(ds.meta, e)["segment"])
        for e in range(ds.num_episodes)
    ]
    assert len(keys) == len(set(keys))  # no episode duplicated
    logged = {(r["rollout"], s) for r in after for s in range(len(r["episodes"]))}
    assert logged <= set(keys)  # every episode a finished rollout reported is there
    assert ds.num_frames == sum(ds.meta.episodes["length"]) == len(intervention)


def test_learner_killed_and_restarted_resumes_from_its_checkpoint(assets, tmp_path):
    workdir = tmp_path / "run"
    config = _config(assets, workdir, preset="lift_offline", mode="offline", learner__steps=45)
    cfg = DAggerConfig.load(config)
    first = subprocess.Popen(
        [sys.executable, "-m", "lerobot_lift.online.learner", "--config", str(config)],
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    channel = CheckpointChannel(cfg.channel_root)
    _wait_for(lambda: channel.latest() is not None and channel.latest().step >= 15)
    _wait_for(lambda: any(r["step"] > 16 for r in read_jsonl(cfg.learner_trace)))
    os.killpg(first.pid, signal.SIGKILL)
    first.wait()
    wait_until_run_gone(cfg.workdir)  # its learner too, before another learner resumes its checkpoints
    resumed_from = int((cfg.learner_dir / "checkpoints" / "last").resolve().name)
    log = _learner(config)
    steps = [r["step"] for r in read_jsonl(cfg.learner_trace)]
    assert steps == list(range(1, 46))  # each step once: the killed tail was dropped and redone
    assert resumed_from >= 15 and "Resuming" in log
    assert channel.latest().step == 45


def _adaptive_w_on(l_on: float, l_off: float, alpha: float = 1.5) -> float:
    w = math.exp(alpha * l_on) / (math.exp(alpha * l_on) + math.exp(l_off))
    return min(0.8, max(0.2, w))


def test_learner_w_on_follows_the_adaptive_formula_on_its_logged_losses(assets, tmp_path):
    window = 5
    config = _config(
        assets,
        tmp_path / "run",
        preset="lift_offline",
        mode="offline",
        learner__steps=25,
        learner__sampler={"kind": "adaptive", "window": window},
    )
    cfg = DAggerConfig.load(config)
    _learner(config)
    trace = read_jsonl(cfg.learner_trace)
    assert len(trace) == 25
    checked = 0
    # accelerate's DataLoaderShard reads one batch ahead, so step s's batch is drawn when the losses of
    # steps <= s - 2 are committed: the window of trace entry j (step j + 1) ends at entry j - 2.
    for j, entry in enumerate(trace):
        past = trace[max(0, j - 1 - window) : max(0, j - 1)]
        on = [e["loss_online"] for e in past if "loss_online" in e]
        off = [e["loss_offline"] for e in past if "loss_offline" in e]
        if not on or not off:
            assert entry["w_on"] == pytest.approx(0.5)  # initial_w_on until both sources reported
            continue
        assert entry["w_on"] == pytest.approx(_adaptive_w_on(np.mean(on), np.mean(off)), abs=1e-6), j
        checked += 1
    assert checked >= 15


@pytest.mark.parametrize("preset", sorted(p.stem for p in (REPO_ROOT / "configs" / "dagger").glob("*.json")))
def test_each_preset_loads_and_runs_one_learner_step(assets, tmp_path, preset):
    config = _config(assets, tmp_path / preset, preset=preset, learner__steps=1, learner__push_every=1)
    cfg = DAggerConfig.load(config)
    if cfg.mode == "online":
        from lerobot_lift.online.dagger import ensure_online_dataset

        ensure_online_dataset(cfg)
    _learner(config)
    latest = CheckpointChannel(cfg.channel_root).latest()
    assert latest is not None and latest.step == 1
    saved = json.loads((latest.path / "config.json").read_text())
    assert saved["force_mode"] == cfg.policy_overrides["force_mode"]


@pytest.mark.parametrize("trackio", [False, True])
def test_learner_turns_lerobots_trackio_off_unless_asked(assets, tmp_path, trackio):
    from lerobot_lift.online.learner import train_config

    cfg = DAggerConfig.from_dict(
        {
            "name": "t",
            "task": "book_insertion",
            "workdir": str(tmp_path),
            "offline": {"repo_id": "local/dv", "root": str(tmp_path / "dv")},
            "initial_policy": str(assets["stage1"]),
            "learner": {"trackio": trackio},
        }
    )
    train = train_config(cfg).to_dict()
    assert train["trackio"]["enable"] is trackio
    assert not any(key.startswith("wandb") for key in train)
