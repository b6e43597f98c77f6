"""Reactive LIFT over LeRobot's policy server (``lerobot-policy-server``, Zenoh on loopback).

The server keeps the cached prefix per session and refreshes the action from the wrench each request brings;
its actions equal in-process ``select_action``'s, on the same observations (``inference_seed`` fixes the
noise in both processes). A client that disappears leaves the next session a reset policy; a server that goes
away is reported by the client, which sends nothing stale.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import torch
from lift_test_utils import run_entry_point_in_process, untrained_stage_one

from lerobot_lift.online.rollout_log import read_jsonl
from lerobot_lift.rollout.serving import sim_server_config

TASK = "book_insertion"
TEXT = "insert the book into the shelf slot"
MODES = ("reactive", "newest_frame", "single_frame", "none")


@pytest.fixture(scope="module")
def seeded(book_stage_one, tmp_path_factory):
    """Tiny LIFT checkpoints of every force mode with a fixed inference seed (same noise in any process)."""
    root = tmp_path_factory.mktemp("served")
    out = {}
    for mode in MODES:
        torch.manual_seed(0)
        out[mode] = untrained_stage_one(root / mode, book_stage_one["dv"], force_mode=mode, inference_seed=7)
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``lerobot-policy-server`` in a subprocess, serving one checkpoint to the lift sim robot."""

    def __init__(self, ckpt: Path, workdir: Path, idle_timeout_s: float = 2.0) -> None:
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.config = sim_server_config(
            TASK, str(ckpt), self.endpoint, image_size=32, idle_timeout_s=idle_timeout_s
        )
        path = workdir / f"server_{uuid.uuid4().hex[:6]}.json"
        path.write_text(json.dumps(self.config))
        self.log = path.with_suffix(".log")
        exe = Path(sys.executable).parent / "lerobot-policy-server"
        self.proc = subprocess.Popen(
            [str(exe), f"--config_path={path}"], stdout=self.log.open("w"), stderr=subprocess.STDOUT
        )
        deadline = time.monotonic() + 600  # a guard against hangs only
        while "Policy server ready" not in self.log.read_text():
            assert self.proc.poll() is None, self.log.read_text()[-3000:]
            assert time.monotonic() < deadline, "the server did not come up"
            time.sleep(0.2)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def _specs(config):
    from lerobot.inference import FeatureSpec

    def spec(d):
        return FeatureSpec(
            d["name"],
            tuple(d["shape"]),
            d["dtype"],
            kind=d["kind"],
            names=tuple(d["names"]),
            semantics=d["semantics"],
        )

    return tuple(spec(d) for d in config["features"]), spec(config["action_feature"])


def _client(server: Server, timeout_s: float = 120):
    """A client admitted to the server's session; retried while the server still cleans up a previous one."""
    from lerobot.inference import RemoteInferenceConfig
    from lerobot.remote_inference import RemoteClient
    from lerobot.remote_inference.protocol import AdmissionDeniedError

    features, action = _specs(server.config)
    config = RemoteInferenceConfig(
        endpoint=server.endpoint, deployment="lift", semantics="lift-delta-v1", chunk_merge="append"
    )
    deadline = time.monotonic() + timeout_s
    while True:
        client = RemoteClient.connect(config)
        try:
            client.admit(
                features=features,
                action_feature=action,
                semantics="lift-delta-v1",
                action_interval=0.1,
                mode="chunk",
            )
            return client
        except AdmissionDeniedError:
            client.close()
            assert time.monotonic() < deadline, "the server never released the previous session"
            time.sleep(0.5)


def _request(client, frame: dict, t: int) -> np.ndarray:
    """One synchronous request: the served chunk's executed actions (execution_steps of them)."""
    from lerobot.inference import ExecutionMode
    from lerobot.inference.contracts import ObservationSnapshot
    from lerobot.inference.execution import ChunkRequest
    from lerobot.policies.rtc.action_queue import QueueSnapshot

    snapshot = ObservationSnapshot(frame, time.monotonic(), TEXT, observation_id=str(t))
    request = ChunkRequest(
        snapshot,
        QueueSnapshot(client.generation, 0, 0, None, None, ()),
        uuid.uuid4().hex,
        client.generation,
        ExecutionMode.CHUNK,
        0,
        time.monotonic(),
    )
    return client.infer(request).canonical_actions.numpy()


