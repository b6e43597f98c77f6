"""``lift_dagger`` on LeRobot's sim robot with the sim's scripted operator: the one DAgger loop.

``lift-dagger``'s actor is this loop (``lerobot_lift.rollout.actor``); here it runs in process, through
LeRobot's own rollout context. Its rollouts are checked against a direct gymnasium loop that steps the env
with the policy's or the corrector's action (the loop the project's own actor used to run), on the same
seeds: the same D_f frames and the same rollout outcomes.
"""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lift_test_utils import dagger_config, run_entry_point_in_process, run_sim_actor

from lerobot_lift.data.recorder import episode_info
from lerobot_lift.keys import ENV_REASON, ENV_SCORE
from lerobot_lift.online.bundle import PolicyBundle
from lerobot_lift.online.corrector import CorrectorConfig, ScriptedCorrector
from lerobot_lift.online.rollout_log import read_jsonl
from lerobot_lift.sim import make_env
from lerobot_lift.sim.experts import make_expert
from lerobot_lift.sim.tasks import TASKS


def reference_rollouts(stage1, task: str, seed: int, rollouts: int, max_steps: int):
    """The retired actor's loop: per step the policy proposes, the corrector may take over; corrections are
    kept as (state, wrench, action) segments. Returns ([segments per rollout], [(reason, score, steps)])."""
    bundle = PolicyBundle.load(stage1, 0)
    env = make_env(task, image_size=32, max_episode_steps=max_steps)
    corrector = ScriptedCorrector(
        make_expert(env), CorrectorConfig(), safety_threshold=env.unwrapped.safety_wrench_threshold
    )
    text = TASKS[task].description
    torch.manual_seed(0)
    segments, outcomes = [], []
    for r in range(rollouts):
        bundle.policy.reset()
        corrector.reset()
        obs, info = env.reset(seed=seed + r)
        mine, current, steps = [], [], 0
        while True:
            proposal = bundle.act(obs, text)
            decision = corrector.step(env, obs, proposal, info)
            if decision.take_over:
                current.append((obs["agent_pos"].copy(), obs["wrench"].copy(), decision.action.copy()))
                action = decision.action
            else:
                if current:  # handed back: a segment, and the policy starts a new chunk
                    mine.append(current)
                    current = []
                    bundle.policy.reset()
                action = proposal
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            if terminated or truncated:
                break
        if current:
            mine.append(current)
        segments.append(mine)
        outcomes.append((info[ENV_REASON], float(info[ENV_SCORE]), steps))
    env.close()
    return segments, outcomes


def _frames(root, episodes):
    ds = LeRobotDataset("local/x", root=root)
    out = []
    for ep in episodes:
        start, end = (
            int(ds.meta.episodes[ep]["dataset_from_index"]),
            int(ds.meta.episodes[ep]["dataset_to_index"]),
        )
        out.append([ds[i] for i in range(start, end)])
    return ds, out


def test_the_sim_robot_loop_records_what_the_direct_env_loop_records_on_the_same_seeds(
    tmp_path, book_stage_one
):
    cfg = dagger_config(tmp_path, book_stage_one, max_rollouts=2, max_steps=40, max_online_samples=None)
    run_sim_actor(cfg)
    records = read_jsonl(cfg.actor_dir / "rollouts.jsonl")
    segments, outcomes = reference_rollouts(book_stage_one["stage1"], "book_insertion", 1000, 2, 40)

    assert [(r["reason"], r["score"], r["steps"]) for r in records] == [
        (reason, pytest.approx(score), steps) for reason, score, steps in outcomes
    ]
    assert [len(r["episodes"]) for r in records] == [len(s) for s in segments]
    assert any(segments), "the corrector never took over: the comparison would be vacuous"
    ds, frames = _frames(cfg.online_root, [e for r in records for e in r["episodes"]])
    expected = [seg for rollout in segments for seg in rollout]
    assert [len(f) for f in frames] == [len(s) for s in expected]
    for got, want in zip(frames, expected, strict=True):
        for frame, (state, wrench, action) in zip(got, want, strict=True):
            np.testing.assert_array_equal(frame["observation.state"].numpy(), state)
            np.testing.assert_array_equal(frame["observation.wrench"].numpy(), wrench)
            np.testing.assert_array_equal(frame["action"].numpy(), action)
            assert frame["intervention"].item() == 1.0 and frame["has_force"].item() == 1.0
    for r in records:
        for k, ep in enumerate(r["episodes"]):
            info = episode_info(ds.meta, ep)
            assert (info["rollout"], info["segment"]) == (r["rollout"], k)
            assert info["checkpoint_step"] == 0 and info["source"] == "lift_dagger"
    assert records[-1]["online_samples"] == ds.meta.total_frames == sum(r["interventions"] for r in records)


