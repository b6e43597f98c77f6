"""Test group 6 (crash part): the recorder's guarantees, with writers killed in a subprocess."""

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_lift.data.recorder import ForceEpisodeRecorder, episode_info
from lerobot_lift.data.schema import lift_schema
from lerobot_lift.data.synthetic import frame_values, record_force_episode

CAMS = {"wrist": (8, 8, 3)}
SEED = 1


def create(root, **kwargs):
    return ForceEpisodeRecorder.create(
        "test/d_f",
        root,
        10,
        lift_schema(CAMS, 4, 3, use_videos=False),
        robot_type="sim",
        sensor_rate_hz=1000,
        **kwargs,
    )


def assert_episodes_exact(root, lengths):
    """Plain LeRobotDataset load; every frame equals what synthetic.frame_values wrote."""
    ds = LeRobotDataset("test/d_f", root=root, video_backend="pyav")
    assert ds.num_episodes == len(lengths) and len(ds) == sum(lengths)
    i = 0
    for ep, length in enumerate(lengths):
        for f in range(length):
            item, expected = ds[i], frame_values(SEED, ep, f, CAMS)
            assert (
                item["episode_index"].item() == ep
                and item["frame_index"].item() == f
                and item["index"].item() == i
            )
            assert torch.equal(item["observation.state"], torch.from_numpy(expected["observation.state"]))
            assert torch.equal(item["observation.wrench"], torch.from_numpy(expected["observation.wrench"]))
            image = torch.from_numpy(expected["observation.images.wrist"]).permute(2, 0, 1).float() / 255
            assert torch.equal(item["observation.images.wrist"], image)
            i += 1
    return ds


def run_writer(root: Path, body: str) -> subprocess.Popen:
    """Start a recorder in a subprocess; it prints READY when it reaches the point to be killed at."""
    code = textwrap.dedent(
        f"""
        import os, signal, sys, time
        from lerobot_lift.data import fsutil
        from lerobot_lift.data.recorder import ForceEpisodeRecorder
        from lerobot_lift.data.schema import lift_schema
        from lerobot_lift.data.synthetic import frame_values, record_force_episode
        CAMS = {CAMS!r}
        rec = ForceEpisodeRecorder.create("test/d_f", {str(root)!r}, 10, lift_schema(CAMS, 4, 3, use_videos=False))
        record_force_episode(rec, 0, 5, seed={SEED}, cameras=CAMS)
        record_force_episode(rec, 1, 6, seed={SEED}, cameras=CAMS)
        """
    ) + textwrap.dedent(body)
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)


def wait_ready(proc: subprocess.Popen) -> None:
    for line in proc.stdout:
        if line.strip() == "READY":
            return
    raise AssertionError(f"writer exited with {proc.wait()} before READY")


@pytest.mark.slow
def test_kill_mid_episode_keeps_saved_episodes_and_resumes(tmp_path):
    root = tmp_path / "d_f"
    proc = run_writer(
        root,
        """
        for i in range(4):  # episode 2, never saved
            rec.add_frame({**frame_values(1, 2, i, CAMS), "task": "force task"})
        rec._wait_images()
        print("READY", flush=True)
        time.sleep(600)
        """,
    )
    wait_ready(proc)
    with pytest.raises(
        RuntimeError, match=rf"Another process is already recording .* held by pid {proc.pid}\)"
    ):
        ForceEpisodeRecorder.open(root)  # the live writer is named
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    assert (root / "images/observation.images.wrist/episode-000002").is_dir()  # the lost episode's frames

    assert_episodes_exact(root, [5, 6])
    with ForceEpisodeRecorder.open(root) as rec:  # the dead writer's lock is gone with it
        assert rec.num_episodes == 2 and rec.num_frames == 11
        assert not (root / "images/observation.images.wrist/episode-000002").exists()
        assert record_force_episode(rec, 2, 7, seed=SEED, cameras=CAMS) == 2
    assert_episodes_exact(root, [5, 6, 7])