class InProcess:
    """The same checkpoint in this process, as the sim robot's rollout runs it (the env's wrench split first)."""

    def __init__(self, ckpt: Path) -> None:
        from lerobot.envs.factory import make_env_pre_post_processors
        from lerobot.policies.factory import make_pre_post_processors

        from lerobot_lift import LIFTPolicy
        from lerobot_lift.sim.lerobot_env import LIFTEnvConfig

        self.policy = LIFTPolicy.from_pretrained(ckpt).eval()
        self.policy.reset()
        self.pre, self.post = make_pre_post_processors(self.policy.config, pretrained_path=str(ckpt))
        env_pre, _ = make_env_pre_post_processors(LIFTEnvConfig(task=TASK, image_size=32), self.policy.config)
        self.pre.steps = [*env_pre.steps, *self.pre.steps]

    @torch.inference_mode()
    def act(self, frame: dict) -> np.ndarray:
        from lerobot.policies.utils import prepare_observation_for_inference

        batch = self.pre(
            prepare_observation_for_inference(dict(frame), torch.device("cpu"), TEXT, "lift_sim")
        )
        return self.post(self.policy.select_action(batch))[0].numpy()


def _sim_robot(tmp_path: Path, episode_length: int = 12):
    from lerobot.robots.sim_robot import SimRobot, SimRobotConfig
    from lerobot.utils.feature_utils import hw_to_dataset_features

    from lerobot_lift.sim.lerobot_env import LIFTEnvConfig

    env = LIFTEnvConfig(task=TASK, image_size=32, episode_length=episode_length)
    robot = SimRobot(SimRobotConfig(env=env, calibration_dir=tmp_path / "calibration"))
    robot.connect()
    return robot, hw_to_dataset_features(robot.observation_features, "observation")


def _frame(robot, features) -> dict:
    from lerobot.utils.feature_utils import build_dataset_frame

    return build_dataset_frame(features, robot.get_observation(), prefix="observation")


@pytest.mark.parametrize("mode", MODES)
def test_the_servers_runner_acts_as_in_process_select_action_in_every_force_mode(seeded, tmp_path, mode):
    """LeRobot's own deployment loader and runner (what the server runs per request), without the transport:
    a refreshing mode answers one refreshed action per request, a chunk mode its chunk."""
    import draccus
    from lerobot.inference import ExecutionMode
    from lerobot.inference.contracts import ObservationSnapshot
    from lerobot.remote_inference.configs import ServerConfig
    from lerobot.remote_inference.deployment import load_deployment

    config = sim_server_config(TASK, str(seeded[mode]), "tcp/127.0.0.1:1", image_size=32, warmup_calls=1)
    runner, _ = load_deployment(draccus.decode(ServerConfig, config))
    steps = runner.capabilities.execution_steps
    assert steps == (1 if mode in ("reactive", "newest_frame") else 10)
    local = InProcess(seeded[mode])
    robot, features = _sim_robot(tmp_path, episode_length=25)
    try:
        robot.start_episode(seed=5)
        served: list[np.ndarray] = []
        for _ in range(20):
            frame = _frame(robot, features)
            if not served:
                chunk = runner.predict(
                    ObservationSnapshot(frame, time.monotonic(), TEXT), mode=ExecutionMode.CHUNK
                )
                served = list(chunk.canonical_actions.numpy())
            remote = served.pop(0)
            np.testing.assert_allclose(remote, local.act(frame), atol=1e-5, rtol=0)
            robot.send_action(dict(zip(robot.action_features, remote.tolist(), strict=True)))
    finally:
        robot.disconnect()


@pytest.mark.slow
def test_a_served_reactive_lift_drives_the_sim_robot_through_an_episode_as_in_process(seeded, tmp_path):
    """Over the wire, tick by tick: each request carries the newest wrench, each reply is select_action's."""
    server = Server(seeded["reactive"], tmp_path)
    robot, features = _sim_robot(tmp_path)
    try:
        client = _client(server)
        local = InProcess(seeded["reactive"])
        robot.start_episode(seed=3)
        steps = 0
        while not robot.episode_ended:
            frame = _frame(robot, features)
            (remote,) = _request(client, frame, steps)
            np.testing.assert_allclose(remote, local.act(frame), atol=1e-5, rtol=0)
            robot.send_action(dict(zip(robot.action_features, remote.tolist(), strict=True)))
            steps += 1
        # The whole episode, to the env's own end: its 12-step limit or a task failure of the (untrained)
        # policy's making, e.g. the book let go in mid air.
        from lerobot_lift.rollout.episodes import sim_outcome

        reason, _, _ = sim_outcome(robot.latest)
        assert (reason == "time_limit" and steps == 12) or (reason != "time_limit" and 1 <= steps < 12), (
            reason
        )
        client.close()

        # A client gone without a word: the server releases its session, and the next starts from a reset policy.
        first = _client(server)
        robot.start_episode(seed=4)
        for t in range(3):
            _request(first, _frame(robot, features), t)
        first.transport.close()  # the process died: no close message, its presence token gone
        second = _client(server)
        fresh = InProcess(seeded["reactive"])
        frame = _frame(robot, features)
        np.testing.assert_allclose(_request(second, frame, 0)[0], fresh.act(frame), atol=1e-5, rtol=0)

        # The server goes away: the client says so, and hands out nothing more.
        server.stop()
        with pytest.raises((ConnectionError, TimeoutError), match=r"[Ss]erver presence|deadline"):
            for t in range(50):
                _request(second, frame, t)
                time.sleep(0.1)
    finally:
        robot.disconnect()
        server.stop()


