"""LIFT DAgger on a robot through LeRobot's ``lerobot-rollout`` (``--strategy.type=lift_dagger``).

The robot is the sim behind a real robot's interface and the operator the sim's scripted expert
(``lift_rollout_fakes``); the run goes through LeRobot's own ``lerobot-rollout`` entry point.
"""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.configs import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.datasets import LeRobotDataset
from lerobot.lerobot_types import TransitionKey
from lerobot.processor import ProcessorStepRegistry, create_transition
from lerobot.scripts import lerobot_rollout
from lift_rollout_fakes import (
    ACTION_NAMES,
    ARMS,
    CAMERA,
    IMAGE,
    STATE_NAMES,
    WRENCH_NAMES,
    SimExpert,
    learner_checkpoint,
    stage_one,
)
from lift_test_utils import fresh_discovery_report
from safetensors.torch import load_file

from lerobot_lift.data.recorder import episode_info
from lerobot_lift.online.checkpoints import CheckpointChannel
from lerobot_lift.rollout import LIFTDAggerStrategy, LIFTDAggerStrategyConfig
from lerobot_lift.rollout.corrections import CorrectionDataset
from lerobot_lift.wrench_state import LIFTWrenchFromStateStep


# ----- the processor step -----------------------------------------------------------------------------
def test_wrench_from_state_step_takes_the_named_components_out_of_the_state():
    names = ["j0.pos", "fy", "fx", "j1.pos", "fz", "tx", "ty", "tz"]
    step = LIFTWrenchFromStateStep(state_names=names, wrench_names=list(WRENCH_NAMES))
    state = torch.arange(16, dtype=torch.float32).reshape(2, 8)
    out = step(create_transition(observation={"observation.state": state}))[TransitionKey.OBSERVATION]
    torch.testing.assert_close(out["observation.state"], state[:, [0, 3]])
    torch.testing.assert_close(out["observation.wrench"], state[:, [2, 1, 4, 5, 6, 7]])  # fx fy fz tx ty tz
    assert step.kept_names == ["j0.pos", "j1.pos"]
    obs = PipelineFeatureType.OBSERVATION
    features = step.transform_features({obs: {"observation.state": PolicyFeature(FeatureType.STATE, (8,))}})
    assert features[obs]["observation.state"].shape == (2,)
    assert features[obs]["observation.wrench"].shape == (6,)
    # A saved pipeline rebuilds it from the registry with its config.
    rebuilt = ProcessorStepRegistry.get("lift_wrench_from_state")(**step.get_config())
    assert rebuilt.kept_names == step.kept_names


def test_wrench_from_state_step_errors_name_the_missing_components_and_the_expected_shape():
    with pytest.raises(ValueError, match=r"no wrench component\(s\) \['tx', 'ty', 'tz'\]"):
        LIFTWrenchFromStateStep(state_names=["j0.pos", "fx", "fy", "fz"])
    step = LIFTWrenchFromStateStep(state_names=["j0.pos", *WRENCH_NAMES])
    with pytest.raises(ValueError, match=r"'observation.state' has shape \(1, 5\); expected \(\.\.\., 7\)"):
        step(create_transition(observation={"observation.state": torch.zeros(1, 5)}))
    with pytest.raises(ValueError, match="already in the observation"):
        step(
            {"observation": {"observation.state": torch.zeros(1, 7), "observation.wrench": torch.zeros(1, 6)}}
        )


# ----- D_f --------------------------------------------------------------------------------------------
def _rollout_features(state_names, use_videos=False):
    return {
        f"observation.images.{CAMERA}": {"dtype": "image", "shape": (IMAGE, IMAGE, 3), "names": None},
        "observation.state": {"dtype": "float32", "shape": (len(state_names),), "names": list(state_names)},
        "action": {"dtype": "float32", "shape": (7,), "names": list(ACTION_NAMES)},
    }