@pytest.mark.slow
def test_kill_mid_commit_leaves_dataset_readable_and_recovers(tmp_path):
    root = tmp_path / "d_f"
    # Die at the commit point of episode 2: its data, episodes-metadata and stats files are already
    # published, info.json is not.
    proc = run_writer(
        root,
        """
        write_json = fsutil.write_json
        def dying_write_json(r, dst, obj, durable=True):
            if dst.name == "info.json" and obj["total_episodes"] == 3:
                print("READY", flush=True)
                os.kill(os.getpid(), signal.SIGKILL)
            return write_json(r, dst, obj, durable)
        fsutil.write_json = dying_write_json
        record_force_episode(rec, 2, 7, seed=1, cameras=CAMS)
        """,
    )
    wait_ready(proc)
    assert proc.wait() == -signal.SIGKILL
    orphans = [root / "data/chunk-000/file-002.parquet", root / "meta/episodes/chunk-000/file-002.parquet"]
    assert all(p.exists() for p in orphans)
    assert json.loads((root / "meta/info.json").read_text())["total_episodes"] == 2
    assert_episodes_exact(root, [5, 6])  # readable as is, before any recovery

    with ForceEpisodeRecorder.open(root) as rec:
        assert not any(p.exists() for p in orphans)
        assert rec.num_episodes == 2
    # stats.json had the uncommitted episode folded in; recovery recomputed it from the 11 frames.
    states = np.stack(
        [frame_values(SEED, ep, f, CAMS)["observation.state"] for ep, n in ((0, 5), (1, 6)) for f in range(n)]
    )
    stats = json.loads((root / "meta/stats.json").read_text())
    assert np.allclose(stats["observation.state"]["mean"], states.mean(axis=0), atol=1e-6)
    assert stats["observation.state"]["count"] == [11]

    with ForceEpisodeRecorder.open(root) as rec:
        record_force_episode(rec, 2, 7, seed=SEED, cameras=CAMS)
    assert_episodes_exact(root, [5, 6, 7])


def test_episode_info_metadata_and_plain_load(tmp_path):
    with create(tmp_path / "d_f") as rec:
        record_force_episode(rec, 0, 3, seed=SEED, cameras=CAMS, info={"reason": "time_limit"})
        record_force_episode(
            rec, 1, 2, seed=SEED, cameras=CAMS, info={"reason": "safety_stop", "peak_n": 41.5}
        )
        with pytest.raises(TypeError, match="JSON-serialisable"):
            rec.add_frame({**frame_values(SEED, 2, 0, CAMS), "task": "x"})
            rec.save_episode({"bad": object()})
        rec.discard_episode()
    ds = assert_episodes_exact(tmp_path / "d_f", [3, 2])
    assert episode_info(ds, 0) == {"reason": "time_limit"}
    assert episode_info(ds, 1) == {"reason": "safety_stop", "peak_n": 41.5}
    info = json.loads((tmp_path / "d_f/meta/info.json").read_text())
    wrench = info["features"]["observation.wrench"]
    assert wrench["names"] == ["fx", "fy", "fz", "tx", "ty", "tz"]
    assert wrench["info"] == {"frame": "end_effector", "sensor_rate_hz": 1000.0}
    assert info["robot_type"] == "sim" and info["total_frames"] == 5
    assert not (tmp_path / "d_f/images/.lift_staging").exists()


def test_discard_episode_and_scalar_inputs(tmp_path):
    with create(tmp_path / "d_f") as rec:
        rec.add_frame({**frame_values(SEED, 0, 0, CAMS), "task": "x"})
        rec.discard_episode()
        assert rec.pending_frames == 0
        for f in range(3):
            v = frame_values(SEED, 0, f, CAMS)
            # torch tensors, float64 arrays and Python scalars are coerced to the feature dtype.
            v["observation.state"] = torch.from_numpy(v["observation.state"])
            v["action"] = v["action"].astype(np.float64)
            v["has_force"], v["intervention"] = 1, True
            rec.add_frame({**v, "task": "force task"})
        assert rec.save_episode() == 0
        with pytest.raises(ValueError, match="No frames"):
            rec.save_episode()
    assert_episodes_exact(tmp_path / "d_f", [3])


