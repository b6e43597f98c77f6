"""A reactive LIFT refresh served by ``lerobot-policy-server`` over loopback, against the same refresh in process.

The tiny reactive LIFT (32 px, the sim robot's features) runs in a server subprocess (Zenoh on
``tcp/127.0.0.1``) and in this process; each control tick's observation of a sim robot episode goes to both,
alternating which goes first, and both are timed per tick. Printed: the median per-tick time of each and
their difference, the time the wire adds to a tick (goal: <= 5 ms), and the largest action difference
(``inference_seed`` fixes the noise in both processes: it must be 0 up to float32 rounding).

Run::

    MUJOCO_GL=egl python benchmarks/remote_refresh.py               # 3 episodes of 40 ticks
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch
from _common import device_name, print_table, save_results, setup_threads

from lerobot_lift.threads import child_env

TASK = "book_insertion"


def _checkpoint(root: Path) -> Path:
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_lift import LIFTPolicy
    from lerobot_lift.policy.tiny import tiny_lift_config
    from lerobot_lift.scripts.lift_collect import CollectConfig, collect

    dv = root / "dv"
    collect(
        CollectConfig(
            task=TASK, num_episodes=1, root=str(dv), repo_id="local/dv", image_size=32, use_videos=False
        )
    )
    inputs = {
        "observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
        "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
        "observation.wrench": PolicyFeature(FeatureType.STATE, (6,)),
    }
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    config = tiny_lift_config(
        input_features=inputs, output_features=outputs, force_scale=10.0, inference_seed=7
    )
    torch.manual_seed(0)
    out = root / "ckpt"
    pre, post = make_pre_post_processors(
        config, dataset_stats=LeRobotDatasetMetadata("local/dv", root=dv).stats
    )
    for obj in (LIFTPolicy(config), pre, post):
        obj.save_pretrained(out)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--ticks", type=int, default=40)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    setup_threads(args.threads)
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.inference import ExecutionMode, FeatureSpec, RemoteInferenceConfig
    from lerobot.inference.contracts import ObservationSnapshot
    from lerobot.inference.execution import ChunkRequest
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.rtc.action_queue import QueueSnapshot
    from lerobot.policies.utils import prepare_observation_for_inference
    from lerobot.remote_inference import RemoteClient
    from lerobot.robots.sim_robot import SimRobot, SimRobotConfig
    from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

    from lerobot_lift import LIFTPolicy
    from lerobot_lift.rollout.serving import sim_server_config
    from lerobot_lift.sim.lerobot_env import LIFTEnvConfig
    from lerobot_lift.sim.tasks import TASKS

    root = Path(tempfile.mkdtemp(prefix="remote_refresh_"))
    ckpt = _checkpoint(root)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    config = sim_server_config(TASK, str(ckpt), endpoint, image_size=32)
    (root / "server.json").write_text(json.dumps(config))
    env = child_env(args.threads)
    log = (root / "server.log").open("w")
    server = subprocess.Popen(
        [str(Path(sys.executable).parent / "lerobot-policy-server"), f"--config_path={root / 'server.json'}"],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    try:
        while "Policy server ready" not in (root / "server.log").read_text():
            if server.poll() is not None:
                raise SystemExit((root / "server.log").read_text()[-3000:])
            time.sleep(0.2)

        def spec(d):
            return FeatureSpec(
                d["name"],
                tuple(d["shape"]),
                d["dtype"],
                kind=d["kind"],
                names=tuple(d["names"]),
                semantics=d["semantics"],
            )

        features, action = tuple(spec(d) for d in config["features"]), spec(config["action_feature"])
        client = RemoteClient.connect(
            RemoteInferenceConfig(
                endpoint=endpoint, deployment="lift", semantics="lift-delta-v1", chunk_merge="append"
            )
        )
        client.admit(
            features=features,
            action_feature=action,
            semantics="lift-delta-v1",
            action_interval=0.1,
            mode="chunk",
        )
        env_cfg = LIFTEnvConfig(task=TASK, image_size=32, episode_length=args.ticks)
        policy = LIFTPolicy.from_pretrained(ckpt).eval()
        pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
        pre.steps = [*make_env_pre_post_processors(env_cfg, policy.config)[0].steps, *pre.steps]
        robot = SimRobot(SimRobotConfig(env=env_cfg, calibration_dir=root / "calibration"))
        robot.connect()
        hw = hw_to_dataset_features(robot.observation_features, "observation")
        text = TASKS[TASK].description
        local_s, remote_s, diffs = [], [], []

        def local(frame):
            with torch.inference_mode():
                batch = pre(
                    prepare_observation_for_inference(dict(frame), torch.device("cpu"), text, "lift_sim")
                )
                return post(policy.select_action(batch))[0].numpy()

        def remote(frame, t):
            snap = ObservationSnapshot(frame, time.monotonic(), text, observation_id=str(t))
            request = ChunkRequest(
                snap, QueueSnapshot(client.generation, 0, 0, None, None, ()), uuid.uuid4().hex,
                client.generation, ExecutionMode.CHUNK, 0, time.monotonic(),
            )  # fmt: skip
            return client.infer(request).canonical_actions.numpy()[0]

        for episode in range(args.episodes):
            robot.start_episode(seed=episode)
            policy.reset()
            if episode:
                client.control("reset", client.generation + 1)  # the server's session starts afresh too
            t = 0
            while not robot.episode_ended:
                frame = build_dataset_frame(hw, robot.get_observation(), prefix="observation")
                order = ("local", "remote") if t % 2 == 0 else ("remote", "local")
                got = {}
                for which in order:
                    start = time.perf_counter()
                    got[which] = local(frame) if which == "local" else remote(frame, t)
                    (local_s if which == "local" else remote_s).append(time.perf_counter() - start)
                diffs.append(float(np.abs(got["local"] - got["remote"]).max()))
                robot.send_action(dict(zip(robot.action_features, got["remote"].tolist(), strict=True)))
                t += 1
        robot.disconnect()
        client.close()
    finally:
        server.terminate()
        server.wait(timeout=60)
    ms = {k: 1000 * statistics.median(v) for k, v in (("local", local_s), ("remote", remote_s))}
    added = ms["remote"] - ms["local"]
    print_table(
        f"reactive refresh per tick, tiny LIFT 32 px, {len(local_s)} ticks, {device_name()}",
        [
            ("in process (preprocess, select_action, postprocess)", f"{ms['local']:.2f} ms"),
            ("lerobot-policy-server over loopback", f"{ms['remote']:.2f} ms"),
            ("added by the wire", f"{added:.2f} ms (goal <= 5 ms)"),
            ("largest action difference", f"{max(diffs):.2e}"),
        ],
    )
    path = save_results(
        "remote_refresh",
        {
            "ms_per_tick": ms,
            "added_ms": added,
            "max_abs_action_diff": max(diffs),
            "ticks": len(local_s),
            "device": device_name(),
            "load_average": os.getloadavg(),
        },
    )
    print(f"-> {path}")


if __name__ == "__main__":
    main()