def test_correction_dataset_records_dagger_frames_in_the_lift_schema(tmp_path):
    names = [*STATE_NAMES, *WRENCH_NAMES]
    split = LIFTWrenchFromStateStep(state_names=names)
    ds = CorrectionDataset.open_or_create(
        tmp_path / "df",
        "local/df",
        _rollout_features(names),
        split,
        fps=10,
        robot_type="arm",
        use_videos=False,
        episode_info=lambda: {"checkpoint_step": 3},
    )
    rng = np.random.default_rng(0)
    states = rng.normal(size=(3, 13)).astype(np.float32)
    states[2, 9] = np.nan  # a sensor dropout: no force on that frame
    for s in states:
        ds.add_frame(
            {
                "observation.state": s,
                f"observation.images.{CAMERA}": rng.integers(0, 255, (IMAGE, IMAGE, 3), dtype=np.uint8),
                "action": rng.normal(size=7).astype(np.float32),
                "task": "insert the book",
                "intervention": np.array([True]),
            }
        )
    ds.save_episode()
    ds.save_episode()  # nothing pending: DAgger's final save is a no-op
    ds.finalize()
    loaded = LeRobotDataset("local/df", root=tmp_path / "df")
    assert loaded.meta.total_episodes == 1 and loaded.meta.total_frames == 3
    assert episode_info(loaded, 0) == {"checkpoint_step": 3}
    assert loaded.meta.features["observation.state"]["names"] == list(STATE_NAMES)
    frames = [loaded[i] for i in range(3)]
    for i, f in enumerate(frames):
        np.testing.assert_array_equal(f["observation.state"].numpy(), states[i, :7])
        assert f["intervention"].item() == 1.0
    np.testing.assert_array_equal(frames[0]["observation.wrench"].numpy(), states[0, 7:])
    assert [f["has_force"].item() for f in frames] == [1.0, 1.0, 0.0]
    assert torch.count_nonzero(frames[2]["observation.wrench"]) == 0

    other = [*STATE_NAMES[:6], *WRENCH_NAMES]  # a robot without the gripper
    with pytest.raises(ValueError, match=r"'observation.state' is \(7,\).*the robot gives \(6,\)"):
        CorrectionDataset.open_or_create(
            tmp_path / "df",
            "local/df",
            _rollout_features(other),
            LIFTWrenchFromStateStep(state_names=other),
            fps=10,
            robot_type="arm",
        )


# ----- discovery and config ---------------------------------------------------------------------------
def test_lerobots_plugin_discovery_registers_the_strategy():
    """In a fresh interpreter, LeRobot's own discovery (what lerobot-rollout runs first) finds lift_dagger.
    The interpreter is shared with tests/test_compat.py's import check (lift_test_utils.fresh_discovery_report):
    lift_dagger is looked up right after discovery, its strategy made after everything else."""
    result = fresh_discovery_report()
    assert result["known_before"] is False and result["imported_before"] is False
    assert result["strategy"] == [
        "lerobot_lift.rollout.strategy",
        "LIFTDAggerStrategyConfig",
        "LIFTDAggerStrategy",
    ]


def test_strategy_config_refuses_what_it_does_not_support():
    with pytest.raises(ValueError, match="input_device must be one of"):
        LIFTDAggerStrategyConfig(input_device="joystick")
    with pytest.raises(ValueError, match="corrections only"):
        LIFTDAggerStrategyConfig(record_autonomous=True)
    with pytest.raises(ValueError, match="wrench_names must be 6 distinct"):
        LIFTDAggerStrategyConfig(wrench_names=["fx", "fy", "fz"])


def _rollout_args(tmp_path: Path, ckpt: Path, **extra: str) -> list[str]:
    args = {
        "strategy.type": "lift_dagger",
        "strategy.online_root": str(tmp_path / "df"),
        "strategy.online_repo_id": "local/df",
        "strategy.channel_root": str(tmp_path / "channel"),
        "strategy.input_device": "teleop",
        "strategy.num_episodes": "2",
        "strategy.use_videos": "false",
        "strategy.smooth_handover": "false",
        "policy.path": str(ckpt),
        "robot.type": "lift_test_sim_arm",
        "robot.id": "arm",
        "robot.calibration_dir": str(tmp_path / "calibration"),
        "teleop.type": "lift_test_sim_expert",
        "teleop.arm": "arm",
        "teleop.intervene": "[[4,12],[16,22]]",
        "teleop.calibration_dir": str(tmp_path / "calibration"),
        "task": "insert the book into the shelf slot",
        "fps": "10",
        "device": "cpu",
        "play_sounds": "false",
        "return_to_initial_position": "false",
        "status_interval_s": "0",
        **extra,
    }
    return ["lerobot-rollout", *(f"--{k}={v}" for k, v in args.items())]


