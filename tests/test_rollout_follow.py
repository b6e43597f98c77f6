"""The sim actor following the learner's channel: newer checkpoints swapped in between rollouts, unfit ones
refused (weights and statistics kept) and quarantined, a machine's own failure raised as itself."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from lift_test_utils import dagger_config, run_sim_actor
from safetensors.torch import load_file, save_file

from lerobot_lift.online.checkpoints import CheckpointChannel
from lerobot_lift.online.rollout_log import read_jsonl


def _learner_checkpoint(stage1: Path, out: Path, shift: float = 0.1) -> Path:
    """What a learner publishes after stage one: other weights, the same config and processors."""
    shutil.copytree(stage1, out)
    weights = load_file(str(out / "model.safetensors"))
    changed = {
        k: (v + shift if "force_cross_attn" in k and v.is_floating_point() else v) for k, v in weights.items()
    }
    save_file(changed, str(out / "model.safetensors"))
    return out


def _nan_weights(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    weights = load_file(str(dst / "model.safetensors"))
    key = next(k for k in weights if k.endswith("o_proj.weight"))
    weights[key][0, 0] = float("nan")
    save_file(weights, str(dst / "model.safetensors"))
    return dst


def _action_dim_6(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    config = json.loads((dst / "config.json").read_text())
    config["output_features"]["action"]["shape"] = [6]
    (dst / "config.json").write_text(json.dumps(config))
    return dst


def _overflowing_weights(src: Path, dst: Path) -> Path:
    """Finite weights that overflow in the forward pass: only the dry run can tell."""
    shutil.copytree(src, dst)
    weights = load_file(str(dst / "model.safetensors"))
    weights = {k: v * 1e30 if v.is_floating_point() and v.dim() >= 2 else v for k, v in weights.items()}
    save_file(weights, str(dst / "model.safetensors"))
    return dst


def _unparsable_config(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)  # a LeRobot 0.7 checkpoint holds a tokenizer/ folder
    (dst / "config.json").write_text('{"type": "lift", "force_mode": "no such mode"}')
    return dst


DEFECTS = {
    "nan_weights": (_nan_weights, "NaN/Inf"),
    "action_dim_6": (_action_dim_6, r"output_features"),
    "overflowing_weights": (_overflowing_weights, "non-finite action"),
    "unparsable_config": (_unparsable_config, "LIFTConfig"),
}


def _misfit(defect: str):
    def make(src: Path, dst: Path) -> Path:
        shutil.copytree(src, dst)
        weights = {k: v.clone() for k, v in load_file(str(dst / "model.safetensors")).items()}
        key = next(k for k in weights if "force_cross_attn" in k and k.endswith("o_proj.weight"))
        if defect == "wrong_shape":
            weights[key] = torch.zeros(3, 3)
        elif defect == "missing_key":
            del weights[key]
        else:
            weights["model.no_such_module.weight"] = torch.zeros(2)
        save_file(weights, str(dst / "model.safetensors"))
        return dst

    return make


for _defect in ("wrong_shape", "missing_key", "unexpected_key"):
    DEFECTS[_defect] = (
        _misfit(_defect),
        "no_such_module" if _defect == "unexpected_key" else "o_proj.weight",
    )


def _running(ctx) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in ctx.policy.policy.state_dict().items()}


@pytest.mark.parametrize("defect", list(DEFECTS))
def test_an_unfit_checkpoint_is_refused_keeping_the_running_weights_and_quarantined_for_every_actor(
    tmp_path, book_stage_one, defect
):
    stage1 = book_stage_one["stage1"]
    good = _learner_checkpoint(stage1, tmp_path / "good")
    make, reason = DEFECTS[defect]
    bad = make(good, tmp_path / "bad")
    cfg = dagger_config(tmp_path, book_stage_one, max_rollouts=2, max_steps=4, max_online_samples=None)
    channel = CheckpointChannel(cfg.channel_root)
    channel.publish(good, step=10)
    seen = {}

    def prepare(ctx, strategy):
        assert strategy.checkpoint_step == 10  # pulled at setup
        seen["before"] = _running(ctx)
        channel.publish(bad, step=20)  # pulled before rollout 0

    ctx, strategy = run_sim_actor(cfg, prepare=prepare)
    assert strategy.checkpoint_step == 10 and 20 in strategy.rejected_steps
    after = _running(ctx)
    assert all(torch.equal(after[k], v) for k, v in seen["before"].items())
    for name, value in load_file(str(good / "model.safetensors")).items():
        assert torch.equal(after[name], value), name
    assert re.search(reason, channel.quarantined(20)["reason"])
    assert channel.latest().step == 10  # a restarted actor does not take step 20 again
    assert [r["checkpoint_step"] for r in read_jsonl(cfg.actor_dir / "rollouts.jsonl")] == [10, 10]


def test_a_checkpoint_whose_files_do_not_match_their_manifest_is_never_loaded(tmp_path, book_stage_one):
    cfg = dagger_config(tmp_path, book_stage_one, max_rollouts=1, max_steps=4, max_online_samples=None)
    channel = CheckpointChannel(cfg.channel_root)
    newer = channel.publish(_learner_checkpoint(book_stage_one["stage1"], tmp_path / "good"), step=20)
    weights = newer.path / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-10] + b"corruption")  # same size, other bytes
    _, strategy = run_sim_actor(cfg)
    assert strategy.checkpoint_step == 0 and channel.quarantined(20) is None


def test_a_newer_checkpoint_is_swapped_in_between_rollouts_with_its_weights_and_statistics(
    tmp_path, book_stage_one
):
    stage1 = book_stage_one["stage1"]
    newer = _learner_checkpoint(stage1, tmp_path / "newer", shift=0.3)
    # New normaliser statistics too, as a learner's checkpoint on a grown D_f has.
    stats_file = next(newer.glob("policy_preprocessor_step_*_normalizer_processor.safetensors"))
    stats = load_file(str(stats_file))
    key = next(k for k in stats if k.startswith("observation.wrench.") and k.endswith("std"))
    stats[key] = stats[key] * 2
    save_file(stats, str(stats_file))
    cfg = dagger_config(tmp_path, book_stage_one, max_rollouts=3, max_steps=6, max_online_samples=None)
    channel = CheckpointChannel(cfg.channel_root)

    def prepare(ctx, strategy):
        real = strategy.rollouts.finish

        def finish(*args, **kwargs):
            record = real(*args, **kwargs)
            if record is not None and record["rollout"] == 0:
                channel.publish(newer, step=30)  # published during rollout 0, run from rollout 1
            return record

        strategy.rollouts.finish = finish

    ctx, _ = run_sim_actor(cfg, prepare=prepare)
    assert [r["checkpoint_step"] for r in read_jsonl(cfg.actor_dir / "rollouts.jsonl")] == [0, 30, 30]
    running = ctx.policy.policy.state_dict()
    for name, value in load_file(str(newer / "model.safetensors")).items():
        assert torch.equal(running[name], value), name
    normalizer = next(
        s for s in ctx.policy.preprocessor.steps if type(s).__name__ == "NormalizerProcessorStep"
    )
    assert torch.equal(normalizer.state_dict()[key], stats[key])


@pytest.mark.parametrize("error", [MemoryError(), OSError(28, "No space left on device")])
def test_a_machine_error_in_the_actors_dry_run_is_raised_as_itself_and_quarantines_nothing(
    tmp_path, book_stage_one, monkeypatch, error
):
    cfg = dagger_config(tmp_path, book_stage_one, max_rollouts=1, max_steps=4, max_online_samples=None)
    channel = CheckpointChannel(cfg.channel_root)
    channel.publish(_learner_checkpoint(book_stage_one["stage1"], tmp_path / "good"), step=10)
    from lerobot_lift.rollout.strategy import LIFTDAggerStrategy

    def broken(self, ctx):
        raise error

    monkeypatch.setattr(LIFTDAggerStrategy, "_dry_run", broken)
    with pytest.raises(type(error)):
        run_sim_actor(cfg)
    assert channel.quarantined(10) is None and channel.latest().step == 10  # still eligible


def test_an_unfit_checkpoint_in_a_read_only_channel_is_refused_by_this_actor(
    tmp_path, book_stage_one, monkeypatch
):
    """A channel synced read-only cannot take the quarantine mark: the actor still refuses the checkpoint."""
    cfg = dagger_config(tmp_path, book_stage_one, max_rollouts=2, max_steps=4, max_online_samples=None)
    channel = CheckpointChannel(cfg.channel_root)
    channel.publish(_nan_weights(book_stage_one["stage1"], tmp_path / "bad"), step=20)

    def read_only(self, ckpt, reason):
        raise PermissionError(13, "Read-only file system", str(ckpt.path))

    monkeypatch.setattr(CheckpointChannel, "quarantine", read_only)
    _, strategy = run_sim_actor(cfg)
    assert strategy.checkpoint_step == 0 and strategy.rejected_steps == {20}
    assert strategy.follower.timing.loads == 1  # refused once, not tried again before the second rollout


def test_dagger_rounds_wait_for_a_newer_checkpoint_and_the_first_push_is_waited_for(tmp_path, book_stage_one):
    cfg = dagger_config(
        tmp_path,
        book_stage_one,
        max_rollouts=2,
        max_steps=6,
        max_online_samples=None,
        samples_per_checkpoint=1,
        first_checkpoint_timeout_s=0.5,
    )

    def prepare(ctx, strategy):
        strategy.config.round_timeout_s = 0.3

    _, strategy = run_sim_actor(cfg, prepare=prepare)
    timing = strategy.follower.timing
    # No learner: the first push is waited for (up to 0.5 s), and a newer one after the first round (0.3 s).
    assert timing.waiting_s >= 0.5 and timing.round_wait_s >= 0.3 and strategy.rollouts.next_index == 2
    summary = json.loads((cfg.actor_dir / "actor_summary.json").read_text())
    assert summary["waiting_s"] == pytest.approx(timing.waiting_s)
    assert np.isfinite(summary["online_samples_per_minute"])


@pytest.mark.parametrize("running_file", ["kept", "pruned_during_the_check", "gone_before_the_swap"])
def test_a_failed_dry_run_puts_the_running_weights_back_even_if_their_checkpoint_is_pruned(
    tmp_path, book_stage_one, monkeypatch, running_file
):
    """From the running checkpoint's own file, opened before the swap: a prune during the check cannot take
    it away; only where it is already gone is a copy of the weights taken."""
    from lerobot_lift.rollout.strategy import LIFTDAggerStrategy

    cfg = dagger_config(tmp_path, book_stage_one, max_rollouts=1, max_steps=3, max_online_samples=None)
    channel = CheckpointChannel(cfg.channel_root)
    first = channel.publish(_learner_checkpoint(book_stage_one["stage1"], tmp_path / "a", shift=0.2), step=10)
    second = _learner_checkpoint(book_stage_one["stage1"], tmp_path / "b", shift=0.5)
    seen = {}
    real_dry_run = LIFTDAggerStrategy._dry_run

    def dry_run(self, ctx):
        if self.follower.step == 10 and "before" in seen:  # the check of step 20
            if running_file == "pruned_during_the_check":
                shutil.rmtree(first.path.parent)
            raise RuntimeError("mat1 and mat2 shapes cannot be multiplied")
        return real_dry_run(self, ctx)

    def prepare(ctx, strategy):
        seen["before"] = _running(ctx)
        if running_file == "gone_before_the_swap":
            (first.path / "model.safetensors").unlink()
        channel.publish(second, step=20)

    monkeypatch.setattr(LIFTDAggerStrategy, "_dry_run", dry_run)
    ctx, strategy = run_sim_actor(cfg, prepare=prepare)
    assert strategy.checkpoint_step == 10 and "dry run" in channel.quarantined(20)["reason"]
    after = _running(ctx)
    assert all(torch.equal(after[k], v) for k, v in seen["before"].items())
