"""Issue 6: the checkpoint channel never hands out a partial or corrupt checkpoint."""

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from lift_test_utils import by_path_imports

from lerobot_lift.data import fsutil
from lerobot_lift.online import checkpoints
from lerobot_lift.online.checkpoints import CheckpointChannel


def _model_dir(root: Path, tag: str, n_files: int = 3) -> Path:
    d = root / f"model_{tag}"
    d.mkdir(parents=True)
    for i in range(n_files):
        (d / f"part{i}.bin").write_bytes(os.urandom(1024) + tag.encode())
    (d / "config.json").write_text('{"type": "lift"}')
    return d


def test_publish_then_latest(tmp_path):
    channel = CheckpointChannel(tmp_path / "ckpts")
    assert channel.latest() is None
    channel.publish(_model_dir(tmp_path, "a"), step=100)
    channel.publish(_model_dir(tmp_path, "b"), step=200)
    latest = channel.latest()
    assert latest.step == 200 and (latest.path / "part0.bin").read_bytes().endswith(b"b")


def test_folders_in_a_checkpoint_are_published_and_verified(tmp_path):
    """A LeRobot 0.7 checkpoint holds a tokenizer/ folder: copied, listed in the manifest and checked."""
    channel = CheckpointChannel(tmp_path / "ckpts")
    channel.publish(_model_dir(tmp_path, "a"), step=100)
    src = _model_dir(tmp_path, "b")
    (src / "tokenizer").mkdir()
    (src / "tokenizer" / "tokenizer.json").write_text('{"model": "b"}')
    published = channel.publish(src, step=200)
    assert (published.path / "tokenizer" / "tokenizer.json").read_text() == '{"model": "b"}'
    assert channel.latest().step == 200
    (published.path / "tokenizer" / "tokenizer.json").write_text('{"model": "c"}')  # same size
    assert channel.latest().step == 100
    (published.path / "tokenizer" / "tokenizer.json").unlink()
    assert channel.latest().step == 100


def test_corrupt_newest_checkpoint_falls_back_to_the_previous(tmp_path):
    channel = CheckpointChannel(tmp_path / "ckpts")
    channel.publish(_model_dir(tmp_path, "a"), step=100)
    newest = channel.publish(_model_dir(tmp_path, "b"), step=200)
    with open(newest.path / "part1.bin", "r+b") as f:  # flip one byte, same size
        f.seek(10)
        byte = f.read(1)
        f.seek(10)
        f.write(bytes([byte[0] ^ 0xFF]))
    assert channel.latest().step == 100
    (newest.path / "part1.bin").unlink()
    assert channel.latest().step == 100


def test_directory_without_manifest_is_ignored(tmp_path):
    channel = CheckpointChannel(tmp_path / "ckpts")
    channel.publish(_model_dir(tmp_path, "a"), step=100)
    fake = tmp_path / "ckpts" / CheckpointChannel.dirname(300) / "pretrained_model"
    fake.mkdir(parents=True)
    (fake / "model.safetensors").write_bytes(b"half")
    (tmp_path / "ckpts" / "LATEST").write_text(fake.parent.name)
    assert channel.latest().step == 100


