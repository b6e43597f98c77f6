"""Issue 12: what the online loop keeps through a stop, a kill and a failing learner (the actor's own stop
and kill: test_rollout_sim.py)."""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import pytest
from lift_test_utils import paths_only_config

from lerobot_lift.online import dagger
from lerobot_lift.online.config import DAggerConfig
from lerobot_lift.online.rollout_log import KILLED, read_jsonl


def _cfg(tmp_path: Path, **learner) -> DAggerConfig:
    return paths_only_config(tmp_path, learner=learner)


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


@pytest.mark.slow
def test_a_ctrl_c_under_lift_dagger_sigint_then_sigterm_leaves_every_corrected_frame_logged_once(
    tmp_path, book_stage_one
):
    """The actor process (LeRobot's rollout) gets the terminal's SIGINT and lift-dagger's SIGTERM: the first
    stops the loop, the second exits at once; either way the open correction is saved and, once a restart has
    logged what a cut-short exit left (as every actor start does), every D_f episode is named by one rollout."""
    import signal
    import subprocess
    import time

    from lift_test_utils import dagger_config

    from lerobot_lift.data.recorder import ForceEpisodeRecorder
    from lerobot_lift.online.rollout_log import RolloutLog, log_killed_rollouts

    cfg = dagger_config(tmp_path, book_stage_one, max_rollouts=200, max_steps=30, max_online_samples=None)
    dagger.ensure_online_dataset(cfg)
    config = tmp_path / "run.json"
    cfg.save(config)
    actor = subprocess.Popen(
        [sys.executable, "-m", "lerobot_lift.rollout.actor", "--config", str(config)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    log = cfg.actor_dir / "rollouts.jsonl"
    deadline = time.monotonic() + 600  # a guard against hangs only
    while len(read_jsonl(log)) < 2 and actor.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    actor.send_signal(signal.SIGINT)
    actor.send_signal(signal.SIGTERM)
    assert actor.wait(timeout=300) in (0, 1)
    recorder = ForceEpisodeRecorder.open(cfg.online_root)
    meta = recorder.meta
    records = read_jsonl(log) + log_killed_rollouts(RolloutLog(cfg.actor_dir), meta)
    recorder.finalize()
    named = sorted(e for r in records for e in r["episodes"])
    assert named == list(range(meta.total_episodes))
    assert [r["rollout"] for r in records] == list(range(len(records)))
    assert meta.total_frames == sum(r["interventions"] for r in records if r["reason"] != KILLED) + sum(
        meta.episodes[e]["length"] for r in records if r["reason"] == KILLED for e in r["episodes"]
    )


def test_mean_rollout_time_leaves_out_a_killed_rollouts_unknown_duration():
    from lerobot_lift.online.rollout_log import mean_rollout_s

    records = [{"duration_s": 2.0}, {"duration_s": None, "reason": KILLED}, {"duration_s": 4.0}]
    assert mean_rollout_s(records) == pytest.approx(3.0)
    assert mean_rollout_s([{"duration_s": None}]) == 0.0


def test_a_film_that_cannot_be_saved_does_not_lose_the_rollouts_log_line(
    tmp_path, monkeypatch, book_stage_one
):
    from lift_test_utils import dagger_config, run_sim_actor

    from lerobot_lift.online import progress

    def full_disk(self, path, title):
        raise OSError(28, "No space left on device", str(path))

    monkeypatch.setattr(progress.RolloutFilm, "save", full_disk)
    cfg = dagger_config(
        tmp_path, book_stage_one, max_rollouts=2, max_steps=6, film_every=1, max_online_samples=None
    )
    run_sim_actor(cfg)
    records = read_jsonl(cfg.actor_dir / "rollouts.jsonl")
    assert [r["rollout"] for r in records] == [0, 1]
