"""Damaged committed D_f files (a cut data file, a cut episodes table, a cut mp4): the recorder refuses to
append after them, naming the file and the episodes it holds; a running reader names the file; the salvage
command keeps every episode whose files are whole."""

from __future__ import annotations

import json

import numpy as np
import pytest
from lerobot.datasets import LeRobotDataset

from lerobot_lift.data.growing import GrowingLeRobotDataset
from lerobot_lift.data.integrity import DamagedDatasetError, damaged_files
from lerobot_lift.data.recorder import ForceEpisodeRecorder, episode_info
from lerobot_lift.data.salvage import main as salvage_main
from lerobot_lift.data.synthetic import make_force_dataset, record_force_episode

CAMS = {"wrist": (32, 32, 3)}


def _cut(path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _file_of(root, episode: int, kind: str = "data") -> object:
    info = json.loads((root / "meta" / "info.json").read_text())
    ds = LeRobotDataset("synthetic/d_f", root=root)
    row = ds.meta.episodes[episode]
    if kind == "data":
        return root / info["data_path"].format(
            chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
        )
    key = "observation.images.wrist"
    return root / info["video_path"].format(
        video_key=key,
        chunk_index=row[f"videos/{key}/chunk_index"],
        file_index=row[f"videos/{key}/file_index"],
    )


def test_a_cut_data_file_is_refused_by_name_and_salvage_keeps_the_other_episodes(tmp_path, capsys):
    root = make_force_dataset(tmp_path / "df", (4, 5, 3), cameras=CAMS)
    bad = _file_of(root, 1)
    assert _file_of(root, 0) != bad != _file_of(root, 2)  # one file per episode
    before = LeRobotDataset("synthetic/d_f", root=root)
    kept_frames = [before[i] for i in (*range(0, 4), *range(9, 12))]
    _cut(bad)
    with pytest.raises(DamagedDatasetError) as refused:
        ForceEpisodeRecorder.open(root)
    message = str(refused.value)
    assert str(bad) in message and "episodes [1]" in message and "lerobot_lift.data.salvage" in message
    assert ForceEpisodeRecorder.open  # the refusal took no lock: the next open is refused the same way
    with pytest.raises(DamagedDatasetError):
        ForceEpisodeRecorder.open(root)

    salvage_main(["--root", str(root), "--out", str(tmp_path / "salvaged")])
    assert "kept 2 episodes" in capsys.readouterr().out
    salvaged = LeRobotDataset("synthetic/d_f", root=tmp_path / "salvaged")
    assert salvaged.meta.total_episodes == 2 and salvaged.meta.total_frames == 7
    for got, want in zip((salvaged[i] for i in range(7)), kept_frames, strict=True):
        for key in ("observation.state", "observation.wrench", "action", "has_force", "intervention"):
            np.testing.assert_array_equal(got[key].numpy(), want[key].numpy())
        np.testing.assert_allclose(
            got["observation.images.wrist"].numpy(), want["observation.images.wrist"].numpy()
        )
    with ForceEpisodeRecorder.open(tmp_path / "salvaged") as rec:  # whole again: appendable
        record_force_episode(rec, 3, 2, cameras=CAMS)


def test_a_cut_episodes_table_is_refused_by_name_and_salvage_says_to_restore_it(tmp_path):
    root = make_force_dataset(tmp_path / "df", (4, 5), cameras=CAMS)
    table = sorted((root / "meta" / "episodes").rglob("*.parquet"))[-1]
    _cut(table)
    with pytest.raises(DamagedDatasetError, match="episodes unknown") as refused:
        ForceEpisodeRecorder.open(root)
    assert str(table) in str(refused.value)
    with pytest.raises(SystemExit) as exited:
        salvage_main(["--root", str(root), "--out", str(tmp_path / "salvaged")])
    assert exited.value.code == 2


@pytest.mark.slow
def test_a_cut_video_file_is_refused_by_name(tmp_path):
    root = make_force_dataset(tmp_path / "df", (4, 5), cameras=CAMS, use_videos=True)
    video = _file_of(root, 1, kind="video")
    _cut(video, keep=0.3)
    damaged = damaged_files(root)
    assert [(d.path, d.episodes) for d in damaged] == [(video, (1,))]
    with pytest.raises(DamagedDatasetError, match="episodes \\[1\\]"):
        ForceEpisodeRecorder.open(root)


def test_a_running_reader_names_a_damaged_file_of_new_episodes(tmp_path):
    root = make_force_dataset(tmp_path / "df", (4,), cameras=CAMS)
    reader = GrowingLeRobotDataset("synthetic/d_f", root, video_backend="pyav")
    with ForceEpisodeRecorder.open(root) as rec:
        record_force_episode(rec, 1, 3, cameras=CAMS)
    _cut(_file_of(root, 1))
    with pytest.raises(
        DamagedDatasetError, match=r"file-\d+\.parquet cannot be read.*lerobot_lift.data.salvage"
    ):
        reader.refresh()
    assert len(reader) == 4  # the episodes it had


def test_non_finite_episode_info_is_refused_by_name(tmp_path):
    root = make_force_dataset(tmp_path / "df", (2,), cameras=CAMS)
    with ForceEpisodeRecorder.open(root) as rec:
        with pytest.raises(ValueError, match="non-finite number"):
            record_force_episode(rec, 1, 2, cameras=CAMS, info={"score": float("nan")})
        assert episode_info(LeRobotDataset("synthetic/d_f", root=root).meta, 0) == {}


def test_an_empty_task_and_a_path_as_repo_id_are_refused_by_name(tmp_path):
    from lerobot_lift.data.schema import lift_schema
    from lerobot_lift.data.synthetic import frame_values

    with pytest.raises(ValueError, match=r"repo_id '\.\./\.\./evil' is not a dataset id"):
        ForceEpisodeRecorder.create("../../evil", tmp_path / "x", 10, lift_schema(CAMS, 4, 3))
    assert not (tmp_path / "x").exists()
    root = make_force_dataset(tmp_path / "df", (2,), cameras=CAMS)
    with ForceEpisodeRecorder.open(root) as rec, pytest.raises(ValueError, match="'task' is empty"):
        rec.add_frame({**frame_values(1, 1, 0, CAMS), "task": "  "})


def test_a_missing_data_file_and_an_edited_info_json_are_named_where_the_project_opens_the_dataset(tmp_path):
    """Instead of LeRobot's hub lookup ("Cannot reach huggingface.co") or datasets' DatasetGenerationError."""
    from lerobot_lift.data.convert import convert_vision_dataset

    root = make_force_dataset(tmp_path / "df", (3, 2), cameras=CAMS)
    missing = _file_of(root, 1)
    missing.unlink()
    for open_it in (
        lambda: GrowingLeRobotDataset("synthetic/d_f", root, video_backend="pyav"),
        lambda: ForceEpisodeRecorder.open(root),
        lambda: convert_vision_dataset("synthetic/d_f", tmp_path / "converted", root=root),
    ):
        with pytest.raises(DamagedDatasetError, match=rf"{missing.name} \(episodes \[1\]\): missing"):
            open_it()

    edited = make_force_dataset(tmp_path / "edited", (3,), cameras=CAMS)
    info = json.loads((edited / "meta" / "info.json").read_text())
    info["features"]["observation.state"]["shape"] = [9]  # no longer what the data files hold
    (edited / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(Exception, match=str(edited)):
        GrowingLeRobotDataset("synthetic/d_f", edited, video_backend="pyav")