def test_one_writer_at_a_time(tmp_path):
    rec = create(tmp_path / "d_f")
    with pytest.raises(RuntimeError, match="already recording"):
        ForceEpisodeRecorder.open(tmp_path / "d_f")
    rec.finalize()
    ForceEpisodeRecorder.open(tmp_path / "d_f").finalize()
    with pytest.raises(FileExistsError):
        create(tmp_path / "d_f")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"observation.wrench": np.full(6, np.nan, np.float32)}, "'observation.wrench' is NaN or Inf"),
        (
            {"observation.wrench": np.array([0, 0, np.inf, 0, 0, 0], np.float32)},
            "'observation.wrench' is NaN or Inf",
        ),
        ({"has_force": np.zeros(1, np.float32)}, "'observation.wrench' is not the zero placeholder"),
        ({"has_force": np.full(1, 0.5, np.float32)}, "'has_force' must be 0 or 1"),
        ({"intervention": np.full(1, 2.0, np.float32)}, "'intervention' must be 0 or 1"),
        ({"observation.wrench": np.zeros(3, np.float32)}, "'observation.wrench' of shape"),
    ],
)
def test_recorder_rejects_bad_frames(tmp_path, change, message):
    with create(tmp_path / "d_f") as rec:
        with pytest.raises(ValueError, match=message):
            rec.add_frame({**frame_values(SEED, 0, 0, CAMS), **change, "task": "x"})
        assert rec.pending_frames == 0


@pytest.mark.parametrize(
    ("key", "index", "value"),
    [("observation.state", 1, np.nan), ("observation.state", 0, -np.inf), ("action", 2, np.inf)],
)
def test_recorder_refuses_nan_or_inf_state_and_action_naming_the_key(tmp_path, key, index, value):
    # NaN state/action would otherwise reach the stats (state.q01 = [nan, ...]) and every batch.
    with create(tmp_path / "d_f") as rec:
        frame = frame_values(SEED, 0, 0, CAMS)
        frame[key][index] = value
        with pytest.raises(ValueError, match=rf"key '{key}' is NaN or Inf .* at index {index}"):
            rec.add_frame({**frame, "task": "x"})
        assert rec.pending_frames == 0
        # a torch tensor and a float64 array are checked too
        frame[key] = torch.from_numpy(frame[key].astype(np.float64))
        with pytest.raises(ValueError, match=f"key '{key}' is NaN or Inf"):
            rec.add_frame({**frame, "task": "x"})
        assert rec.pending_frames == 0


def test_recorder_rejects_missing_key_and_bad_schema(tmp_path):
    with create(tmp_path / "d_f") as rec:
        frame = frame_values(SEED, 0, 0, CAMS)
        del frame["intervention"]
        with pytest.raises(ValueError, match="intervention"):
            rec.add_frame({**frame, "task": "x"})
    features = lift_schema(CAMS, 4, 3)
    del features["has_force"]
    with pytest.raises(ValueError, match="missing key 'has_force'"):
        ForceEpisodeRecorder.create("t/x", tmp_path / "bad", 10, features)
    with pytest.raises(ValueError, match="SVT-AV1"):
        ForceEpisodeRecorder.create("t/x", tmp_path / "tiny", 10, lift_schema({"c": (16, 16, 3)}, 4, 3))


def test_the_lock_lives_inside_the_dataset_where_hub_uploads_never_look(tmp_path):
    from huggingface_hub.utils import filter_repo_objects
    from huggingface_hub.utils._paths import DEFAULT_IGNORE_PATTERNS

    with create(tmp_path / "d_f") as rec:
        lock = tmp_path / "d_f" / ".cache" / "huggingface" / "lift-writer.lock"
        assert lock.is_file() and rec._lock.path == lock
        files = [str(p.relative_to(tmp_path / "d_f")) for p in (tmp_path / "d_f").rglob("*") if p.is_file()]
        uploaded = list(filter_repo_objects(files, ignore_patterns=DEFAULT_IGNORE_PATTERNS))
        assert str(lock.relative_to(tmp_path / "d_f")) in files and not any("lock" in f for f in uploaded)


