"""lerobot_lift.experiments.steps: a resumed experiment never trains on a dataset a kill left half made."""

import contextlib
import json
import os
import shutil
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lerobot_lift.data import fsutil
from lerobot_lift.data.synthetic import make_force_dataset
from lerobot_lift.experiments import steps

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "policy" / "lift_tiny.json"


def _collect(root, episodes, logs):
    steps.collect("hanoi_ring", "robot", root, "local/h", episodes, 0, logs, image_size=32)


@pytest.fixture
def collect_in_process(monkeypatch):
    """``steps.collect``'s ``lift-collect`` command parsed and run in this process (its ``@parser.wrap``
    entry, the same arguments), seconds instead of a process start; the command runs as a process in
    ``examples/reproduce_sim.py --quick`` and the README's shell blocks. Returns the commands it ran."""
    from lerobot_lift.scripts import lift_collect

    ran = []

    def run_logged(cmd, logfile):
        assert Path(cmd[0]).name == "lift-collect", cmd
        ran.append(list(cmd))
        with monkeypatch.context() as m, open(logfile, "a") as f:
            m.setattr(sys, "argv", ["lift-collect", *cmd[1:]])
            with contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
                lift_collect.collect_cli()

    monkeypatch.setattr(steps, "run_logged", run_logged)
    return ran


def _episodes(root) -> int:
    return json.loads((root / "meta" / "info.json").read_text())["total_episodes"]


def test_a_collection_cut_short_is_moved_aside_and_redone_and_a_whole_one_kept(tmp_path, collect_in_process):
    logs = tmp_path / "logs"
    logs.mkdir()
    # A collection killed after its second of three episodes leaves what a finished 2-episode one does,
    # without the marker: made here by running the 2-episode collection and dropping its marker.
    root = tmp_path / "data"
    _collect(root, 2, logs)
    steps.collected_marker(root).unlink()
    partial_frames = steps.frames_of(root)

    _collect(root, 3, logs)
    assert _episodes(root) == 3
    aside = tmp_path / "data.interrupted.0"
    assert steps.frames_of(aside) == partial_frames  # its frames are kept, not deleted
    # Seeded: the redone dataset is the one an uninterrupted run makes.
    whole = tmp_path / "whole"
    _collect(whole, 3, logs)
    assert steps.frames_of(root) == steps.frames_of(whole)
    assert json.loads(steps.collected_marker(root).read_text())["episodes"] == 3

    before = (root / "meta" / "info.json").stat().st_mtime_ns
    _collect(root, 3, logs)  # finished: skipped
    assert (root / "meta" / "info.json").stat().st_mtime_ns == before
    assert not (tmp_path / "data.interrupted.1").exists()

    # A whole dataset from before the marker existed (every episode kept) is marked, not redone.
    steps.collected_marker(whole).unlink()
    before = (whole / "meta" / "info.json").stat().st_mtime_ns
    _collect(whole, 3, logs)
    assert (whole / "meta" / "info.json").stat().st_mtime_ns == before
    assert steps.collected_marker(whole).exists()
    assert not (tmp_path / "whole.interrupted.0").exists()
    assert (
        len(collect_in_process) == 3
    )  # collected: the cut-short one, its redo, the whole one; none skipped ran


@pytest.mark.slow
def test_a_killed_training_run_resumes_exactly_and_one_without_a_checkpoint_restarts(
    tmp_path, monkeypatch, capsys
):
    make_force_dataset(tmp_path / "df", (10, 9), cameras={"wrist": (16, 16, 3)}, state_dim=8, action_dim=7)
    logs = tmp_path / "train.log"

    def train(out, n):
        return steps.train_policy(
            out, CONFIG, "synthetic/d_f", tmp_path / "df", steps=n, seed=7, logfile=logs, batch_size=4
        )

    # The reference: 4 steps uninterrupted, every resume point kept (a checkpoint per step).
    out = tmp_path / "run"
    with monkeypatch.context() as m:
        m.setattr(steps, "drop_resume_points", lambda out: None)
        train(out, 4)
    ckpts = out / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["000001", "000002", "000003", "000004", "last"]
    reference = load_file(ckpts / "000004" / "pretrained_model" / "model.safetensors")

    # Killed while saving step 2's checkpoint, after it was whole, between LeRobot's unlink of `last` and
    # its relink: steps 3 and 4 never saved, no `last`; the newest step directory is taken.
    for step in ("000003", "000004"):
        shutil.rmtree(ckpts / step)
    (ckpts / "last").unlink()
    assert steps.trained_step(out) == 2
    capsys.readouterr()
    train(out, 4)
    assert f"resuming {out} from step 2 of 4" in capsys.readouterr().out
    assert sorted(p.name for p in ckpts.iterdir()) == ["000004", "last"]  # resume points dropped
    resumed = load_file(ckpts / "000004" / "pretrained_model" / "model.safetensors")
    assert resumed.keys() == reference.keys()
    for key in reference:  # the same weights as the uninterrupted run: the resume is exact
        torch.testing.assert_close(resumed[key], reference[key], rtol=0, atol=1e-6, msg=key)

    # Finished: not run again.
    monkeypatch.setattr(steps, "run_logged", lambda *a: pytest.fail("a finished run was retrained"))
    assert train(out, 4) == ckpts / "last" / "pretrained_model"
    monkeypatch.undo()

    # Killed before its first checkpoint: moved aside whole, then trained from step 0.
    early = tmp_path / "early"
    early.mkdir()
    (early / "partial.txt").write_text("left by a killed run")
    train(early, 1)
    assert "holds no whole checkpoint (killed before its first)" in capsys.readouterr().out
    assert (tmp_path / "early.interrupted.0" / "partial.txt").read_text() == "left by a killed run"
    assert steps.trained_step(early) == 1


