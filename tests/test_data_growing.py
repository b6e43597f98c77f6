"""Test group 3: D_f grows while "training" samples it; another process does the appending."""

import subprocess
import sys
import textwrap

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from lerobot_lift.data.growing import GrowingLeRobotDataset
from lerobot_lift.data.mixing import LIFTMixedDataset
from lerobot_lift.data.recorder import ForceEpisodeRecorder
from lerobot_lift.data.samplers import SymmetricMixSampler
from lerobot_lift.data.synthetic import (
    frame_values,
    make_force_dataset,
    make_vision_dataset,
    record_force_episode,
)
from lerobot_lift.data.validation import LIFTDatasetError

CAMS = {"wrist": (8, 8, 3)}
# Episode 0 exists at start; the appender adds 1 and 2 on request. Long new episodes make "a new frame
# is among the 8 online draws of the next batch" a near-certainty: P(miss) = (3/43)^8 < 1e-9.
INITIAL = (3,)
APPENDED = ((1, 40), (2, 30))

APPENDER = textwrap.dedent(
    f"""
    import sys
    from lerobot_lift.data.recorder import ForceEpisodeRecorder
    from lerobot_lift.data.synthetic import record_force_episode
    rec = ForceEpisodeRecorder.open(sys.argv[1])
    print("OPEN", flush=True)
    for ep, length in {APPENDED!r}:
        sys.stdin.readline()
        record_force_episode(rec, ep, length, seed=1, cameras={CAMS!r})
        print("COMMITTED", ep, flush=True)
    rec.finalize()
    """
)


