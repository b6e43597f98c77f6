"""Issue 12: what the online loop keeps through a stop, a kill and a failing learner."""

from __future__ import annotations

import signal
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from lerobot_lift.data.frames import dataset_frame
from lerobot_lift.data.recorder import ForceEpisodeRecorder, episode_info
from lerobot_lift.online import dagger
from lerobot_lift.online.actor import INTERRUPTED, KILLED, Actor, ActorSettings, stop_on_signals
from lerobot_lift.online.checkpoints import CheckpointChannel
from lerobot_lift.online.config import DAggerConfig
from lerobot_lift.online.corrector import Decision
from lerobot_lift.online.rollout_log import read_jsonl
from lerobot_lift.sim import make_env


def _cfg(tmp_path: Path, **learner) -> DAggerConfig:
    return DAggerConfig.from_dict(
        {
            "name": "t",
            "task": "book_insertion",
            "workdir": str(tmp_path / "run"),
            "offline": {"repo_id": "local/dv", "root": str(tmp_path / "dv")},
            "initial_policy": str(tmp_path / "stage1"),
            "env": {"image_size": 32},
            "learner": learner,
        }
    )


class _Bundle:
    """A policy that outputs zeros: these tests are about what the actor records, not what it learns."""

    step = 0

    def __init__(self, action_dim: int):
        self.policy = SimpleNamespace(reset=lambda: None)
        self._action = np.zeros(action_dim, np.float32)

    def act(self, observation: dict, task: str) -> np.ndarray:
        return self._action


class _Corrector:
    """Takes over from step ``start``; at step ``interrupt_at`` a SIGINT arrives (raised in process)."""

    def __init__(self, action: np.ndarray, start: int, interrupt_at: int):
        self.action, self.start, self.interrupt_at = action, start, interrupt_at
        self.t = 0

    def reset(self) -> None:
        self.t = 0

    def step(self, env, observation, policy_action, info) -> Decision:
        t, self.t = self.t, self.t + 1
        if t == self.interrupt_at:
            signal.raise_signal(signal.SIGINT)
        return Decision(
            take_over=t >= self.start, action=self.action, trigger="test" if t == self.start else None
        )


def _actor(cfg: DAggerConfig, corrector, env) -> Actor:
    dagger.ensure_online_dataset(cfg)
    actor = Actor(
        env,
        corrector,
        ForceEpisodeRecorder.open(cfg.online_root),
        CheckpointChannel(cfg.channel_root),
        cfg.actor_dir,
        None,
        ActorSettings(max_rollouts=3, max_steps=40),
    )
    actor.bundle = _Bundle(env.action_space.shape[0])
    return actor


def test_a_stop_mid_correction_saves_the_open_segment_and_logs_the_rollout_as_interrupted(tmp_path):
    cfg = _cfg(tmp_path)
    env = make_env(cfg.task, **cfg.env)
    action = np.zeros(env.action_space.shape, np.float32)
    actor = _actor(cfg, _Corrector(action, start=2, interrupt_at=6), env)
    try:
        with stop_on_signals(actor):
            actor.run()
    finally:
        actor.recorder.finalize()
        env.close()
    meta = ForceEpisodeRecorder.open(cfg.online_root)
    try:
        assert meta.num_episodes == 1 and meta.num_frames == 5  # steps 2..6: the SIGINT step is kept
        info = episode_info(meta.meta, 0)
        assert info["rollout"] == 0 and info["segment"] == 0 and info["reason"] == INTERRUPTED
    finally:
        meta.finalize()
    records = read_jsonl(cfg.actor_dir / "rollouts.jsonl")
    assert len(records) == 1  # no rollout after the stop
    assert records[0]["reason"] == INTERRUPTED and records[0]["interrupted"] is True
    assert records[0]["episodes"] == [0] and records[0]["online_samples"] == 5 and records[0]["steps"] == 7


def test_a_killed_rollouts_saved_segments_are_logged_on_restart_as_killed(tmp_path):
    cfg = _cfg(tmp_path)
    dagger.ensure_online_dataset(cfg)
    env = make_env(cfg.task, **cfg.env)
    try:
        # What a killed actor leaves: rollout 0 logged, rollout 1's first segment saved, no line for it.
        first = _actor(cfg, _Corrector(np.zeros(env.action_space.shape, np.float32), 0, -1), env)
        first.settings.max_rollouts, first.settings.max_steps = 1, 3
        first.run()
        obs, _ = env.reset(seed=1)
        for _ in range(4):
            first.recorder.add_frame(
                dataset_frame(
                    obs,
                    np.zeros(env.action_space.shape, np.float32),
                    first.task,
                    has_force=True,
                    intervention=True,
                )
            )
        first._save_segment(1, 0, reason="handback")
        first.recorder.finalize()

        second = _actor(cfg, _Corrector(np.zeros(env.action_space.shape, np.float32), 0, -1), env)
        second.recorder.finalize()
    finally:
        env.close()
    records = read_jsonl(cfg.actor_dir / "rollouts.jsonl")
    assert [r["rollout"] for r in records] == [0, 1] and second.next_rollout == 2
    assert records[1]["reason"] == KILLED and records[1]["episodes"] == [1]
    assert records[1]["interventions"] == 4 and records[1]["online_samples"] == 7
    # Every D_f episode is named by exactly one logged rollout.
    assert sorted(e for r in records for e in r["episodes"]) == [0, 1]