def _second_path(tmp_path, root):
    """Another path to ``root``: a bind mount of it where this process may mount, else a symlink."""
    import subprocess

    other = tmp_path / "mounted"
    other.mkdir()
    if subprocess.run(["mount", "--bind", str(root), str(other)], capture_output=True).returncode == 0:
        return other, lambda: subprocess.run(["umount", str(other)], check=True)
    other.rmdir()
    other.symlink_to(root)
    return other, lambda: None


def test_a_second_writer_through_another_path_to_the_dataset_is_refused_and_nothing_is_overwritten(tmp_path):
    """A container's bind mount of D_f's root (or a symlink): both paths lock the same file."""
    root = tmp_path / "d_f"
    with create(root) as rec:
        rec.add_frame({**frame_values(SEED, 0, 0, CAMS), "task": "x"})
        rec.save_episode()
    other, unmount = _second_path(tmp_path, root)
    try:
        with ForceEpisodeRecorder.open(root) as first:
            with pytest.raises(RuntimeError, match="Another process is already recording"):
                ForceEpisodeRecorder.open(other)
            first.add_frame({**frame_values(SEED, 1, 0, CAMS), "task": "x"})
            first.save_episode()
        with ForceEpisodeRecorder.open(other) as second:  # released: the other path may write now
            assert second.num_episodes == 2
    finally:
        unmount()


def smooth_frame(i: int, size: int = 32) -> np.ndarray:
    """A gradient that moves with i: compresses well, so decoded frames can be compared to it."""
    y, x = np.mgrid[0:size, 0:size]
    return np.stack([(x * 8 + i * 5) % 256, (y * 8) % 256, np.full_like(x, (i * 20) % 256)], -1).astype(
        np.uint8
    )


@pytest.mark.slow
def test_video_episodes_keep_every_frame(tmp_path):
    cams = {"wrist": (32, 32, 3)}
    lengths = [1, 40, 5]
    with ForceEpisodeRecorder.create("test/v", tmp_path / "v", 10, lift_schema(cams, 4, 3)) as rec:  # SVT-AV1
        start = 0
        for ep, length in enumerate(lengths):
            if ep == 2:  # an abandoned attempt first
                for i in range(3):
                    rec.add_frame({**frame_values(SEED, 9, i, cams), "task": "x"})
                rec.discard_episode()
            for i in range(length):  # as fast as possible: the encoder must keep up or make us wait
                rec.add_frame(
                    {
                        **frame_values(SEED, ep, i, cams),
                        "observation.images.wrist": smooth_frame(start + i),
                        "task": "x",
                    }
                )
            rec.save_episode()
            start += length
    ds = LeRobotDataset("test/v", root=tmp_path / "v", video_backend="pyav")
    assert ds.num_episodes == 3 and len(ds) == sum(lengths)
    for ep, length in enumerate(lengths):
        row = ds.meta.episodes[ep]
        duration = (
            row["videos/observation.images.wrist/to_timestamp"]
            - row["videos/observation.images.wrist/from_timestamp"]
        )
        assert duration == pytest.approx(length / 10)
    for i in range(len(ds)):  # every frame decodes, and is the frame given at that index (lossy codec)
        decoded = ds[i]["observation.images.wrist"].permute(1, 2, 0).numpy() * 255
        errors = {j: np.abs(decoded - smooth_frame(j)).mean() for j in (i - 1, i, i + 1)}
        assert min(errors, key=errors.get) == i and errors[i] < 12, (i, errors)
    stats = ds.meta.stats["observation.images.wrist"]
    assert stats["mean"].shape == (3, 1, 1) and 0 < stats["mean"].min() < stats["mean"].max() < 1
    assert not list((tmp_path / "v/images").rglob("*.mp4"))