def test_the_actor_stops_at_its_sample_budget_cutting_the_correction_there(tmp_path, book_stage_one):
    cfg = dagger_config(tmp_path, book_stage_one, max_online_samples=25, max_steps=30)
    _, strategy = run_sim_actor(cfg)
    records = read_jsonl(cfg.actor_dir / "rollouts.jsonl")
    assert records[-1]["reason"] == "sample_budget" and records[-1]["online_samples"] == 25
    assert all(r["reason"] in ("time_limit", "success", "safety_wrench") for r in records[:-1])
    assert LeRobotDataset("local/x", root=cfg.online_root).meta.total_frames == 25
    summary = json.loads((cfg.actor_dir / "actor_summary.json").read_text())
    assert summary["online_samples"] == 25 and summary["stop_reason"] == "sample_budget"
    assert summary["next_rollout"] == len(records) == strategy.rollouts.next_index


def test_a_stop_mid_correction_saves_the_open_segment_and_logs_the_rollout_as_interrupted(
    tmp_path, book_stage_one
):
    cfg = dagger_config(tmp_path, book_stage_one, max_rollouts=3, max_steps=40, max_online_samples=None)
    stop = threading.Event()

    def prepare(ctx, strategy):
        # Stop at the 6th corrected frame (as a SIGINT would set LeRobot's shutdown event).
        real = strategy.dataset.add_frame

        def add_frame(frame):
            real(frame)
            if strategy.dataset.recorder.pending_frames == 6:
                stop.set()

        strategy.dataset.add_frame = add_frame

    run_sim_actor(cfg, stop=stop, prepare=prepare)
    records = read_jsonl(cfg.actor_dir / "rollouts.jsonl")
    assert records[-1]["reason"] == "interrupted" and records[-1]["interrupted"] is True
    ds = LeRobotDataset("local/x", root=cfg.online_root)
    last = records[-1]["episodes"][-1]
    assert ds.meta.episodes[last]["length"] == 6  # the open correction, whole
    assert episode_info(ds.meta, last)["reason"] == "interrupted"
    assert len(records) < 3  # no rollout after the stop


def test_a_killed_rollouts_saved_segments_are_logged_as_killed_and_the_next_run_resumes_after_it(
    tmp_path, book_stage_one
):
    cfg = dagger_config(tmp_path, book_stage_one, max_rollouts=1, max_steps=20, max_online_samples=None)
    run_sim_actor(cfg)
    # What a kill leaves: rollout 1's first segment saved, no line for it.
    from lerobot_lift.data.frames import dataset_frame
    from lerobot_lift.data.recorder import ForceEpisodeRecorder

    recorder = ForceEpisodeRecorder.open(cfg.online_root)
    env = make_env("book_insertion", image_size=32)
    obs, _ = env.reset(seed=1)
    for _ in range(4):
        recorder.add_frame(
            dataset_frame(obs, np.zeros(7, np.float32), "t", has_force=True, intervention=True)
        )
    killed = recorder.save_episode({"rollout": 1, "segment": 0, "reason": "handback", "checkpoint_step": 0})
    recorder.finalize()
    env.close()

    cfg.actor.max_rollouts = 3
    run_sim_actor(cfg)
    records = read_jsonl(cfg.actor_dir / "rollouts.jsonl")
    assert [r["rollout"] for r in records] == [0, 1, 2]
    assert (
        records[1]["reason"] == "killed"
        and records[1]["episodes"] == [killed]
        and records[1]["score"] is None
    )
    ds = LeRobotDataset("local/x", root=cfg.online_root)
    named = [e for r in records for e in r["episodes"]]
    assert sorted(named) == list(range(ds.meta.total_episodes))  # every episode named by one rollout