def _fake_commands(tmp_path: Path, learner_fails: int):
    """A learner that exits 1 its first ``learner_fails`` starts, then runs until stopped; an actor that
    ends once the learner has started ``learner_fails + 1`` times, or on SIGTERM, lift-dagger's stop for the
    actor (writing a marker)."""
    starts, stopped = tmp_path / "learner_starts", tmp_path / "actor_stopped"
    learner = textwrap.dedent(
        f"""
        import pathlib, signal, sys, time
        p = pathlib.Path({str(starts)!r})
        n = int(p.read_text()) + 1 if p.exists() else 1
        p.write_text(str(n))
        if n <= {learner_fails}:
            sys.exit(1)
        signal.signal(signal.SIGINT, lambda *_: sys.exit(0))
        time.sleep(300)
        """
    )
    actor = textwrap.dedent(
        f"""
        import pathlib, signal, sys, time
        starts, stopped = pathlib.Path({str(starts)!r}), pathlib.Path({str(stopped)!r})
        def stop(*_):
            stopped.write_text("1")
            sys.exit(0)
        signal.signal(signal.SIGTERM, stop)
        deadline = time.time() + 1800  # a guard against hangs only
        while time.time() < deadline:
            try:  # the learner may be writing the file (empty for an instant)
                if int(starts.read_text()) > {learner_fails}:
                    sys.exit(0)
            except (OSError, ValueError):
                pass
            time.sleep(0.05)
        sys.exit(2)
        """
    )
    cmds = {"learner": [sys.executable, "-c", learner], "actor": [sys.executable, "-c", actor]}
    return (lambda cfg, path: cmds), starts, stopped


def test_a_failing_learner_is_restarted_and_the_actor_keeps_running(tmp_path, monkeypatch, capsys):
    cfg = _cfg(tmp_path, max_restarts=3)
    cfg.root.mkdir(parents=True)
    fake, starts, stopped = _fake_commands(tmp_path, learner_fails=2)
    monkeypatch.setattr(dagger, "commands", fake)
    code = dagger._run_locked(cfg, cfg.root / "c.json", ["learner", "actor"], 0.05, [])
    out = capsys.readouterr().out
    assert code == 0 and int(starts.read_text()) == 3
    assert "restarting it (1/3)" in out and "restarting it (2/3)" in out
    assert not stopped.exists()  # the actor ran to its end, never stopped


def test_a_learner_failing_past_its_restarts_stops_the_actor_with_sigterm(tmp_path, monkeypatch, capsys):
    cfg = _cfg(tmp_path, max_restarts=2)
    cfg.root.mkdir(parents=True)
    fake, starts, stopped = _fake_commands(tmp_path, learner_fails=100)
    monkeypatch.setattr(dagger, "commands", fake)
    code = dagger._run_locked(cfg, cfg.root / "c.json", ["learner", "actor"], 0.05, [])
    out = capsys.readouterr().out
    assert code == 1 and int(starts.read_text()) == 3  # the first start and two restarts
    assert "restarting it (2/2)" in out and "learner exited with 1" in out
    assert stopped.exists()  # stopped by SIGTERM, so it saved its open segment


@pytest.mark.parametrize("value", [-1, "x", True])
def test_learner_max_restarts_must_be_a_non_negative_int(value):
    from lerobot_lift.online.config import DAggerConfigError, LearnerConfig

    with pytest.raises(DAggerConfigError, match=r"learner\.max_restarts"):
        LearnerConfig(max_restarts=value)


def test_a_ctrl_c_seen_twice_as_sigint_then_sigterm_is_one_stop_and_a_repeated_signal_aborts():
    """lift-dagger forwards its stop to the actor as SIGTERM, after the terminal's SIGINT."""
    asked = []
    fake = SimpleNamespace(stopping=False)

    def request_stop() -> None:
        asked.append(True)
        fake.stopping = True

    fake.request_stop = request_stop
    with stop_on_signals(fake):
        signal.raise_signal(signal.SIGINT)  # the terminal's Ctrl-C
        signal.raise_signal(signal.SIGTERM)  # lift-dagger's forwarded stop: not an abort
        assert asked == [True]
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)  # a second Ctrl-C: abort now


def test_mean_rollout_time_leaves_out_a_killed_rollouts_unknown_duration():
    from lerobot_lift.online.rollout_log import mean_rollout_s

    records = [{"duration_s": 2.0}, {"duration_s": None, "reason": KILLED}, {"duration_s": 4.0}]
    assert mean_rollout_s(records) == pytest.approx(3.0)
    assert mean_rollout_s([{"duration_s": None}]) == 0.0


def test_a_film_that_cannot_be_saved_does_not_lose_the_rollouts_log_line(tmp_path, monkeypatch):
    from lerobot_lift.online import progress

    def full_disk(self, path, title):
        raise OSError(28, "No space left on device", str(path))

    monkeypatch.setattr(progress.RolloutFilm, "save", full_disk)
    cfg = _cfg(tmp_path)
    env = make_env(cfg.task, **cfg.env)
    actor = _actor(cfg, _Corrector(np.zeros(env.action_space.shape, np.float32), 0, -1), env)
    actor.settings.max_rollouts, actor.settings.max_steps, actor.settings.film_every = 1, 3, 1
    try:
        actor.run()
    finally:
        actor.recorder.finalize()
        env.close()
    records = read_jsonl(cfg.actor_dir / "rollouts.jsonl")
    assert [r["rollout"] for r in records] == [0] and records[0]["episodes"] == [0]
