"""Test group 4: the schema, and a force + vision round trip through plain LeRobotDataset and the mix."""

import json

import numpy as np
import pytest
import torch
from lerobot.datasets.aggregate import aggregate_datasets, validate_all_metadata
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_lift.data.growing import GrowingLeRobotDataset
from lerobot_lift.data.mixing import LIFTMixedDataset
from lerobot_lift.data.schema import lift_schema
from lerobot_lift.data.synthetic import frame_values, make_force_dataset, make_vision_dataset
from lerobot_lift.keys import WRENCH_NAMES

CAMS = {"wrist": (8, 8, 3)}
DV, DF = (5, 4), (3, 6)  # episode lengths
H = 4  # wrench frames stacked per sample, as the LIFT policy asks for


def test_lift_schema_features():
    f = lift_schema(
        {"wrist": (48, 64, 3), "observation.images.top": (24, 32, 3)}, 7, 8, action_names=list("abcdefgh")
    )
    assert list(f) == [
        "observation.images.wrist",
        "observation.images.top",
        "observation.state",
        "action",
        "observation.wrench",
        "has_force",
        "intervention",
    ]
    assert f["observation.images.wrist"] == {
        "dtype": "video",
        "shape": (48, 64, 3),
        "names": ["height", "width", "channels"],
    }
    assert f["observation.state"] == {"dtype": "float32", "shape": (7,), "names": None}
    assert f["action"]["names"] == list("abcdefgh")
    assert f["observation.wrench"]["dtype"] == "float32" and f["observation.wrench"]["shape"] == (6,)
    assert f["observation.wrench"]["names"] == ["fx", "fy", "fz", "tx", "ty", "tz"] == list(WRENCH_NAMES)
    assert f["observation.wrench"]["info"] == {"frame": "end_effector", "sensor_rate_hz": None}
    assert f["has_force"] == f["intervention"] == {"dtype": "float32", "shape": (1,), "names": None}
    assert lift_schema({"c": (8, 8, 3)}, 1, 1, use_videos=False)["observation.images.c"]["dtype"] == "image"


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"cameras": {"c": (3, 48, 64)}}, r"looks channel-first.*\(48, 64, 3\)"),
        ({"cameras": {"c": (48, 64)}}, "expected a"),
        ({"state_dim": 0}, "state_dim must be a positive int"),
        ({"action_names": ["a"]}, "action_names has 1 names but action_dim is 2"),
    ],
)
def test_lift_schema_rejects_bad_arguments(kwargs, message):
    args = {"cameras": {"c": (8, 8, 3)}, "state_dim": 2, "action_dim": 2, **kwargs}
    with pytest.raises(ValueError, match=message):
        lift_schema(**args)


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    root = tmp_path_factory.mktemp("roundtrip")
    make_vision_dataset(root / "dv", DV, cameras=CAMS, seed=0)
    make_force_dataset(root / "df", DF, cameras=CAMS, seed=1)
    return root


def image(values):
    return torch.from_numpy(values["observation.images.wrist"]).permute(2, 0, 1).float() / 255


