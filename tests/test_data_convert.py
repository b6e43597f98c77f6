"""Test group 5: lift-convert-vision keeps every original column and frame."""

import filecmp
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.configs import RGBEncoderConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_lift.data import convert as convert_module
from lerobot_lift.data.convert import convert_vision_dataset
from lerobot_lift.data.validation import LIFTDatasetError, validate_lift_dataset
from lerobot_lift.scripts.lift_convert_vision import convert

LENGTHS = (5, 7)


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A dataset made with LeRobot's own API: a video camera, a png camera, state, action, reward."""
    root = tmp_path_factory.mktemp("convert") / "src"
    features = {
        "observation.images.front": {
            "dtype": "video",
            "shape": (32, 32, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.images.wrist": {
            "dtype": "image",
            "shape": (8, 8, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create(
        "user/handheld", fps=10, features=features, root=root, rgb_encoder=RGBEncoderConfig(vcodec="h264")
    )
    rng = np.random.default_rng(0)
    for ep, length in enumerate(LENGTHS):
        for _ in range(length):
            ds.add_frame(
                {
                    "observation.images.front": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
                    "observation.images.wrist": rng.integers(0, 256, (8, 8, 3), dtype=np.uint8),
                    "observation.state": rng.normal(size=3).astype(np.float32),
                    "action": rng.normal(size=2).astype(np.float32),
                    "next.reward": rng.normal(size=1).astype(np.float32),
                    "task": f"task {ep}",
                }
            )
        ds.save_episode()
    ds.finalize()
    return LeRobotDataset("user/handheld", root=root, video_backend="pyav")


@pytest.fixture(scope="module")
def converted(source, tmp_path_factory):
    out = tmp_path_factory.mktemp("converted") / "lift"
    convert_vision_dataset(source, out, sensor_rate_hz=1000.0)
    return LeRobotDataset("user/handheld_lift", root=out, video_backend="pyav")


def test_every_original_column_and_frame_is_kept(source, converted):
    assert converted.num_episodes == source.num_episodes and len(converted) == len(source) == sum(LENGTHS)
    assert set(converted.meta.features) == set(source.meta.features) | {
        "observation.wrench",
        "has_force",
        "intervention",
    }
    for key, ft in source.meta.features.items():
        assert (
            converted.meta.features[key]["shape"] == ft["shape"]
            and converted.meta.features[key]["dtype"] == ft["dtype"]
        )
    for i in range(len(source)):
        before, after = source[i], converted[i]
        for key, value in before.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(after[key], value), (i, key)
            else:
                assert after[key] == value, (i, key)
        assert not after["observation.wrench"].any() and after["observation.wrench"].shape == (6,)
        assert after["has_force"].item() == 0.0 and after["intervention"].item() == 0.0
    assert converted.meta.tasks.equals(source.meta.tasks)


def test_videos_are_copied_byte_for_byte_and_metadata_is_complete(source, converted):
    for ep in range(source.num_episodes):
        src = source.root / source.meta.get_video_file_path(ep, "observation.images.front")
        dst = converted.root / converted.meta.get_video_file_path(ep, "observation.images.front")
        assert filecmp.cmp(src, dst, shallow=False)
    wrench = converted.meta.features["observation.wrench"]
    assert wrench["names"] == ["fx", "fy", "fz", "tx", "ty", "tz"]
    assert wrench["info"] == {"frame": "end_effector", "sensor_rate_hz": 1000.0}
    # Stats for the new keys: identity for the (absent) wrench, zeros for the flags; old ones untouched.
    stats = converted.meta.stats
    assert (
        stats["observation.wrench"]["std"].tolist() == [1.0] * 6
        and not stats["observation.wrench"]["mean"].any()
    )
    assert stats["has_force"]["max"].tolist() == [0.0]
    assert np.array_equal(stats["observation.state"]["mean"], source.meta.stats["observation.state"]["mean"])
    validate_lift_dataset(converted)


def test_never_in_place_and_no_double_conversion(source, converted, tmp_path):
    with pytest.raises(FileExistsError):
        convert_vision_dataset(source, converted.root)
    with pytest.raises(ValueError, match="never writes in place"):
        convert_vision_dataset(source, source.root)
    with pytest.raises(ValueError, match="inside it or around it"):
        convert_vision_dataset(source, Path(source.root) / "lift")  # into the source root
    with pytest.raises(ValueError, match=r"output_repo_id '\.\./\.\./evil' is not a dataset id"):
        convert_vision_dataset(source, tmp_path / "elsewhere", repo_id="../../evil")
    assert not (tmp_path / "elsewhere").exists()
    with pytest.raises(LIFTDatasetError, match="already has"):
        convert_vision_dataset(converted, tmp_path / "again")


def test_a_conversion_killed_mid_way_leaves_nothing_at_the_target(source, tmp_path, monkeypatch):
    out = tmp_path / "lift"
    seen = {}

    def killed(root, features):
        # After add_features, before the wrench stats: what a kill here used to leave at the target
        # validated but had no wrench stats.
        seen.update(target_exists=out.exists(), partial_written=(root / "meta" / "info.json").is_file())
        raise KeyboardInterrupt

    monkeypatch.setattr(convert_module, "_add_episode_stats", killed)
    with pytest.raises(KeyboardInterrupt):
        convert_vision_dataset(source, out)
    assert seen == {"target_exists": False, "partial_written": True}
    assert not out.exists() and not list(tmp_path.glob(".lift.lift-convert-*"))

    # A SIGKILL leaves its temporary directory behind: the next conversion removes it, and succeeds.
    monkeypatch.undo()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    leftover = tmp_path / f".lift.lift-convert-{dead.pid}-0123abcd"
    (leftover / "meta").mkdir(parents=True)
    ds = convert_vision_dataset(source, out)
    assert not leftover.exists() and len(ds) == sum(LENGTHS)
    validate_lift_dataset(ds)


def test_cli(source, tmp_path, monkeypatch):
    out = tmp_path / "cli"
    monkeypatch.setattr(
        sys,
        "argv",
        [
            "lift-convert-vision",
            "--repo_id=user/handheld",
            f"--root={source.root}",
            f"--output_dir={out}",
            "--wrench_frame=tcp",
        ],
    )
    ds = convert()
    assert ds.repo_id == "user/handheld_lift" and len(ds) == sum(LENGTHS)
    assert ds.meta.features["observation.wrench"]["info"]["frame"] == "tcp"


def _assert_converted_like(out: LeRobotDataset, edited: LeRobotDataset) -> None:
    """A LIFT dataset with every frame of ``edited``, no force, readable by LeRobot and the validator."""
    validate_lift_dataset(out)
    assert out.num_episodes == edited.num_episodes and out.num_frames == edited.num_frames
    assert list(out.meta.episodes["length"]) == list(edited.meta.episodes["length"])
    for i in range(out.num_frames):
        a, b = out[i], edited[i]
        assert torch.equal(a["observation.state"], b["observation.state"])
        for camera in ("observation.images.wrist", "observation.images.front"):
            assert torch.equal(a[camera], b[camera]), camera
        assert a["episode_index"] == b["episode_index"] and a["task"] == b["task"]
        assert a["has_force"].item() == 0.0 and not a["observation.wrench"].any()


def test_datasets_split_and_merged_by_lerobots_edit_tools_convert(source, tmp_path):
    """lerobot-edit-dataset's split and merge (LeRobot's dataset_tools), then lift-convert-vision."""
    from lerobot.datasets.dataset_tools import merge_datasets, split_dataset

    parts = split_dataset(source, {"first": [0], "second": [1]}, output_dir=tmp_path / "split")
    assert [parts[k].num_frames for k in ("first", "second")] == list(LENGTHS)
    for name, part in parts.items():
        part = LeRobotDataset(part.repo_id, root=part.root, video_backend="pyav")
        out = convert_vision_dataset(part, tmp_path / f"{name}_lift")
        _assert_converted_like(LeRobotDataset(out.repo_id, root=out.root, video_backend="pyav"), part)

    reloaded = [LeRobotDataset(p.repo_id, root=p.root, video_backend="pyav") for p in parts.values()]
    merged = merge_datasets(reloaded[::-1], "user/merged", output_dir=tmp_path / "merged")
    merged = LeRobotDataset("user/merged", root=merged.root, video_backend="pyav")
    assert merged.num_episodes == 2 and list(merged.meta.episodes["length"]) == list(LENGTHS[::-1])
    out = convert_vision_dataset(merged, tmp_path / "merged_lift")
    _assert_converted_like(LeRobotDataset(out.repo_id, root=out.root, video_backend="pyav"), merged)