@pytest.mark.parametrize("threads", [0, 2], ids=["synchronous", "background"])
def test_a_full_disk_while_writing_a_frame_raises_naming_it_and_the_episode_can_be_retried(
    tmp_path, monkeypatch, threads
):
    import errno

    import PIL.Image

    from lerobot_lift.data.fsutil import ImageWriteError

    full = {"disk": True}
    save = PIL.Image.Image.save

    def save_or_enospc(self, fp, *args, **kwargs):
        if full["disk"] and str(fp).endswith("frame-000003.png"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return save(self, fp, *args, **kwargs)

    monkeypatch.setattr(PIL.Image.Image, "save", save_or_enospc)
    frame = lambda f: {**frame_values(SEED, 1, f, CAMS), "task": "force task"}  # noqa: E731
    with create(tmp_path / "d_f", image_writer_threads=threads) as rec:
        record_force_episode(rec, 0, 3, seed=SEED, cameras=CAMS)
        for f in range(3):
            rec.add_frame(frame(f))
        match = r"frame 3 of episode 1, camera 'observation.images.wrist'.*No space left.*frame-000003\.png"
        if threads == 0:  # raised by the add_frame that hit it, which adds nothing
            with pytest.raises(ImageWriteError, match=match) as raised:
                rec.add_frame(frame(3))
            assert rec.pending_frames == 3
        else:  # written in the background: raised by the next call that waits for it
            rec.add_frame(frame(3))
            with pytest.raises(ImageWriteError, match=match) as raised:
                rec.save_episode()
            assert rec.pending_frames == 4
        assert raised.value.errno == errno.ENOSPC and rec.num_episodes == 1
        full["disk"] = False  # space freed: the same episode goes through
        if threads == 0:
            rec.add_frame(frame(3))
        assert rec.save_episode() == 1
    assert_episodes_exact(tmp_path / "d_f", [3, 4])


def test_a_full_disk_during_save_episode_commits_nothing_and_the_same_call_succeeds_later(
    tmp_path, monkeypatch
):
    import errno

    from lerobot_lift.data import fsutil

    write_parquet = fsutil.write_parquet
    full = {"disk": True}

    def write_or_enospc(root, dst, table, durable=True):
        if full["disk"] and "meta/episodes" in str(dst):  # after the data file was published
            raise OSError(errno.ENOSPC, "No space left on device", str(dst))
        return write_parquet(root, dst, table, durable)

    monkeypatch.setattr(fsutil, "write_parquet", write_or_enospc)
    with create(tmp_path / "d_f") as rec:
        full["disk"] = False
        record_force_episode(rec, 0, 3, seed=SEED, cameras=CAMS)
        full["disk"] = True
        for f in range(4):
            rec.add_frame({**frame_values(SEED, 1, f, CAMS), "task": "force task"})
        with pytest.raises(OSError, match="No space left on device"):
            rec.save_episode()
        assert rec.num_episodes == 1 and rec.pending_frames == 4
        assert_episodes_exact(tmp_path / "d_f", [3])  # a reader sees only the committed episode
        full["disk"] = False
        assert rec.save_episode() == 1
    assert_episodes_exact(tmp_path / "d_f", [3, 4])


@pytest.mark.parametrize("links", [True, False], ids=["hard_links", "no_hard_links"])
def test_a_record_is_created_once_whole_also_where_the_filesystem_has_no_hard_links(
    tmp_path, monkeypatch, links
):
    import errno

    from lerobot_lift.data import fsutil

    if not links:  # FAT, some network mounts

        def no_link(src, dst):
            raise OSError(errno.EPERM, "Operation not permitted")

        monkeypatch.setattr(os, "link", no_link)
    path = tmp_path / "record.json"
    assert fsutil.create_text_beside(path, '{"first": 1}')
    assert not fsutil.create_text_beside(path, '{"second": 2}')  # the second creator leaves it as it is
    assert path.read_text() == '{"first": 1}'
    assert [p.name for p in tmp_path.iterdir()] == ["record.json"]  # no staged copy left beside it
