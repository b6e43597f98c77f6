"""Test helpers: tiny LeRobotDatasets with wrench and has_force columns, built with LeRobot's own API."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]


def force_reading_policy(std: float = 0.5, **overrides):
    """The tiny LIFT (eval mode, seed 0) with its force cross attention's output projections drawn from
    N(0, std): as after post-training, force changes the actions (zero-initialised, it could not)."""
    import torch

    from lerobot_lift import LIFTPolicy
    from lerobot_lift.policy.tiny import tiny_lift_config

    torch.manual_seed(0)
    policy = LIFTPolicy(tiny_lift_config(**overrides))
    with torch.no_grad():
        for block in policy.model.force_cross_attn.values():
            block.o_proj.weight.normal_(std=std)
    return policy.eval()


def make_wrench_action_dataset(
    root: Path,
    repo_id: str = "local/lift_tiny",
    episodes: int = 3,
    length: int = 14,
    has_force: bool = True,
    image_size: int = 16,
    seed: int = 0,
):
    """A LeRobotDataset (v3.0, image columns) whose action depends on the wrench, written with LeRobot's
    own API for training tests (the recorder-written D_f of the data tests is data.synthetic.make_force_dataset)."""
    from lerobot.datasets import LeRobotDataset

    features = {
        "observation.images.wrist": {
            "dtype": "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (8,), "names": [f"s{i}" for i in range(8)]},
        "observation.wrench": {
            "dtype": "float32",
            "shape": (6,),
            "names": ["fx", "fy", "fz", "tx", "ty", "tz"],
        },
        "has_force": {"dtype": "float32", "shape": (1,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": [f"a{i}" for i in range(7)]},
    }
    ds = LeRobotDataset.create(
        repo_id, fps=10, features=features, root=root, robot_type="lift_sim", use_videos=False
    )
    rng = np.random.default_rng(seed)
    for _ in range(episodes):
        for t in range(length):
            wrench = rng.normal(size=6).astype(np.float32) if has_force else np.zeros(6, np.float32)
            ds.add_frame(
                {
                    "observation.images.wrist": rng.integers(
                        0, 255, (image_size, image_size, 3), dtype=np.uint8
                    ),
                    "observation.state": rng.normal(size=8).astype(np.float32),
                    "observation.wrench": wrench,
                    "has_force": np.array([1.0 if has_force else 0.0], np.float32),
                    "action": np.concatenate([wrench[:3], rng.normal(size=4)]).astype(np.float32) * 0.5
                    + t / length,
                    "task": "insert the book into the shelf slot",
                }
            )
        ds.save_episode()
    ds.finalize()
    return ds


def run_cli(args: list[str], cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    """Run a console script of this venv; fail with its output if it exits non-zero."""
    exe = Path(sys.executable).parent / args[0]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run(
        [str(exe), *args[1:]], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )
    if proc.returncode != 0:
        raise AssertionError(
            f"{' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}"
        )
    return proc


def sim_dataset(
    root: Path, task: str = "book_insertion", embodiment: str = "handheld", episodes: int = 3, seed: int = 0
):
    """Scripted-expert episodes of the sim in the LIFT schema (32 px, png frames)."""
    from lerobot_lift.scripts.lift_collect import CollectConfig, collect

    collect(
        CollectConfig(
            task=task,
            embodiment=embodiment,
            num_episodes=episodes,
            root=str(root),
            repo_id=f"local/{root.name}",
            seed=seed,
            image_size=32,
            use_videos=False,
        )
    )
    return root


def untrained_stage_one(out: Path, dataset_root: Path, **overrides):
    """A tiny LIFT policy with processors normalised by ``dataset_root``'s stats, saved as a checkpoint."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_lift import LIFTPolicy
    from lerobot_lift.policy.tiny import tiny_lift_config

    inputs = {
        "observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
        "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
        "observation.wrench": PolicyFeature(FeatureType.STATE, (6,)),
    }
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    config = tiny_lift_config(input_features=inputs, output_features=outputs, force_scale=10.0, **overrides)
    policy = LIFTPolicy(config)
    stats = LeRobotDatasetMetadata(f"local/{dataset_root.name}", root=dataset_root).stats
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    for obj in (policy, pre, post):
        obj.save_pretrained(out)
    return out


class AlwaysCorrects:
    """A corrector that takes over at every step with a still action (the hand where it is, the gripper kept
    closed: an open one would let the book fall)."""

    def reset(self) -> None:
        pass

    def step(self, env, observation, policy_action, info):
        from lerobot_lift.online.corrector import Decision
        from lerobot_lift.sim.layout import ACTION_DIM

        still = np.zeros(ACTION_DIM, np.float32)
        still[-1] = 1.0  # gripper closed
        return Decision(True, still, "test")


def run_stand_in_actor(cfg):
    """The real sim actor of ``cfg`` (``lift_dagger`` on LeRobot's sim robot: the loop, D_f, log, summary) whose
    operator takes over at every step with a still action. Returns the strategy, torn down."""

    def prepare(ctx, strategy):
        strategy._teleop._corrector = AlwaysCorrects()

    return run_sim_actor(cfg, prepare=prepare)[1]


def dagger_config(tmp_path: Path, stage_one: dict, task: str = "book_insertion", **actor):
    """A run config of the sim actor on ``stage_one`` (the ``book_stage_one`` fixture), 32 px, in ``tmp_path``."""
    from lerobot_lift.online.config import DAggerConfig

    return DAggerConfig.from_dict(
        {
            "name": "t",
            "task": task,
            "workdir": str(tmp_path / "run"),
            "offline": {"repo_id": "local/dv", "root": str(stage_one["dv"])},
            "initial_policy": str(stage_one["stage1"]),
            "env": {"image_size": 32},
            "actor": actor,
        }
    )


def paths_only_config(tmp_path: Path, **fields):
    """A DAgger config whose inputs are only paths under ``tmp_path`` (nothing made there), 32 px: for what is
    decided from the config and the work directory's files alone. ``fields`` override top-level fields."""
    from lerobot_lift.online.config import DAggerConfig

    return DAggerConfig.from_dict(
        {
            "name": "t",
            "task": "book_insertion",
            "workdir": str(tmp_path / "run"),
            "offline": {"repo_id": "local/dv", "root": str(tmp_path / "dv")},
            "initial_policy": str(tmp_path / "stage1"),
            "env": {"image_size": 32},
            **fields,
        }
    )


def run_sim_actor(cfg, stop=None, prepare=None):
    """``lift-dagger``'s actor of ``cfg`` in this process: LeRobot's rollout context on its sim robot and the
    lift_dagger strategy, set up, run and torn down. ``stop`` (a threading.Event) is the rollout's shutdown
    event; ``prepare(ctx, strategy)`` runs after setup. Returns (ctx, strategy)."""
    import threading

    import torch
    from lerobot.rollout import build_rollout_context, create_strategy

    from lerobot_lift.online.dagger import ensure_online_dataset
    from lerobot_lift.rollout.actor import rollout_config

    ensure_online_dataset(cfg)
    rc = rollout_config(cfg)
    ctx = build_rollout_context(rc, stop or threading.Event())
    strategy = create_strategy(rc.strategy)
    try:
        strategy.setup(ctx)
        if prepare is not None:
            prepare(ctx, strategy)
        torch.manual_seed(0)  # the policy's noise: as the reference loops draw it
        strategy.run(ctx)
    finally:
        strategy.teardown(ctx)
    return ctx, strategy
