"""A bad wrench frame from the sim robot or a robot: held over a few ticks and recorded as no force, a dead
sensor ends the rollout (``sensor_fault``), a malformed observation stops the run; no corrected frame is lost."""

from __future__ import annotations

import math

import numpy as np
import pytest
from lerobot.datasets import LeRobotDataset
from lift_test_utils import dagger_config, run_sim_actor

from lerobot_lift.data.recorder import episode_info
from lerobot_lift.online.rollout_log import read_jsonl
from lerobot_lift.rollout.sensor import SensorFaultError, WrenchGuard

NAMES = ["fx", "fy", "fz", "tx", "ty", "tz"]


def _obs(fx: float) -> dict:
    return {"x": 0.1, **dict(zip(NAMES, [fx, 1.0, 2.0, 0.0, 0.0, 0.0], strict=True))}


def test_a_non_finite_wrench_is_held_at_the_last_good_reading_for_at_most_k_ticks():
    guard = WrenchGuard(NAMES, hold_steps=2)
    assert guard.check(_obs(5.0))["fx"] == 5.0
    for _ in range(2):
        held = guard.check(_obs(math.inf))
        assert held["fx"] == 5.0 and held["x"] == 0.1 and not guard.faulted
    assert guard.check(_obs(math.nan))["fx"] == 5.0 and guard.faulted  # the third bad tick in a row
    assert guard.check(_obs(7.0))["fx"] == 7.0 and not guard.faulted  # it reads again
    assert guard.dropped == 3
    fresh = WrenchGuard(NAMES)
    assert fresh.check(_obs(math.inf))["fx"] == 0.0  # nothing good yet: no force


def test_a_malformed_wrench_is_refused_by_name():
    guard = WrenchGuard(NAMES)
    with pytest.raises(SensorFaultError, match=r"no wrench component 'tz'"):
        guard.check({k: v for k, v in _obs(1.0).items() if k != "tz"})
    with pytest.raises(SensorFaultError, match=r"'fy' is ndarray .*not a number"):
        guard.check({**_obs(1.0), "fy": np.zeros(3)})
    with pytest.raises(ValueError, match="sensor_hold_steps must be an int >= 0"):
        WrenchGuard(NAMES, hold_steps=-1)


def _inject(ticks: set[int], change):
    """A prepare hook: the sim robot's observation at the given ticks (counted from the run's start) changed."""

    def prepare(ctx, strategy):
        robot = ctx.hardware.robot_wrapper.inner
        real = robot.get_observation
        count = {"tick": 0}

        def get_observation():
            obs = real()
            tick, count["tick"] = count["tick"], count["tick"] + 1
            return change(obs) if tick in ticks else obs

        robot.get_observation = get_observation

    return prepare


def _corrected_ticks(cfg):
    return sum(r["interventions"] for r in read_jsonl(cfg.actor_dir / "rollouts.jsonl"))


def test_a_short_dropout_is_recorded_as_no_force_and_the_rollout_goes_on(tmp_path, book_stage_one):
    cfg = dagger_config(tmp_path, book_stage_one, max_rollouts=1, max_steps=30, max_online_samples=None)
    run_sim_actor(cfg, prepare=_inject({12, 13}, lambda obs: {**obs, "fx": math.inf}))
    records = read_jsonl(cfg.actor_dir / "rollouts.jsonl")
    assert records[0]["reason"] == "time_limit" and records[0]["steps"] == 30
    ds = LeRobotDataset("local/x", root=cfg.online_root)
    has_force = np.asarray(ds.hf_dataset["has_force"]).reshape(-1)
    assert has_force.sum() == len(has_force) - 2  # the two dropped frames: no force, the rest measured
    dropped = np.flatnonzero(has_force == 0)
    assert np.all(np.asarray(ds.hf_dataset["observation.wrench"])[dropped] == 0)


def test_a_dead_sensor_ends_the_rollout_with_sensor_fault_keeping_its_corrected_frames(
    tmp_path, book_stage_one
):
    cfg = dagger_config(tmp_path, book_stage_one, max_rollouts=2, max_steps=30, max_online_samples=None)
    run_sim_actor(cfg, prepare=_inject(set(range(10, 20)), lambda obs: {**obs, "fz": math.nan}))
    records = read_jsonl(cfg.actor_dir / "rollouts.jsonl")
    assert (
        records[0]["reason"] == "sensor_fault" and records[0]["steps"] == 13
    )  # 3 ticks held, then the fault
    assert records[1]["rollout"] == 1  # the next rollout runs (its sensor reads again)
    ds = LeRobotDataset("local/x", root=cfg.online_root)
    first = records[0]["episodes"]
    assert first and episode_info(ds.meta, first[-1])["reason"] == "sensor_fault"
    assert ds.meta.total_frames == _corrected_ticks(cfg)  # every corrected frame kept


def test_a_malformed_observation_stops_the_run_by_name_after_saving_the_open_correction(
    tmp_path, book_stage_one
):
    cfg = dagger_config(tmp_path, book_stage_one, max_rollouts=2, max_steps=30, max_online_samples=None)
    with pytest.raises(SensorFaultError, match=r"malformed.*no wrench component 'tz'"):
        run_sim_actor(cfg, prepare=_inject({15}, lambda obs: {k: v for k, v in obs.items() if k != "tz"}))
    records = read_jsonl(cfg.actor_dir / "rollouts.jsonl")
    assert len(records) == 1 and records[0]["reason"] == "sensor_fault"
    ds = LeRobotDataset("local/x", root=cfg.online_root)
    assert ds.meta.total_frames == records[0]["interventions"] > 0