@pytest.mark.slow
def test_lerobot_rollout_runs_lift_dagger_over_the_policy_server_and_ends_on_a_lost_server(
    seeded, tmp_path, monkeypatch, capfd
):
    """The LeRobot client path: lift_dagger on the sim robot with --inference.type=remote. One whole rollout
    with its corrections in D_f; then the server is killed mid-run: the rollout ends on LeRobot's fault,
    naming the server, with D_f whole. Both runs are ``lerobot-rollout``'s entry point on its command line in
    this process (the command in a fresh interpreter runs in tests/test_docs_shell.py, the README's); the
    server is ``lerobot-policy-server`` in its own process, killed as a machine going away would be."""
    import threading

    from lerobot.datasets import LeRobotDataset
    from lerobot.scripts import lerobot_rollout

    server = Server(seeded["reactive"], tmp_path, idle_timeout_s=10.0)

    def argv(rollouts: int) -> list[str]:
        args = {
            "strategy.type": "lift_dagger",
            "strategy.input_device": "teleop",
            "strategy.online_root": str(tmp_path / "df"),
            "strategy.online_repo_id": "local/df",
            "strategy.use_videos": "false",
            "strategy.log_dir": str(tmp_path / "actor"),
            "strategy.max_rollouts": str(rollouts),
            "robot.type": "sim",
            "robot.env.type": "lift",
            "robot.env.task": TASK,
            "robot.env.image_size": "32",
            "robot.env.episode_length": "20",
            "robot.calibration_dir": str(tmp_path / "calibration"),
            "teleop.type": "lift_sim_operator",
            "teleop.calibration_dir": str(tmp_path / "calibration"),
            "inference.type": "remote",
            "inference.endpoint": server.endpoint,
            "inference.deployment": "lift",
            "inference.semantics": "lift-delta-v1",
            "inference.chunk_merge": "append",
            "inference.action_timeout_s": "30",
            "fps": "10",
            "play_sounds": "false",
            "task": TEXT,
        }
        return ["lerobot-rollout", *(f"--{k}={v}" for k, v in args.items())]

    killed, ended = threading.Event(), threading.Event()

    def kill_the_server_after_the_next_rollout() -> None:
        deadline = time.monotonic() + 600  # a guard against hangs only
        while len(read_jsonl(tmp_path / "actor" / "rollouts.jsonl")) < 2:
            if ended.is_set() or time.monotonic() > deadline:
                return
            time.sleep(0.2)
        server.proc.kill()  # the server machine goes away
        killed.set()

    try:
        run_entry_point_in_process(monkeypatch, lerobot_rollout.main, argv(1))  # returns: no fault
        (record,) = read_jsonl(tmp_path / "actor" / "rollouts.jsonl")
        assert record["steps"] == 20 or record["reason"] != "time_limit"
        df = LeRobotDataset("local/df", root=tmp_path / "df")
        assert df.meta.total_frames == record["interventions"]

        killer = threading.Thread(target=kill_the_server_after_the_next_rollout, daemon=True)
        killer.start()
        capfd.readouterr()
        try:
            with pytest.raises(SystemExit) as exit_:  # the command's exit status
                run_entry_point_in_process(monkeypatch, lerobot_rollout.main, argv(100))
        finally:
            ended.set()
            killer.join()
        assert killed.is_set(), "the rollout ended before the server was killed"
        assert exit_.value.code == 1
        out = capfd.readouterr()
        log = out.err + out.out
        assert "Remote inference stopped" in log and "terminal fault" in log
        records = read_jsonl(tmp_path / "actor" / "rollouts.jsonl")
        assert [r["rollout"] for r in records] == list(range(len(records)))
        # The rollout open at the fault is logged with reason inference_fault, unless the fault came while a
        # correction (the operator's, not the server's) was finishing it.
        assert records[-1]["reason"] in ("inference_fault", "time_limit", "success", "safety_wrench")
        df = LeRobotDataset("local/df", root=tmp_path / "df")
        named = sorted(e for r in records for e in r["episodes"])
        assert named == list(range(df.meta.total_episodes))  # every correction whole, and logged once
    finally:
        server.stop()