def test_a_lone_partial_checkpoint_is_not_resumed_from(tmp_path):
    # A kill during the first save leaves one step directory and no `last`: nothing to resume.
    (tmp_path / "run" / "checkpoints" / "000001" / "pretrained_model").mkdir(parents=True)
    assert steps.last_checkpoint(tmp_path / "run") is None and steps.trained_step(tmp_path / "run") == 0


def test_exclusive_admits_one_holder_at_a_time(tmp_path):
    lock = tmp_path / ".x.lock"
    with fsutil.exclusive(lock):
        fd, locked = fsutil.try_flock(lock)  # a second open file description: another process's view
        os.close(fd)
        assert not locked
    fd, locked = fsutil.try_flock(lock)
    os.close(fd)
    assert locked


def test_an_interrupted_invocation_still_counts_its_wall_time(tmp_path, monkeypatch):
    """The report's wall time sums every invocation that built the work directory, cut-short ones too."""
    monkeypatch.setattr(steps.time, "time", lambda: 1000.0)  # a fixed clock: 30 s after the start below
    steps.add_wall_time(tmp_path, 100.0)  # an earlier, finished invocation
    with pytest.raises(KeyboardInterrupt), steps.wall_time_on_failure(tmp_path, 970.0):
        raise KeyboardInterrupt  # Ctrl-C 30 s into this one
    assert json.loads((tmp_path / "wall_time.json").read_text())["seconds"] == 130.0
    with steps.wall_time_on_failure(tmp_path, 970.0):
        pass  # a block that finishes adds its own time at its end, not here
    assert json.loads((tmp_path / "wall_time.json").read_text())["seconds"] == 130.0


def test_a_seeds_own_evaluation_episodes_start_1000_apart_from_10000():
    from lerobot_lift.online.evaluate import EVAL_SEED, eval_seed

    assert EVAL_SEED == 10_000
    assert eval_seed(3, per_seed=True) == 13_000  # 10000 + 1000 * 3
    assert eval_seed(0, per_seed=True) == 10_000  # seed 0's own are the shared ones
    assert [eval_seed(s, per_seed=False) for s in (0, 3, 10)] == [10_000] * 3
    with pytest.raises(ValueError, match="a training seed is an integer >= 0, got -1"):
        eval_seed(-1, per_seed=True)
    # Seed 39's 20 episodes end at 49019, below the runners' first collection seed (50000); seed 40's would not.
    assert eval_seed(39, per_seed=True) + 20 <= 50_000
    with pytest.raises(ValueError, match=r"stop at training seed 39 \(seed 40's would start at 50000"):
        eval_seed(40, per_seed=True)
    assert eval_seed(40, per_seed=False) == 10_000


def test_a_score_cache_never_reuses_a_result_scored_on_other_episodes(tmp_path, monkeypatch):
    from lerobot_lift.online.evaluate import EvalResult

    seen = []

    def fake_eval(checkpoint, task, env, n_rollouts, overrides, max_steps, seed):
        seen.append(seed)
        return EvalResult(0.5, 0.5, [0.5] * n_rollouts, ["success"] * n_rollouts, [10] * n_rollouts, 1.0)

    monkeypatch.setattr(steps, "evaluate_checkpoint", fake_eval)
    ckpt, path = tmp_path / "stage1", tmp_path / "scores.json"
    shared = steps.ScoreCache(path, max_steps=60)
    shared.score("lift@0", ckpt, "book_insertion", {"force_mode": "reactive"}, 2)
    shared.save()
    own = steps.ScoreCache(tmp_path / "own.json", max_steps=60, eval_seed=13_000)
    own.score("lift@0", ckpt, "book_insertion", {"force_mode": "reactive"}, 2)
    assert seen == [10_000, 13_000]
    a, b = shared.results["lift@0"]["signature"], own.results["lift@0"]["signature"]
    # The shared episodes keep the signature they had before the option; the seed's own add their first.
    assert json.loads(a) == [str(ckpt), "book_insertion", {"force_mode": "reactive"}, {}, 2, 60]
    assert json.loads(b) == [*json.loads(a), 13_000]
    # Scored from 10000: not copied to another key of a cache scoring from 13000, and its key refused.
    mixed = steps.ScoreCache(path, max_steps=60, eval_seed=13_000)
    mixed.score("lift_sop@0", ckpt, "book_insertion", {"force_mode": "reactive"}, 2)
    assert seen == [10_000, 13_000, 13_000]
    with pytest.raises(
        ValueError, match=r"lift@0 was scored on the evaluation episodes from 10000, this run .*13000"
    ):
        mixed.score("lift@0", ckpt, "book_insertion", {"force_mode": "reactive"}, 2)
    # A result from before signatures were kept was scored on the shared episodes.
    mixed.results["old@0"] = {"mean_score": 0.5}
    with pytest.raises(ValueError, match="old@0 was scored on the evaluation episodes from 10000"):
        mixed.score("old@0", ckpt, "book_insertion", {}, 2)
    assert steps.ScoreCache(path, max_steps=60).score("old", ckpt, "book_insertion", {}, 2) is not None
