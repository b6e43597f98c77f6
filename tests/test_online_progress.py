"""The loop made visible (issue 15): the actor's film strips, its metrics to trackio, the periodic evaluation.

Tiny: the actor is the real sim actor on the tiny stage one with an operator that always takes over; trackio
is a fake module (no tracking happens in tests); the evaluator's rollouts are replaced by a fixed result, its
scheduling, logs and figure are the real ones.
"""

from __future__ import annotations

import json
import sys
import types

import pytest
from lift_test_utils import run_stand_in_actor

from lerobot_lift.online.checkpoints import CheckpointChannel
from lerobot_lift.online.config import DAggerConfig, DAggerConfigError
from lerobot_lift.online.evaluate import EvalResult
from lerobot_lift.online.progress import EVALUATION_LOG, ActorTracker, BackgroundEvaluation, PeriodicEvaluator


def _cfg(workdir, **sections) -> DAggerConfig:
    data = {
        "name": "t",
        "task": "book_insertion",
        "workdir": str(workdir),
        "offline": {"repo_id": "local/dv", "root": str(workdir / "dv")},
        "initial_policy": str(workdir / "stage1"),
        "env": {"image_size": 32},
    }
    data.update(sections)
    return DAggerConfig.from_dict(data)


def test_actor_saves_a_film_strip_every_k_rollouts_and_tracks_nothing_by_default(tmp_path, book_stage_one):
    cfg = _cfg(
        tmp_path / "run",
        actor={"max_rollouts": 3, "max_steps": 6, "film_every": 2, "max_online_samples": None},
        initial_policy=str(book_stage_one["stage1"]),
    )
    strategy = run_stand_in_actor(cfg)
    films = sorted(p.name for p in (cfg.actor_dir / "films").glob("*.png"))
    assert films == ["rollout_00000.png", "rollout_00002.png"]
    assert all((cfg.actor_dir / "films" / f).stat().st_size > 1000 for f in films)
    assert strategy.rollouts.on_rollout is None  # actor.trackio is off unless asked for


def test_actor_tracker_logs_each_rollouts_numbers_to_trackio_in_lerobots_project(tmp_path, monkeypatch):
    calls: dict[str, list] = {"init": [], "log": [], "finish": []}
    fake = types.ModuleType("trackio")
    fake.init = lambda **kw: calls["init"].append(kw)
    fake.log = lambda metrics, step=None: calls["log"].append((metrics, step))
    fake.finish = lambda: calls["finish"].append(True)
    monkeypatch.setitem(sys.modules, "trackio", fake)
    cfg = _cfg(tmp_path / "run", actor={"trackio": True})
    tracker = ActorTracker(cfg.name, cfg.to_dict())
    tracker({"rollout": 4, "score": 0.5, "interventions": 3, "reason": "success", "is_success": True})
    tracker.finish()
    (init,) = calls["init"]
    assert init["project"] == "lerobot" and init["name"] == "t-actor" and init["config"]["actor"]["trackio"]
    assert calls["log"] == [({"actor/score": 0.5, "actor/interventions": 3.0, "actor/is_success": 1.0}, 4)]
    assert calls["finish"] == [True]