def test_publisher_killed_mid_copy_leaves_the_previous_checkpoint(tmp_path):
    channel = CheckpointChannel(tmp_path / "ckpts")
    channel.publish(_model_dir(tmp_path, "a"), step=100)
    src = _model_dir(tmp_path, "b", n_files=20)
    marker = tmp_path / "copying"
    # The publisher fsyncs each copied file before writing the manifest: slow that down and say when it
    # starts, so the kill lands deterministically between the copy and the manifest.
    # The child loads the channel's module by path (by_path_imports): the package root's torch and LeRobot
    # would cost it 10 s or more of CPU before the publish.
    script = by_path_imports(fsutil, checkpoints) + textwrap.dedent(
        f"""
        import pathlib, time
        real_fsync = checkpoints.fsync_file
        def slow_fsync(path):
            real_fsync(path)
            pathlib.Path({str(marker)!r}).touch()
            time.sleep(0.5)
        checkpoints.fsync_file = slow_fsync
        checkpoints.CheckpointChannel({str(tmp_path / "ckpts")!r}).publish({str(src)!r}, step=200)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script])
    # No deadline: on a busy machine the child's imports alone can take minutes.
    while not marker.exists() and proc.poll() is None:
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    assert marker.exists() and list((tmp_path / "ckpts").glob(".tmp_step_*/pretrained_model/part*"))
    assert channel.latest().step == 100
    # A later publish of the same step (the restarted learner) completes normally.
    assert channel.publish(src, step=200).step == 200
    assert channel.latest().step == 200
    assert not list((tmp_path / "ckpts").glob(".tmp_step_*"))


def _two_steps(tmp_path: Path) -> CheckpointChannel:
    channel = CheckpointChannel(tmp_path / "ckpts")
    channel.publish(_model_dir(tmp_path, "a"), step=100)
    channel.publish(_model_dir(tmp_path, "b"), step=200)
    return channel


def test_a_latest_pointing_outside_the_channel_is_refused(tmp_path, caplog):
    channel = _two_steps(tmp_path)
    outside = tmp_path / "elsewhere" / "step_000000300"
    outside.parent.mkdir()
    shutil.copytree(channel.root / channel.dirname(200), outside)  # a valid checkpoint, outside
    for pointer in (str(outside), "../elsewhere/step_000000300"):
        (channel.root / "LATEST").write_text(pointer)
        latest = channel.latest()
        assert latest.step == 200 and latest.path.parent.parent == channel.root
    assert "not a step_<9 digits> directory" in caplog.text


def test_a_step_directory_or_file_that_links_out_of_the_channel_is_refused(tmp_path, caplog):
    channel = _two_steps(tmp_path)
    outside = tmp_path / "elsewhere" / "step_000000300"
    outside.parent.mkdir()
    shutil.copytree(channel.root / channel.dirname(200), outside)  # a valid checkpoint, outside
    (channel.root / "step_000000300").symlink_to(outside)
    (channel.root / "LATEST").write_text("step_000000300")
    latest = channel.latest()
    assert latest.step == 200 and latest.path.parent.parent == channel.root
    assert "step_000000300: a link out of the channel" in caplog.text
    # A file of a published checkpoint swapped for a link to a copy elsewhere: refused too.
    model = channel.root / channel.dirname(200) / "pretrained_model" / "part0.bin"
    copy = tmp_path / "part0.bin"
    shutil.copy(model, copy)
    model.unlink()
    model.symlink_to(copy)
    assert channel.latest().step == 100 and "part0.bin is a link" in caplog.text


def test_an_empty_manifest_is_refused(tmp_path, caplog):
    channel = _two_steps(tmp_path)
    manifest = channel.root / channel.dirname(200) / "manifest.json"
    data = json.loads(manifest.read_text())
    manifest.write_text(json.dumps({**data, "files": {}}))
    assert channel.verify(manifest.parent) is None and channel.latest().step == 100
    assert "lists no pretrained_model/config.json" in caplog.text


def test_an_absurd_step_is_refused(tmp_path, caplog):
    channel = _two_steps(tmp_path)
    manifest = channel.root / channel.dirname(200) / "manifest.json"
    data = json.loads(manifest.read_text())
    for step in (10**15, -1, "200", 300):  # not the step its directory names
        manifest.write_text(json.dumps({**data, "step": step}))
        assert channel.verify(manifest.parent) is None and channel.latest().step == 100
    assert "its manifest is for step 1000000000000000" in caplog.text
    with pytest.raises(ValueError, match=r"a checkpoint step must be an int in \[0, 10\*\*9\)"):
        channel.publish(_model_dir(tmp_path, "c"), step=10**12)


def test_a_quarantined_checkpoint_is_never_handed_out_nor_republished(tmp_path):
    channel = _two_steps(tmp_path)
    channel.quarantine(channel.latest(), "ValueError: test")
    assert channel.latest().step == 100 and channel.quarantined(200)["reason"] == "ValueError: test"
    again = channel.publish(_model_dir(tmp_path, "c"), step=200)  # a restarted learner publishing it again
    assert again is None  # refused, not reported as published
    assert channel.latest().step == 100 and channel.quarantined(200) is not None


def test_the_learner_says_a_quarantined_step_was_not_published(tmp_path, monkeypatch, caplog):
    from lerobot_lift.online import learner

    hooks = []
    monkeypatch.setattr(learner, "after_last_checkpoint", hooks.append)
    channel = _two_steps(tmp_path)
    channel.quarantine(channel.latest(), "ValueError: test")
    learner.install_publisher(channel)
    checkpoint = tmp_path / "learner" / "000200"
    shutil.copytree(_model_dir(tmp_path, "c"), checkpoint / "pretrained_model")
    with caplog.at_level("INFO"):
        hooks[0](checkpoint)
    assert "checkpoint step 200 is quarantined" in caplog.text and "published checkpoint" not in caplog.text
