"""Issue 35, item 2: the lift env on LeRobot's env server. ``lerobot-env-server`` serves each task from its
committed config; LeRobot's ``RemoteVectorEnv``, ``lerobot-eval`` and sim robot over loopback Zenoh give what
the local env gives on the same seeds, bit for bit: observations (the wrench inside the state), rewards,
episode ends, the end reason and the graded score."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import draccus
import numpy as np
import pytest
import yaml

from lerobot_lift.sim import GYM_IDS
from lerobot_lift.sim.ending import end_reason
from lerobot_lift.sim.lerobot_env import LIFTEnvConfig
from lerobot_lift.sim.server_config import dump, server_config

ROOT = Path(__file__).resolve().parents[1]
TASKS = list(GYM_IDS)
STEPS = 30  # every episode below ends by then: the time limit, if nothing else


def env_config(task: str, **kw) -> LIFTEnvConfig:
    return LIFTEnvConfig(task=task, image_size=32, render_size=32, episode_length=STEPS, **kw)


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def client(endpoint: str):
    from lerobot.envs.configs import EnvClientConfig

    # Generous: the machine may be busy, and a first session builds the sim.
    return EnvClientConfig(endpoint=endpoint, handshake_timeout_s=120)


class Server:
    """``lerobot-env-server`` in its own process, ready once it logs that it serves."""

    def __init__(self, env: LIFTEnvConfig, tmp: Path, name: str):
        self.endpoint = free_endpoint()
        config = tmp / f"{name}.yaml"
        config.write_text(dump(server_config(env, endpoint=self.endpoint)))
        self.log = tmp / f"{name}.log"
        exe = Path(sys.executable).parent / "lerobot-env-server"
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        with open(self.log, "w") as out:
            self.proc = subprocess.Popen(
                [str(exe), f"--config_path={config}"], stdout=out, stderr=subprocess.STDOUT, env=env
            )

    def wait(self, timeout_s: float = 600) -> "Server":
        import time

        deadline = time.monotonic() + timeout_s  # a bound on a hang, not a timing the test depends on
        while "Serving gym task" not in self.log.read_text():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"lerobot-env-server did not start:\n{self.log.read_text()[-3000:]}")
            time.sleep(0.5)
        return self

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()


@pytest.fixture(scope="module")
def servers(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("env_server")
    started = {
        task: Server(env_config(task), tmp, task) for task in TASKS
    }  # started together, waited for in turn
    try:
        yield {task: server.wait() for task, server in started.items()}
    finally:
        for server in started.values():
            server.stop()


def test_the_committed_server_configs_are_the_env_configs():
    from lerobot.scripts.lerobot_env_server import EnvServerLaunchConfig

    for task in TASKS:
        committed = yaml.safe_load((ROOT / "configs/env/server" / f"{task}.yaml").read_text())
        assert committed == yaml.safe_load(dump(server_config(LIFTEnvConfig(task=task)))), task
        # as lerobot-env-server parses it (its own checks run in __post_init__)
        cfg = draccus.parse(
            EnvServerLaunchConfig, config_path=ROOT / "configs/env/server" / f"{task}.yaml", args=[]
        )
        assert cfg.sim.kwargs["gym_id"] == GYM_IDS[task] and cfg.deployment == "lift"


def _rollout(env, seeds, actions):
    """Reset with ``seeds`` and step ``actions`` (T, n, 7) until every env ended; what each step returned."""
    out = [env.reset(seed=seeds)]
    for a in actions:
        out.append(env.step(a))
        if all(out[-1][2] | out[-1][3]):
            break
    return out


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_a_remote_vector_env_steps_as_the_local_env_on_the_same_seeds(servers, task):
    from lerobot.envs.factory import make_task_env

    seeds = [11, 12]
    actions = np.random.default_rng(0).uniform(-1, 1, (STEPS + 1, 2, 7)).astype(np.float32)
    remote = make_task_env(env_config(task, server=client(servers[task].endpoint)), n_envs=2)
    local = make_task_env(env_config(task), n_envs=2)
    try:
        assert type(remote).__name__ == "RemoteVectorEnv" and type(local).__name__ == "LocalVectorEnv"
        got, want = _rollout(remote, seeds, actions), _rollout(local, seeds, actions)
    finally:
        remote.close()
        local.close()
    assert len(got) == len(want)
    for (obs_r, *rest_r), (obs_l, *rest_l) in zip(got, want, strict=True):
        assert obs_r.keys() == obs_l.keys()
        for key in obs_l:
            np.testing.assert_array_equal(obs_r[key], obs_l[key], err_msg=key)
        for got_r, want_l in zip(rest_r[:-1], rest_l[:-1], strict=True):  # reward, terminated, truncated
            np.testing.assert_array_equal(got_r, want_l)
        info_r, info_l = rest_r[-1], rest_l[-1]
        assert info_r["metrics"].keys() == info_l["metrics"].keys()
        for name in info_l["metrics"]:
            np.testing.assert_array_equal(info_r["metrics"][name], info_l["metrics"][name], err_msg=name)
        np.testing.assert_array_equal(info_r["is_success"], info_l["is_success"])
    # not vacuous: the wrench (the state's last six) moved, and each episode ended with a named reason
    states = np.stack([step[0]["observation.state"] for step in want])
    assert np.abs(np.diff(states[..., 7:], axis=0)).max() > 0
    final = want[-1][-1]["metrics"]
    reasons = [end_reason({k: float(v[i]) for k, v in final.items()}) for i in range(2)]
    assert all(reasons), reasons


@pytest.fixture(scope="module")
def act_policy_32(tmp_path_factory) -> Path:
    """The tiny ACT of the ``trivial_policy`` fixture at 32 px: lerobot-eval describes its env with the
    policy's image size, so this one runs on the module's book server."""
    from lift_test_utils import tiny_act_policy

    return tiny_act_policy(tmp_path_factory.mktemp("act_32") / "policy", task="book_insertion", image_size=32)


def _eval(monkeypatch, policy: Path, task: str, out: Path, *extra: str) -> dict:
    """``lerobot-eval``'s own function (``eval_main``) on this command line, in this process."""
    from lerobot.scripts import lerobot_eval
    from lift_test_utils import run_entry_point_in_process

    argv = [
        "lerobot-eval",
        f"--policy.path={policy}",
        "--policy.device=cpu",
        "--env.type=lift",
        f"--env.task={task}",
        "--env.image_size=32",  # the policy's
        "--env.render_size=32",
        f"--env.episode_length={STEPS}",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
        "--seed=3",
        # The envs step where they are built (the server's, or this process'): a worker process per env,
        # LeRobot's default, costs an interpreter each; the lift env in LeRobot's worker processes is
        # tests/test_policy_cli.py's lerobot-eval run.
        "--eval.use_async_envs=false",
        f"--output_dir={out}",
        *extra,
    ]
    run_entry_point_in_process(monkeypatch, lerobot_eval.eval_main, argv)
    return json.loads((out / "eval_info.json").read_text())