def test_every_kth_rollout_is_filmed_and_each_rollout_goes_to_trackio_when_asked(
    tmp_path, book_stage_one, monkeypatch
):
    logged = []

    class FakeTrackio:
        @staticmethod
        def init(**kwargs):
            logged.append(("init", kwargs["name"], kwargs["project"]))

        @staticmethod
        def log(values, step):
            logged.append(("log", step, values))

        @staticmethod
        def finish():
            logged.append(("finish",))

    monkeypatch.setitem(__import__("sys").modules, "trackio", FakeTrackio)
    cfg = dagger_config(
        tmp_path,
        book_stage_one,
        max_rollouts=3,
        max_steps=12,
        max_online_samples=None,
        film_every=2,
        trackio=True,
    )
    run_sim_actor(cfg)
    films = sorted(p.name for p in (cfg.actor_dir / "films").glob("*.png"))
    assert films == ["rollout_00000.png", "rollout_00002.png"]
    assert logged[0][:2] == ("init", "t-actor") and logged[-1] == ("finish",)
    steps = [entry[1] for entry in logged if entry[0] == "log"]
    assert steps == [0, 1, 2]
    assert all("actor/score" in entry[2] for entry in logged if entry[0] == "log")


@pytest.mark.parametrize("task", sorted(TASKS))
def test_lerobot_rollout_runs_lift_dagger_on_the_sim_robot_of_each_task(
    tmp_path, book_stage_one, task, monkeypatch, capfd
):
    """The command a user types, on each task's sim robot: corrections land in a D_f the learner's reader
    opens, and the checkpoint the channel holds is swapped in at start. ``lerobot-rollout``'s own entry point
    (plugin discovery, then the rollout) on the command line, in this process; the command in a fresh
    interpreter runs in tests/test_docs_shell.py (the README's: this strategy, robot and operator)."""
    import shutil

    from lerobot.scripts import lerobot_rollout

    from lerobot_lift.data.growing import GrowingLeRobotDataset
    from lerobot_lift.online.checkpoints import CheckpointChannel

    learner = tmp_path / "learner_ckpt"
    shutil.copytree(book_stage_one["stage1"], learner)
    CheckpointChannel(tmp_path / "channel").publish(learner, step=5)
    args = {
        "strategy.type": "lift_dagger",
        "strategy.input_device": "teleop",
        "strategy.online_root": str(tmp_path / "df"),
        "strategy.online_repo_id": "local/df",
        "strategy.use_videos": "false",
        "strategy.channel_root": str(tmp_path / "channel"),
        "strategy.max_rollouts": "2",
        "robot.type": "sim",
        "robot.env.type": "lift",
        "robot.env.task": task,
        "robot.env.image_size": "32",
        "robot.env.episode_length": "15",
        "teleop.type": "lift_sim_operator",
        "policy.path": str(book_stage_one["stage1"]),
        "fps": "10",
        "device": "cpu",
        "play_sounds": "false",
    }
    capfd.readouterr()
    argv = ["lerobot-rollout", *(f"--{k}={v}" for k, v in args.items())]
    run_entry_point_in_process(monkeypatch, lerobot_rollout.main, argv)
    out = capfd.readouterr()
    assert "running checkpoint step 5" in out.err + out.out
    records = read_jsonl(tmp_path / "actor" / "rollouts.jsonl")
    assert [r["rollout"] for r in records] == [0, 1] and all(r["checkpoint_step"] == 5 for r in records)
    assert all(r["steps"] == 15 or r["reason"] != "time_limit" for r in records)
    df = GrowingLeRobotDataset("local/df", tmp_path / "df")
    assert len(df) == records[-1]["online_samples"] > 0
    frame = df[len(df) - 1]
    assert frame["intervention"].item() == 1.0 and frame["has_force"].item() == 1.0
    assert frame["observation.state"].shape == (7,) and frame["observation.wrench"].shape == (6,)
    assert tuple(df.meta.features["observation.images.wrist"]["shape"]) == (32, 32, 3)
    assert episode_info(df.meta, 0)["checkpoint_step"] == 5


def test_the_actor_is_the_lerobot_rollout_command_it_prints(tmp_path, book_stage_one, monkeypatch):
    """``lift-dagger --dry-run`` prints the actor as a lerobot-rollout command line: parsed by LeRobot's own
    parser, it is the rollout config the actor runs."""
    import shlex
    import sys

    import draccus
    from lerobot.configs import parser
    from lerobot.rollout.configs import RolloutConfig

    from lerobot_lift.rollout.actor import command, rollout_config

    cfg = dagger_config(tmp_path, book_stage_one, max_online_samples=50, max_steps=40, film_every=3)
    cfg.policy_overrides = {"force_mode": "newest_frame"}
    cfg.actor.corrector.stall_steps = 12

    def identity(config):
        return config

    identity.__annotations__["config"] = RolloutConfig  # draccus reads the type (no string annotations)
    parse = parser.wrap()(identity)
    monkeypatch.setattr(sys, "argv", shlex.split(command(cfg)))
    assert draccus.encode(parse()) == draccus.encode(rollout_config(cfg))
