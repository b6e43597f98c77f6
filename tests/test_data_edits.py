"""Issue 35, item 3: LeRobot's dataset edits (merge, split, delete_episodes, remove_feature, recompute_stats) on
LIFT's D_v and D_f keep the force data right, or the result is refused by name with the command that repairs it.

The truth each test checks against is computed here from the data files with pandas: the wrench's mean and
std over the frames with has_force = 1."""

import json
import shutil

import numpy as np
import pandas as pd
import pytest
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.dataset_tools import delete_episodes, remove_feature, split_dataset
from lerobot.datasets.dataset_tools import recompute_stats as lerobot_recompute_stats
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy
from lift_test_utils import run_cli

from lerobot_lift import LIFTConfig
from lerobot_lift.data import repair as repair_module
from lerobot_lift.data.convert import convert_vision_dataset
from lerobot_lift.data.repair import RepairError, repair
from lerobot_lift.data.synthetic import make_force_dataset, make_vision_dataset
from lerobot_lift.keys import HAS_FORCE, INTERVENTION, OBS_WRENCH
from lerobot_lift.policy.inputs import ForceInputError
from lerobot_lift.policy.tiny import TINY_SETTINGS

CAMERAS = {"wrist": (16, 16, 3)}
RATE = 1000.0


def frames(root) -> pd.DataFrame:
    return pd.concat(
        [pd.read_parquet(p) for p in sorted((root / "data").glob("*/*.parquet"))], ignore_index=True
    )


def true_wrench_moments(root) -> tuple[np.ndarray, np.ndarray]:
    df = frames(root)
    measured = np.stack(
        df.loc[df[HAS_FORCE].map(lambda v: float(np.ravel(v)[0])) == 1.0, OBS_WRENCH].to_numpy()
    )
    return measured.mean(0), measured.std(0)


def stats_json(root) -> dict:
    return json.loads((root / "meta" / "stats.json").read_text())


def make_lift(root, repo_id):
    return make_policy(LIFTConfig(**TINY_SETTINGS), ds_meta=LeRobotDatasetMetadata(repo_id, root=root))


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    """D_v (a LeRobot vision dataset converted), D_f (the recorder's), and the two merged by lerobot-edit-dataset."""
    base = tmp_path_factory.mktemp("edits")
    vision = make_vision_dataset(base / "v", (6, 6), cameras=CAMERAS, repo_id="synthetic/v")
    convert_vision_dataset(vision, base / "dv", repo_id="synthetic/dv", sensor_rate_hz=RATE)
    make_force_dataset(base / "df", (6, 6), cameras=CAMERAS, repo_id="synthetic/df")
    run_cli(
        [
            "lerobot-edit-dataset",
            "--new_repo_id=synthetic/merged",
            f"--new_root={base / 'merged'}",
            "--operation.type=merge",
            "--operation.repo_ids=['synthetic/dv', 'synthetic/df']",
            f"--operation.roots=['{base / 'dv'}', '{base / 'df'}']",
        ],
        cwd=base,
    )
    return base


@pytest.fixture
def merged(sources, tmp_path):
    """A fresh copy of the merged dataset, as lerobot-edit-dataset left it."""
    shutil.copytree(sources / "merged", tmp_path / "merged")
    return tmp_path / "merged"


def test_merge_keeps_masks_wrench_and_its_feature_info(sources):
    merged, dv, df = frames(sources / "merged"), frames(sources / "dv"), frames(sources / "df")
    for key in (OBS_WRENCH, HAS_FORCE, INTERVENTION):
        want = np.concatenate([np.stack(dv[key].to_numpy()), np.stack(df[key].to_numpy())])
        np.testing.assert_array_equal(np.stack(merged[key].to_numpy()), want, err_msg=key)
    info = json.loads((sources / "merged" / "meta" / "info.json").read_text())["features"][OBS_WRENCH]
    assert info["names"] == ["fx", "fy", "fz", "tx", "ty", "tz"]
    assert info["info"] == {"frame": "end_effector", "sensor_rate_hz": RATE}


def test_merge_of_datasets_with_another_wrench_rate_is_refused_by_lerobot(sources, tmp_path):
    from lerobot.datasets.dataset_tools import merge_datasets

    other = convert_vision_dataset(
        LeRobotDataset("synthetic/v", root=sources / "v"),
        tmp_path / "dv500",
        repo_id="x/dv500",
        sensor_rate_hz=500.0,
    )
    with pytest.raises(ValueError, match="Same features is expected"):
        merge_datasets([other, LeRobotDataset("synthetic/df", root=sources / "df")], "x/m", tmp_path / "m")