@pytest.mark.slow
# LeRobot's eval writes a served env's videos at the descriptor's float fps, which PyAV refuses, in its
# video threads (LeRobot 0.7.1; the command prints the same traceback to its stderr): not this test's subject.
@pytest.mark.filterwarnings(
    r"ignore:Exception in thread .*\(write_video\):pytest.PytestUnhandledThreadExceptionWarning"
)
def test_lerobot_eval_through_the_env_server_gives_the_local_episodes(
    servers, act_policy_32, tmp_path, monkeypatch
):
    """``lerobot-eval``'s function, on the command lines of a served and a local run, in this process (the
    command in a fresh interpreter runs in tests/test_policy_cli.py); the server is ``lerobot-env-server``
    in its own process, the module's book server (this env at 32 px)."""
    task = "book_insertion"
    server = servers[task]
    remote = _eval(
        monkeypatch, act_policy_32, task, tmp_path / "remote", f"--env.server.endpoint={server.endpoint}"
    )
    local = _eval(monkeypatch, act_policy_32, task, tmp_path / "local")

    def episodes(info):
        return [
            (ep["episode_ix"], ep["sum_reward"], ep["success"], end_reason(ep["metrics"]), ep["metrics"])
            for t in info["per_task"]
            for ep in t["metrics"]["per_episode"]
        ]

    assert episodes(remote) == episodes(local)
    assert len(episodes(local)) == 2 and all(e[3] for e in episodes(local))
    assert remote["overall"]["avg_sum_reward"] == local["overall"]["avg_sum_reward"]


@pytest.mark.slow
@pytest.mark.parametrize("task", ["book_insertion", "hanoi_ring"])
def test_the_sim_robot_on_the_env_server_reports_what_the_local_one_does(servers, task):
    from lerobot.robots.sim_robot import SimRobot, SimRobotConfig

    from lerobot_lift.rollout.episodes import sim_outcome
    from lerobot_lift.sim.layout import ACTION_NAMES

    def run(env_cfg):
        robot = SimRobot(SimRobotConfig(env=env_cfg, id="t"))
        robot.connect()
        rng = np.random.default_rng(1)
        trace, outcomes = [], []
        try:
            for seed in (5, 6):
                robot.start_episode(seed=seed)
                while not robot.episode_ended:
                    obs = robot.get_observation()
                    trace.append({k: np.asarray(v) for k, v in obs.items()})
                    robot.send_action(dict(zip(ACTION_NAMES, rng.uniform(-1, 1, 7).tolist(), strict=True)))
                outcomes.append(sim_outcome(robot.latest))
        finally:
            robot.disconnect()
        return trace, outcomes

    remote_trace, remote_outcomes = run(env_config(task, server=client(servers[task].endpoint)))
    local_trace, local_outcomes = run(env_config(task))
    assert remote_outcomes == local_outcomes
    assert len(remote_trace) == len(local_trace)
    for got, want in zip(remote_trace, local_trace, strict=True):
        assert got.keys() == want.keys()
        for key in want:
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    assert {"fx", "fy", "fz", "tx", "ty", "tz"} <= set(local_trace[0])  # the wrench, as the robot reports it


@pytest.mark.slow
def test_the_scripted_operator_refuses_a_sim_it_cannot_see(servers):
    """The sim operator reads the scene's privileged state; on the env server there is none here."""
    from lerobot.robots.sim_robot import SimRobot, SimRobotConfig

    from lerobot_lift.rollout.sim_operator import LIFTSimOperator, LIFTSimOperatorConfig

    robot = SimRobot(
        SimRobotConfig(
            env=env_config("book_insertion", server=client(servers["book_insertion"].endpoint)), id="t"
        )
    )
    robot.connect()
    try:
        with pytest.raises(ValueError, match="not on lerobot-env-server"):
            LIFTSimOperator(LIFTSimOperatorConfig()).attach(robot)
    finally:
        robot.disconnect()