def test_periodic_evaluation_scores_the_initial_policy_then_every_n_steps_and_draws_the_curve(
    tmp_path, monkeypatch
):
    cfg = _cfg(tmp_path / "run", evaluation={"every": 10, "rollouts": 2})
    cfg.root.mkdir(parents=True)
    scored = []

    def fake_evaluate(path, task, env_kwargs, n_rollouts, overrides, device, max_steps):
        scored.append(str(path))
        return EvalResult(
            0.25 * len(scored), 0.5, [0.0] * n_rollouts, ["time_limit"] * n_rollouts, [1] * n_rollouts, 0.1
        )

    monkeypatch.setattr("lerobot_lift.online.evaluate.evaluate_checkpoint", fake_evaluate)
    trace = [{"step": s, "online_frames": 3 * s} for s in range(1, 21)]
    cfg.learner_trace.write_text("".join(json.dumps(r) + "\n" for r in trace))
    model = tmp_path / "model"
    model.mkdir()
    (model / "config.json").write_text("{}")
    channel = CheckpointChannel(cfg.channel_root)
    ev = PeriodicEvaluator(cfg)

    assert ev.maybe_run()["step"] == 0 and scored == [cfg.initial_policy]  # the initial policy first
    assert ev.maybe_run() is None  # nothing published yet
    channel.publish(model, 10)
    assert ev.maybe_run() == {
        "step": 10,
        "online_samples": 30,
        "mean_score": 0.5,
        "success_rate": 0.5,
        "rollouts": 2,
        "seconds": 0.1,
    }
    channel.publish(model, 15)
    assert ev.maybe_run() is None  # 15 < 10 + every
    channel.publish(model, 20)
    assert ev.maybe_run()["online_samples"] == 60
    assert [r["step"] for r in ev.results()] == [0, 10, 20]
    assert (cfg.root / "evaluation.png").stat().st_size > 1000
    assert PeriodicEvaluator(cfg).maybe_run() is None  # resumed: nothing scored twice
    assert len((cfg.root / EVALUATION_LOG).read_text().splitlines()) == 3


def test_background_evaluation_never_holds_up_the_loop_and_hands_each_record_over_once():
    import threading

    release = threading.Event()
    scored = []

    class Evaluator:  # due until two checkpoints are scored; scoring waits for the test's release
        def due(self):
            return (len(scored) * 10, "ckpt") if len(scored) < 2 else None

        def maybe_run(self):
            release.wait()
            scored.append(len(scored) * 10)
            return {"step": scored[-1]}

    bg = BackgroundEvaluation(Evaluator())
    assert bg.poll() is None and bg.running  # started, and the poll returned while it scores
    assert bg.poll() is None and bg.running  # still scoring: not waited for, no second one started
    release.set()
    assert bg.finish() == {"step": 0} and not bg.running
    assert bg.poll() is None  # the next one due starts
    assert bg.finish() == {"step": 10}
    assert bg.poll() is None and not bg.running and bg.finish() is None  # nothing due: nothing runs
    assert scored == [0, 10]


def test_background_evaluation_survives_a_failing_evaluator(caplog):
    class Broken:
        def due(self):
            return (0, "ckpt")

        def maybe_run(self):
            raise RuntimeError("plot backend gone")

    calls = []
    broken = Broken()
    broken.maybe_run = lambda: calls.append(1) or Broken.maybe_run(broken)
    bg = BackgroundEvaluation(broken)
    bg.poll()
    assert bg.finish() is None and "evaluation: failed; turned off" in caplog.text
    bg.poll()  # still due, but it would only fail again: not retried at every poll
    assert bg.finish() is None and bg.failed and calls == [1]


def test_periodic_evaluation_is_off_by_default_and_refuses_a_negative_period(tmp_path):
    assert PeriodicEvaluator(_cfg(tmp_path / "run")).due() is None
    path = tmp_path / "run.json"
    path.write_text(json.dumps(_cfg(tmp_path / "run").to_dict()))
    with pytest.raises(DAggerConfigError, match=r"evaluation\.every must be an int >= 0 \(0: off\), got -1"):
        DAggerConfig.load(path, ["evaluation.every=-1"])  # as lift-dagger --set reads it


def test_a_checkpoint_that_cannot_be_scored_is_logged_and_skipped_not_retried(tmp_path, monkeypatch):
    cfg = _cfg(tmp_path / "run", evaluation={"every": 10})
    cfg.root.mkdir(parents=True)
    calls = []

    def failing(path, *args, **kwargs):
        calls.append(path)
        raise FileNotFoundError(f"no policy at {path}")

    monkeypatch.setattr("lerobot_lift.online.evaluate.evaluate_checkpoint", failing)
    ev = PeriodicEvaluator(cfg)
    assert ev.maybe_run() is None and ev.maybe_run() is None
    assert len(calls) == 1  # not retried at every progress line
    assert ev.results() == [{"step": 0, "error": f"no policy at {cfg.initial_policy}"}]