def test_plain_lerobot_load_is_exact(roots):
    df = LeRobotDataset("synthetic/d_f", root=roots / "df", video_backend="pyav")
    assert df.num_episodes == 2 and len(df) == sum(DF) and df.fps == 10
    i = 0
    for ep, length in enumerate(DF):
        for f in range(length):
            item, v = df[i], frame_values(1, ep, f, CAMS)
            for key in ("observation.state", "action", "observation.wrench"):
                assert torch.equal(item[key], torch.from_numpy(v[key])), key
            assert item["has_force"].item() == 1.0 and item["intervention"].item() == 1.0
            assert torch.equal(item["observation.images.wrist"], image(v))
            assert item["task"] == "force task"
            i += 1
    info = json.loads((roots / "df/meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["features"]["observation.wrench"]["info"] == {
        "frame": "end_effector",
        "sensor_rate_hz": 1000.0,
    }


def test_lerobot_tools_accept_recorded_datasets(roots, tmp_path):
    metas = [LeRobotDatasetMetadata("synthetic/d_f", root=roots / "df")] * 2
    assert validate_all_metadata(metas)[0] == 10  # LeRobot's own metadata validation: fps
    aggregate_datasets(
        ["synthetic/d_f", "synthetic/d_f"], "t/agg", roots=[roots / "df"] * 2, aggr_root=tmp_path / "agg"
    )
    agg = LeRobotDataset("t/agg", root=tmp_path / "agg", video_backend="pyav")
    assert agg.num_episodes == 4 and len(agg) == 2 * sum(DF)
    last = frame_values(1, 1, DF[1] - 1, CAMS)
    assert torch.equal(agg[len(agg) - 1]["observation.wrench"], torch.from_numpy(last["observation.wrench"]))


@pytest.fixture(scope="module")
def mixed(roots):
    dv = LeRobotDataset("synthetic/d_v", root=roots / "dv", video_backend="pyav")
    delta = {"observation.wrench": [i / 10 for i in range(H)]}
    df = GrowingLeRobotDataset("synthetic/d_f", roots / "df", delta_timestamps=delta, video_backend="pyav")
    return LIFTMixedDataset(dv, df)


def test_mixed_items_shapes_flags_source_and_values(mixed):
    assert len(mixed) == sum(DV) + sum(DF) and mixed.online_offset == sum(DV)
    keys = None
    for idx in range(len(mixed)):
        item = mixed[idx]
        keys = keys or set(item)
        assert set(item) == keys  # one key set for both sources, so they collate together
        assert item["source"].dtype == torch.long and item["observation.wrench"].shape == (H, 6)
        assert item["observation.wrench_is_pad"].shape == (H,) and item["has_force"].shape == ()
        online = idx >= sum(DV)
        ep, f = item["episode_index"].item(), item["frame_index"].item()
        v = frame_values(1 if online else 0, ep, f, CAMS, force=online)
        assert item["source"].item() == int(online)
        assert torch.equal(item["observation.state"], torch.from_numpy(v["observation.state"]))
        assert torch.equal(item["observation.images.wrist"], image(v))
        if online:
            assert item["has_force"].item() == 1.0 and item["intervention"].item() == 1.0
            # Frames t..t+H-1 of the episode, the last one repeated (and flagged) past its end.
            length = DF[ep]
            expected = [
                frame_values(1, ep, min(f + k, length - 1), CAMS)["observation.wrench"] for k in range(H)
            ]
            assert torch.equal(item["observation.wrench"], torch.from_numpy(np.stack(expected)))
            assert item["observation.wrench_is_pad"].tolist() == [f + k >= length for k in range(H)]
        else:
            assert item["has_force"].item() == 0.0 and item["intervention"].item() == 0.0
            assert not item["observation.wrench"].any() and item["observation.wrench_is_pad"].all()
    batch = torch.utils.data.default_collate([mixed[0], mixed[len(mixed) - 1]])
    assert batch["source"].tolist() == [0, 1] and batch["has_force"].tolist() == [0.0, 1.0]


def test_mixed_stats(mixed):
    stats = mixed.meta.stats
    force = [frame_values(1, ep, f, CAMS) for ep, n in enumerate(DF) for f in range(n)]
    vision = [frame_values(0, ep, f, CAMS, force=False) for ep, n in enumerate(DV) for f in range(n)]
    wrench = np.stack([v["observation.wrench"] for v in force])
    # Wrench: only the has_force = 1 frames (all of D_f, none of D_v's placeholders).
    assert np.allclose(stats["observation.wrench"]["mean"], wrench.mean(axis=0), atol=1e-5)
    assert np.allclose(stats["observation.wrench"]["std"], wrench.std(axis=0), atol=1e-4)
    assert stats["observation.wrench"]["count"].tolist() == [sum(DF)]
    # Everything else: both sources.
    state = np.stack([v["observation.state"] for v in force + vision])
    assert np.allclose(stats["observation.state"]["mean"], state.mean(axis=0), atol=1e-5)
    assert np.allclose(stats["observation.state"]["min"], state.min(axis=0))
    assert stats["observation.state"]["count"].tolist() == [sum(DF) + sum(DV)]
    assert set(mixed.meta.features) >= {
        "observation.wrench",
        "has_force",
        "intervention",
        "observation.state",
    }


@pytest.mark.slow
def test_video_round_trip(tmp_path):
    make_force_dataset(tmp_path / "df", (4, 3), cameras={"wrist": (32, 32, 3)}, use_videos=True)
    df = LeRobotDataset("synthetic/d_f", root=tmp_path / "df", video_backend="pyav")
    assert df.meta.video_keys == ["observation.images.wrist"] and len(df) == 7
    item = df[5]
    v = frame_values(1, 1, 1, {"wrist": (32, 32, 3)})
    assert item["observation.images.wrist"].shape == (3, 32, 32)
    assert torch.equal(item["observation.wrench"], torch.from_numpy(v["observation.wrench"]))
    info = json.loads((tmp_path / "df/meta/info.json").read_text())
    assert info["features"]["observation.images.wrist"]["info"]["video.codec"] == "h264"


def test_push_to_hub_uploads_exactly_the_dataset(roots, monkeypatch):
    """No hub here: LeRobot's push_to_hub runs unchanged against a fake HfApi that records the upload."""
    from huggingface_hub import DatasetCard
    from huggingface_hub.utils import filter_repo_objects
    from lerobot.datasets import lerobot_dataset

    calls = {}

    class FakeApi:
        def create_repo(self, **kwargs):
            calls["create_repo"] = kwargs

        def upload_folder(self, **kwargs):
            calls["upload_folder"] = kwargs

        def delete_tag(self, *args, **kwargs):
            pass

        def create_tag(self, repo_id, tag, **kwargs):
            calls["tag"] = tag

    monkeypatch.setattr(lerobot_dataset, "HfApi", FakeApi)
    monkeypatch.setattr(
        DatasetCard, "push_to_hub", lambda self, **kwargs: calls.setdefault("card", self.content)
    )
    ds = LeRobotDataset("synthetic/d_f", root=roots / "df", video_backend="pyav")
    ds.push_to_hub()

    upload = calls["upload_folder"]
    files = [
        str(p.relative_to(upload["folder_path"]))
        for p in sorted(upload["folder_path"].rglob("*"))
        if p.is_file()
    ]
    # What HfApi.upload_folder adds to the caller's ignore patterns (the recorder's lock lives under one).
    from huggingface_hub.utils._paths import DEFAULT_IGNORE_PATTERNS

    ignored = [*(upload["ignore_patterns"] or []), *DEFAULT_IGNORE_PATTERNS]
    uploaded = set(
        filter_repo_objects(files, allow_patterns=upload["allow_patterns"], ignore_patterns=ignored)
    )
    expected = {"meta/info.json", "meta/stats.json", "meta/tasks.parquet"} | {
        f"{kind}/chunk-000/file-00{i}.parquet" for kind in ("data", "meta/episodes") for i in range(len(DF))
    }
    assert uploaded == expected and calls["tag"] == "v3.0"
    assert '"observation.wrench"' in calls["card"]