def test_merged_wrench_stats_are_refused_by_lerobot_train_and_repaired(merged, capsys):
    want_mean, want_std = true_wrench_moments(merged)
    before = stats_json(merged)
    have = before[OBS_WRENCH]
    assert not np.allclose(have["mean"], want_mean, atol=1e-3)  # merge averaged the placeholders in

    # make_policy is where lerobot-train --policy.type=lift builds the policy from the dataset
    with pytest.raises(ForceInputError, match=r"statistics.*not those of its force frames.*mean") as err:
        make_lift(merged, "synthetic/merged")
    assert f"python -m lerobot_lift.data.repair --root={merged}" in str(err.value)

    repair_module.main([f"--root={merged}"])
    out = capsys.readouterr().out
    assert "wrench statistics were not its force frames'" in out and "1 episode rows" in out
    have = stats_json(merged)[OBS_WRENCH]
    np.testing.assert_allclose(have["mean"], want_mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(have["std"], want_std, rtol=1e-5, atol=1e-6)
    assert have["count"] == [12]
    assert {k: v for k, v in stats_json(merged).items() if k != OBS_WRENCH} == {
        k: v for k, v in before.items() if k != OBS_WRENCH
    }  # every other feature's statistics kept
    assert "observation.wrench" in make_lift(merged, "synthetic/merged").config.input_features
    assert str(repair(merged)) == "nothing was wrong"  # idempotent


def test_merged_dataset_splits_only_after_its_episode_index_is_repaired(merged, tmp_path):
    # LeRobot's merge numbers the recorder's one-file-per-episode metadata as if the files stayed apart
    with pytest.raises(FileNotFoundError, match="file-001"):
        split_dataset(
            LeRobotDataset("synthetic/merged", root=merged), {"a": [0, 1], "b": [2, 3]}, tmp_path / "s0"
        )
    repair(merged)
    parts = split_dataset(
        LeRobotDataset("synthetic/merged", root=merged), {"vision": [0, 1], "force": [2, 3]}, tmp_path / "s"
    )
    assert set(parts) == {"vision", "force"}
    # the force half: its stats are its own force frames'; accepted as it is
    force = tmp_path / "s" / "force"
    np.testing.assert_allclose(
        stats_json(force)[OBS_WRENCH]["mean"], true_wrench_moments(force)[0], atol=1e-5
    )
    make_lift(force, "synthetic/merged_force")
    # the vision half: split aggregated the placeholders to std 0 where LIFT's convention is the identity's
    vision = tmp_path / "s" / "vision"
    with pytest.raises(ForceInputError, match="repair"):
        make_lift(vision, "synthetic/merged_vision")
    repair(vision)
    assert stats_json(vision)[OBS_WRENCH]["std"] == [1.0] * 6
    make_lift(vision, "synthetic/merged_vision")


def test_delete_episodes_and_recompute_stats_are_refused_until_repaired(merged, tmp_path):
    repair(merged)
    kept = delete_episodes(
        LeRobotDataset("synthetic/merged", root=merged), [3], tmp_path / "del", "synthetic/del"
    )
    root = tmp_path / "del"
    np.testing.assert_array_equal(
        np.stack(frames(root)[HAS_FORCE].to_numpy()).ravel(), [0.0] * 12 + [1.0] * 6
    )
    with pytest.raises(ForceInputError, match="repair"):
        make_lift(root, "synthetic/del")
    repair(root)
    np.testing.assert_allclose(stats_json(root)[OBS_WRENCH]["mean"], true_wrench_moments(root)[0], atol=1e-5)
    make_lift(root, "synthetic/del")

    lerobot_recompute_stats(kept)  # over every frame, placeholders included
    with pytest.raises(ForceInputError, match="repair"):
        make_lift(root, "synthetic/del")
    repair(root)
    np.testing.assert_allclose(stats_json(root)[OBS_WRENCH]["std"], true_wrench_moments(root)[1], atol=1e-5)


def test_removing_has_force_is_refused_where_placeholders_remain(merged, sources, tmp_path):
    repair(merged)
    remove_feature(
        LeRobotDataset("synthetic/merged", root=merged), HAS_FORCE, tmp_path / "nomask", "x/nomask"
    )
    with pytest.raises(ForceInputError, match=r"no 'has_force'.*episodes \[0, 1\].*placeholder"):
        make_lift(tmp_path / "nomask", "x/nomask")
    with pytest.raises(RepairError, match="has_force"):
        repair(tmp_path / "nomask")
    # a force-only dataset without the mask is every frame measured: accepted
    remove_feature(
        LeRobotDataset("synthetic/df", root=sources / "df"), HAS_FORCE, tmp_path / "forceonly", "x/fo"
    )
    assert "observation.wrench" in make_lift(tmp_path / "forceonly", "x/fo").config.input_features


def test_lift_trains_mix_is_not_refused_its_stats_come_from_the_frames(merged, sources):
    """lift-train's mix of an unrepaired merged D_v and a D_f: its wrench stats are the frames' own."""
    from lerobot_lift.data.growing import GrowingLeRobotDataset
    from lerobot_lift.data.mixing import LIFTMixedDataset

    mix = LIFTMixedDataset(
        LeRobotDataset("synthetic/merged", root=merged), GrowingLeRobotDataset("synthetic/df", sources / "df")
    )
    measured = [frames(merged), frames(sources / "df")]
    both = np.concatenate(
        [np.stack(f.loc[np.stack(f[HAS_FORCE]).ravel() == 1.0, OBS_WRENCH]) for f in measured]
    )
    np.testing.assert_allclose(mix.meta.stats[OBS_WRENCH]["mean"], both.mean(0), rtol=1e-5, atol=1e-6)
    assert (
        "observation.wrench"
        in make_policy(LIFTConfig(**TINY_SETTINGS), ds_meta=mix.meta).config.input_features
    )