def start_appender(root):
    proc = subprocess.Popen(
        [sys.executable, "-c", APPENDER, str(root)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "OPEN"
    return proc


def append_one(proc, ep):
    proc.stdin.write("go\n")
    proc.stdin.flush()
    assert proc.stdout.readline().split() == ["COMMITTED", str(ep)]


def make_mixed(tmp_path):
    dv = make_vision_dataset(tmp_path / "dv", (12, 8), cameras=CAMS)
    make_force_dataset(tmp_path / "df", INITIAL, cameras=CAMS)
    df = GrowingLeRobotDataset("synthetic/d_f", tmp_path / "df", video_backend="pyav")
    return LIFTMixedDataset(dv, df)


def online_frames(batch):
    """(episode, frame) of each online sample, checking each one's wrench is the one written."""
    out = []
    for k in np.flatnonzero(batch["source"].numpy() == 1):
        ep, f = int(batch["episode_index"][k]), int(batch["frame_index"][k])
        expected = torch.from_numpy(frame_values(1, ep, f, CAMS)["observation.wrench"])
        assert torch.equal(batch["observation.wrench"][k], expected)
        out.append((ep, f))
    return out


def assert_nothing_lost_or_duplicated(df: GrowingLeRobotDataset, lengths):
    hf = df.hf_dataset.with_format(None)
    pairs = list(zip(hf["episode_index"], hf["frame_index"], strict=True))
    assert pairs == [(ep, f) for ep, n in enumerate(lengths) for f in range(n)]
    assert hf["index"] == list(range(sum(lengths)))
    assert df.num_episodes == len(lengths) and df.num_frames == sum(lengths)
    for i, (ep, f) in enumerate(pairs):
        assert np.array_equal(hf["observation.wrench"][i], frame_values(1, ep, f, CAMS)["observation.wrench"])


@pytest.mark.slow
@pytest.mark.parametrize("num_workers", [0, 1])
def test_episodes_appended_by_another_process_are_sampled_next_step(tmp_path, num_workers):
    mixed = make_mixed(tmp_path)
    sampler = SymmetricMixSampler(mixed, 16, seed=0)
    loader_kwargs = {"num_workers": num_workers}
    if num_workers:
        loader_kwargs.update(prefetch_factor=1, persistent_workers=True, multiprocessing_context="spawn")
    loader = iter(torch.utils.data.DataLoader(mixed, batch_size=16, sampler=sampler, **loader_kwargs))
    # Batches already requested from workers were drawn before a commit: at most this many.
    in_flight = num_workers * 1

    proc = start_appender(tmp_path / "df")
    seen: list[list[tuple[int, int]]] = []
    try:
        for _ in range(2):
            seen.append(online_frames(next(loader)))
        for ep, _length in APPENDED:
            append_one(proc, ep)
            after = [online_frames(next(loader)) for _ in range(in_flight + 1)]
            assert any(e == ep for e, _ in after[-1]), (
                f"episode {ep} not sampled in the first batch drawn after it"
            )
            seen += after
        assert proc.wait(timeout=600) == 0
    finally:
        proc.kill()

    lengths = [*INITIAL, *(n for _, n in APPENDED)]
    assert_nothing_lost_or_duplicated(mixed.online, lengths)
    assert sampler.online_episodes == 3
    assert all(f < lengths[ep] for batch in seen for ep, f in batch)


def test_refresh_reads_only_the_new_episode_files(tmp_path, monkeypatch):
    mixed = make_mixed(tmp_path)
    with ForceEpisodeRecorder.open(tmp_path / "df") as rec:
        record_force_episode(rec, 1, 5, cameras=CAMS)
        record_force_episode(rec, 2, 6, cameras=CAMS)
    read = []
    original = pq.read_table
    monkeypatch.setattr(
        pq, "read_table", lambda path, *a, **k: read.append(str(path)) or original(path, *a, **k)
    )
    assert mixed.refresh_online() == 2
    expected = {
        str(tmp_path / f"df/{kind}/chunk-000/file-00{i}.parquet")
        for kind in ("data", "meta/episodes")
        for i in (1, 2)
    }
    # The last known episodes file is read once more (a LeRobot-written file can hold several episodes).
    assert set(read) - expected <= {str(tmp_path / "df/meta/episodes/chunk-000/file-000.parquet")}
    assert expected <= set(read)
    assert mixed.refresh_online() == 0
    assert_nothing_lost_or_duplicated(mixed.online, [3, 5, 6])


def test_an_episode_whose_frames_are_missing_from_its_data_file_is_named(tmp_path):
    mixed = make_mixed(tmp_path)
    with ForceEpisodeRecorder.open(tmp_path / "df") as rec:
        record_force_episode(rec, 1, 5, cameras=CAMS)
    data = tmp_path / "df/data/chunk-000/file-001.parquet"
    pq.write_table(pq.read_table(data).slice(0, 2), data)  # cut short from outside
    with pytest.raises(
        LIFTDatasetError,
        match=r"frames missing or extra in .*file-001.parquet.* \(episode 1: 5 by meta/episodes, 2 in the data\)",
    ):
        mixed.refresh_online()
    assert_nothing_lost_or_duplicated(mixed.online, list(INITIAL))  # what was read stays as it was


def test_reader_never_sees_an_uncommitted_episode(tmp_path):
    """A reader that loads between an episode's data files and its commit sees the old dataset."""
    make_force_dataset(tmp_path / "df", (3, 4), cameras=CAMS)
    info = (tmp_path / "df/meta/info.json").read_bytes()
    with ForceEpisodeRecorder.open(tmp_path / "df") as rec:
        record_force_episode(rec, 2, 5, cameras=CAMS)
    (tmp_path / "df/meta/info.json").write_bytes(info)  # as if the writer died just before committing
    df = GrowingLeRobotDataset("synthetic/d_f", tmp_path / "df", video_backend="pyav")
    assert df.num_episodes == 2 and len(df) == 7 and len(df.hf_dataset) == 7
    with pytest.raises(IndexError, match="7 committed frames"):
        df[7]


def test_one_frame_episodes_mix_with_longer_ones(tmp_path):
    """A one-frame correction (LeRobot's stats then come out as ints) is read with the longer ones."""
    mixed = make_mixed(tmp_path)
    with ForceEpisodeRecorder.open(tmp_path / "df") as rec:
        record_force_episode(rec, 1, 1, cameras=CAMS)
        record_force_episode(rec, 2, 4, cameras=CAMS)
    assert mixed.refresh_online() == 2
    assert_nothing_lost_or_duplicated(mixed.online, [3, 1, 4])
    reopened = GrowingLeRobotDataset("synthetic/d_f", tmp_path / "df", video_backend="pyav")
    assert_nothing_lost_or_duplicated(reopened, [3, 1, 4])


def test_a_running_reader_takes_episodes_after_an_old_writers_integer_stats(tmp_path, monkeypatch):
    """A D_f written before the one-frame fix holds int64 stats for a one-frame episode: a reader already
    open when newer (float) episodes arrive reads them too, as a fresh open does."""
    from lerobot_lift.data import recorder as recorder_module

    real = recorder_module.episode_stats

    def old_writer(buffer, features):  # LeRobot's types, as the recorder stored them before the fix
        stats = real(buffer, features)
        if len(np.asarray(buffer["index"]).reshape(-1)) == 1:
            return {
                k: {
                    n: (
                        v.astype(np.int64)
                        if n in ("min", "max") and k in ("index", "episode_index", "frame_index")
                        else v
                    )
                    for n, v in f.items()
                }
                for k, f in stats.items()
            }
        return stats

    mixed = make_mixed(tmp_path)
    monkeypatch.setattr(recorder_module, "episode_stats", old_writer)
    with ForceEpisodeRecorder.open(tmp_path / "df") as rec:
        record_force_episode(rec, 1, 1, cameras=CAMS)
    assert mixed.refresh_online() == 1
    monkeypatch.setattr(recorder_module, "episode_stats", real)
    with ForceEpisodeRecorder.open(tmp_path / "df") as rec:
        record_force_episode(rec, 2, 4, cameras=CAMS)
    assert mixed.refresh_online() == 1
    assert_nothing_lost_or_duplicated(mixed.online, [3, 1, 4])
