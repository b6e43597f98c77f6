"""``lift-inspect``: one episode of a force dataset drawn to a PNG (frames, the six wrench channels, the masks)."""

import sys

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_lift.data.synthetic import make_force_dataset, make_vision_dataset
from lerobot_lift.data.validation import LIFTDatasetError
from lerobot_lift.scripts.lift_inspect import main, read_episode


@pytest.fixture(scope="module")
def force_root(tmp_path_factory):
    return make_force_dataset(tmp_path_factory.mktemp("inspect") / "df", lengths=(4, 6), use_videos=True)


def test_reads_the_episode_wrench_masks_and_frames(force_root):
    ds = LeRobotDataset("synthetic/d_f", root=force_root, video_backend="pyav")
    trace = read_episode(ds, 1, num_frames=3)
    assert trace.wrench.shape == (6, 6) and trace.has_force.shape == trace.intervention.shape == (6,)
    start = int(ds.meta.episodes[1]["dataset_from_index"])
    expected = np.stack([np.asarray(ds.hf_dataset[start + i]["observation.wrench"]) for i in range(6)])
    np.testing.assert_allclose(trace.wrench, expected)
    assert trace.has_force.min() == 1.0 and trace.intervention.min() == 1.0
    assert trace.frame_steps == [0, 2, 5] and trace.camera == "observation.images.wrist"
    assert all(f.shape == (32, 32, 3) and f.dtype == np.uint8 for f in trace.frames)
    np.testing.assert_allclose(trace.seconds, np.arange(6) / 10)
    with pytest.raises(LIFTDatasetError, match=r"episodes 0\.\.1, not 2"):
        read_episode(ds, 2)
    with pytest.raises(LIFTDatasetError, match="no camera 'front'"):
        read_episode(ds, 0, camera="front")


def test_the_command_writes_a_png(force_root, tmp_path, monkeypatch):
    out = tmp_path / "ep0.png"
    argv = ["lift-inspect", f"--root={force_root}", "--repo_id=synthetic/d_f", "--episode=0", f"--out={out}"]
    monkeypatch.setattr(sys, "argv", argv)
    main()
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 5_000


def test_a_dataset_without_force_is_refused_in_one_line(tmp_path, monkeypatch):
    make_vision_dataset(tmp_path / "dv", lengths=(3,))
    monkeypatch.setattr(
        sys, "argv", ["lift-inspect", f"--root={tmp_path / 'dv'}", f"--out={tmp_path / 'x.png'}"]
    )
    with pytest.raises(SystemExit, match=r"not a force dataset.*lift-convert-vision"):
        main()
    assert not (tmp_path / "x.png").exists()
