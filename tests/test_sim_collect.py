"""``lift-collect``: scripted-expert episodes in the force schema, for the robot and the handheld embodiment."""

import sys
from dataclasses import fields

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_lift.data.recorder import episode_info
from lerobot_lift.scripts.lift_collect import CollectConfig, CollectRootError, collect, main
from lerobot_lift.sim import GYM_IDS


def _load(root, repo_id="local/test") -> LeRobotDataset:
    return LeRobotDataset(repo_id, root=root)


def _column(ds: LeRobotDataset, key: str) -> np.ndarray:
    return np.stack([np.asarray(v) for v in ds.hf_dataset[key]])


def test_robot_embodiment_records_the_wrench_with_has_force(tmp_path):
    root = tmp_path / "robot"
    summary = collect(
        CollectConfig(task="hanoi_ring", num_episodes=2, image_size=32, root=str(root), repo_id="local/test")
    )
    assert summary["episodes_saved"] == 2 and summary["success_rate"] == 1.0
    ds = _load(root)
    assert ds.num_episodes == 2
    for key in (
        "observation.images.wrist",
        "observation.state",
        "observation.wrench",
        "action",
        "has_force",
        "intervention",
    ):
        assert key in ds.features
    assert ds.features["observation.wrench"]["info"]["frame"] == "end_effector"
    assert _column(ds, "has_force").min() == 1.0 and _column(ds, "intervention").max() == 0.0
    wrench = _column(ds, "observation.wrench")
    assert wrench.shape[1] == 6 and np.abs(wrench[:, 2]).max() > 0.2  # the ring's weight at least
    frame = ds[0]
    assert frame["observation.images.wrist"].shape == (3, 32, 32)
    assert frame["task"] == "place the ring onto the pole"
    info = episode_info(ds, 0)
    assert info["reason"] == "success" and info["embodiment"] == "robot" and info["seed"] == 0


def test_handheld_embodiment_is_vision_only_and_appends(tmp_path, monkeypatch):
    root = tmp_path / "handheld"
    base = [
        "lift-collect",
        "--task=book_insertion",
        "--embodiment=handheld",
        "--image_size=32",
        f"--root={root}",
        "--repo_id=local/test",
        "--num_episodes=1",
    ]
    monkeypatch.setattr(sys, "argv", base)
    main()
    monkeypatch.setattr(sys, "argv", [*base, "--append=true", "--seed=1"])
    main()
    ds = _load(root)
    assert ds.num_episodes == 2
    assert _column(ds, "has_force").max() == 0.0
    assert np.abs(_column(ds, "observation.wrench")).max() == 0.0  # the zero placeholder
    assert [episode_info(ds, i)["seed"] for i in range(2)] == [0, 1]
    assert episode_info(ds, 1)["embodiment"] == "handheld"
    # The handheld device sees the same episode through its own camera: another image than the robot's.
    robot_root = tmp_path / "robot"
    collect(CollectConfig(task="book_insertion", num_episodes=1, image_size=32, root=str(robot_root)))
    robot = _load(robot_root, "local/lift_sim")
    gap = (ds[0]["observation.images.wrist"] - robot[0]["observation.images.wrist"]).abs().mean()
    assert gap > 0.05  # images are in [0, 1]


def test_collect_config_rejects_bad_values_by_name():
    with pytest.raises(ValueError, match="embodiment"):
        CollectConfig(embodiment="teleop", root="x")
    with pytest.raises(ValueError, match="task"):
        CollectConfig(task="laundry", root="x")
    with pytest.raises(ValueError, match="root"):
        CollectConfig()


def test_help_shows_every_default_and_the_task_choices(capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["lift-collect", "--help"])
    with pytest.raises(SystemExit):
        main()
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    text = text.split("CollectConfig:", 1)[1]  # the options, past the usage line
    for task in GYM_IDS:
        assert task in text
    assert "--task str One of towel_fold, book_insertion, hanoi_ring. (default: book_insertion)" in text
    assert "(default: 10)" in text and "(default: 64)" in text
    # Every option says its default (draccus prints one only for a commented field).
    options = [f.name for f in fields(CollectConfig)]
    for name, nxt in zip(options, [*options[1:], None], strict=True):
        section = text.split(f"--{name} ", 1)[1]
        section = section.split(f"--{nxt} ", 1)[0] if nxt else section
        assert "(default:" in section, name


def test_an_existing_root_points_at_append_in_one_line(tmp_path, monkeypatch, capsys):
    root = tmp_path / "ds"
    root.mkdir()
    (root / "meta").mkdir()
    args = ["lift-collect", "--task=hanoi_ring", "--image_size=32", f"--root={root}", "--num_episodes=1"]
    monkeypatch.setattr(sys, "argv", args)
    with pytest.raises(SystemExit) as exit_info:
        main()
    message = str(exit_info.value.code)
    assert message.startswith("lift-collect: ") and "--append=true" in message and "\n" not in message
    assert "Recorder" not in message  # not a Python class name
    monkeypatch.setattr(sys, "argv", [*args[:-1], f"--root={tmp_path / 'none'}", "--append=true"])
    with pytest.raises(SystemExit, match="drop --append"):
        main()
    with pytest.raises(CollectRootError):  # the API raises it as an error
        collect(CollectConfig(task="hanoi_ring", num_episodes=1, image_size=32, root=str(root)))