def _spy(monkeypatch, module, name: str, seen: dict) -> None:
    real = getattr(module, name)

    def spy(*args, **kwargs):
        seen[name] = real(*args, **kwargs)
        return seen[name]

    monkeypatch.setattr(module, name, spy)


def test_strategy_setup_names_the_wrench_components_a_robot_does_not_report(tmp_path, monkeypatch):
    ckpt = stage_one(tmp_path / "ckpt")
    argv = _rollout_args(
        tmp_path, ckpt, **{"robot.wrench_names": "[force_x,force_y,force_z,torque_x,torque_y,torque_z]"}
    )
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(
        ValueError, match=r"reports no wrench component \['fx', 'fy', 'fz', 'tx', 'ty', 'tz'\].*force_x"
    ):
        lerobot_rollout.main()


@pytest.mark.slow
def test_lerobot_rollout_records_corrections_into_df_and_swaps_in_a_published_checkpoint(
    tmp_path, monkeypatch
):
    """Two corrections, taken by the teleoperator's intervention switch. During the first a learner publishes a
    checkpoint; it is swapped in when control is handed back, and the second correction is made with it."""
    ckpt = stage_one(tmp_path / "ckpt")
    newer = learner_checkpoint(ckpt, tmp_path / "learner_ckpt")
    channel = CheckpointChannel(tmp_path / "channel")
    monkeypatch.setattr(SimExpert, "on_poll", lambda poll: poll == 8 and channel.publish(newer, step=7))
    seen: dict = {}
    _spy(monkeypatch, lerobot_rollout, "build_rollout_context", seen)
    _spy(monkeypatch, lerobot_rollout, "create_strategy", seen)
    monkeypatch.setattr(sys, "argv", _rollout_args(tmp_path, ckpt))
    lerobot_rollout.main()

    strategy, ctx = seen["create_strategy"], seen["build_rollout_context"]
    assert isinstance(strategy, LIFTDAggerStrategy)
    assert strategy.checkpoint_step == 7 and not strategy.rejected_steps
    running = ctx.policy.policy.state_dict()
    for name, value in load_file(str(newer / "model.safetensors")).items():
        assert torch.equal(running[name], value), name
    normalizer = next(
        s for s in ctx.policy.preprocessor.steps if type(s).__name__ == "NormalizerProcessorStep"
    )
    assert torch.equal(normalizer.state_dict()["observation.state.q99"], torch.full((7,), 2.0))

    # Poll i is tick i, and the phase follows the switch on the tick it changes: corrections at ticks 4-11
    # and 16-21.
    df = LeRobotDataset("local/df", root=tmp_path / "df")
    assert df.meta.total_episodes == 2 and df.meta.total_frames == 8 + 6
    assert [episode_info(df, e)["checkpoint_step"] for e in (0, 1)] == [0, 7]
    assert df.meta.features["observation.state"]["names"] == list(STATE_NAMES)
    assert df.meta.features["action"]["names"] == list(ACTION_NAMES)
    frames = [df[i] for i in range(df.meta.total_frames)]
    assert all(f["intervention"].item() == 1.0 and f["has_force"].item() == 1.0 for f in frames)

    arm = ARMS["arm"]
    teleop = ctx.hardware.teleop
    # The first two are rollout's start-up capture and lift_dagger's dry-run probe; then one per tick.
    reported = arm.reported[2:]
    ticks = [*range(4, 12), *range(16, 22)]
    for f, tick, given in zip(frames, ticks, teleop.given, strict=True):
        obs = reported[tick]
        np.testing.assert_array_equal(
            f["observation.wrench"].numpy(), np.float32([obs[n] for n in WRENCH_NAMES])
        )
        np.testing.assert_array_equal(
            f["observation.state"].numpy(), np.float32([obs[n] for n in STATE_NAMES])
        )
        np.testing.assert_array_equal(f["action"].numpy(), np.float32([given[n] for n in ACTION_NAMES]))
    assert any(np.abs(f["observation.wrench"].numpy()).sum() > 0 for f in frames)
    info = json.loads((tmp_path / "df" / "meta" / "info.json").read_text())
    assert info["features"]["intervention"]["dtype"] == "float32"
