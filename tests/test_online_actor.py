"""Issue 6: the actor's policy swap between rollouts (weights copied in place when only they changed)."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest
import torch
from lift_test_utils import sim_dataset, untrained_stage_one
from safetensors.torch import save_file, save_model

from lerobot_lift.online.bundle import ImageSizeMismatchError, PolicyBundle
from lerobot_lift.policy.grafting import CheckpointKeyError
from lerobot_lift.sim import make_env


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """a: a tiny stage-one checkpoint; b: the same config and processors with other weights."""
    root = tmp_path_factory.mktemp("swap")
    a = untrained_stage_one(root / "a", sim_dataset(root / "dv", episodes=2))
    b = root / "b"
    shutil.copytree(a, b)
    policy = PolicyBundle.load(a, 0).policy
    torch.manual_seed(1)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.01 * torch.randn_like(p))
    save_model(policy, str(b / "model.safetensors"))  # what a learner's next checkpoint changes
    return a, b


def _state(policy) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in policy.state_dict().items()}


@pytest.mark.parametrize(
    "overrides", [None, {"force_mode": "none"}], ids=["as_saved", "vision_only_override"]
)
def test_swap_copies_the_weights_in_place_and_equals_a_fresh_load(checkpoints, overrides):
    """Also when the actor overrides the force mode: the swap loads by from_pretrained's rule."""
    a, b = checkpoints
    bundle = PolicyBundle.load(a, 0, overrides=overrides)
    before = _state(bundle.policy)
    swapped = bundle.swap_weights(b, 2)
    assert swapped is not None and swapped.policy is bundle.policy and swapped.step == 2
    assert swapped.preprocessor is bundle.preprocessor and swapped.source == str(b)
    fresh = PolicyBundle.load(b, 2, overrides=overrides).policy.state_dict()
    after = swapped.policy.state_dict()
    assert after.keys() == fresh.keys()
    assert all(torch.equal(after[k], fresh[k]) for k in fresh)
    assert any(not torch.equal(after[k], before[k]) for k in before)  # the weights did change


def test_overrides_are_checked_like_policy_flags_and_named_when_wrong(checkpoints):
    a, _ = checkpoints
    bundle = PolicyBundle.load(a, 0, overrides={"force_mode": "none"})
    assert bundle.policy.config.force_mode == "none" and bundle.saved_config.force_mode == "reactive"
    with pytest.raises(ValueError, match="forcemode"):  # misspelled: not a new attribute
        PolicyBundle.load(a, 0, overrides={"forcemode": "none"})
    with pytest.raises(ValueError, match=r"latency_offset L=99 must be in \[0, chunk_size="):
        PolicyBundle.load(a, 0, overrides={"latency_offset": 99})


def test_a_checkpoint_with_another_config_is_not_swapped_in_place(checkpoints, tmp_path):
    a, b = checkpoints
    other = tmp_path / "other"
    shutil.copytree(b, other)
    config = json.loads((other / "config.json").read_text())
    config["latency_offset"] = 2
    (other / "config.json").write_text(json.dumps(config))
    bundle = PolicyBundle.load(a, 0)
    before = _state(bundle.policy)
    assert bundle.swap_weights(other, 3) is None  # the actor then loads it whole
    assert all(torch.equal(v, before[k]) for k, v in bundle.policy.state_dict().items())


def test_checkpoints_carry_a_tokenizer_folder_and_a_change_in_it_is_not_swapped_in_place(
    checkpoints, tmp_path
):
    """LeRobot 0.7's tokenizer step saves its tokenizer in tokenizer/: it counts as a processor file."""
    a, b = checkpoints
    assert (a / "tokenizer" / "tokenizer.json").is_file()
    other = tmp_path / "other"
    shutil.copytree(b, other)
    tokenizer_config = other / "tokenizer" / "tokenizer_config.json"
    config = json.loads(tokenizer_config.read_text())
    config["model_max_length"] = 7
    tokenizer_config.write_text(json.dumps(config))
    bundle = PolicyBundle.load(a, 0)
    assert bundle.swap_weights(other, 3) is None
    (other / "tokenizer" / "tokenizer_config.json").unlink()
    assert bundle.swap_weights(other, 3) is None
    assert bundle.swap_weights(b, 3) is not None  # the same tokenizer folder: weights only


@pytest.mark.parametrize("defect", ["wrong_shape", "missing_key", "unexpected_key"])
def test_weights_that_do_not_fit_raise_and_leave_the_running_policy_untouched(checkpoints, tmp_path, defect):
    a, _ = checkpoints
    bad = tmp_path / "bad"
    shutil.copytree(a, bad)
    bundle = PolicyBundle.load(a, 0)
    before = _state(bundle.policy)
    state = {k: v.clone().add_(1.0) for k, v in before.items()}
    key = next(k for k in state if "force_cross_attn" in k and k.endswith("o_proj.weight"))
    if defect == "wrong_shape":
        state[key] = torch.zeros(3, 3)
    elif defect == "missing_key":
        del state[key]
    else:
        state["model.no_such_module.weight"] = torch.zeros(2)
    save_file(state, str(bad / "model.safetensors"))
    with pytest.raises(CheckpointKeyError, match="no_such_module" if defect == "unexpected_key" else key):
        bundle.swap_weights(bad, 5)
    assert all(torch.equal(v, before[k]) for k, v in bundle.policy.state_dict().items())


@pytest.mark.parametrize("running_file", ["kept", "gone_before_the_swap"])
def test_a_failed_check_puts_the_running_weights_back(checkpoints, tmp_path, monkeypatch, running_file):
    """From the running checkpoint's own file, held open, even if the channel prunes it during the check;
    a copy of the weights in memory only where that file is already gone."""
    from lerobot_lift.online import bundle as bundle_module

    a, b = checkpoints
    running = tmp_path / "running"
    shutil.copytree(a, running)
    bundle = PolicyBundle.load(running, 0)
    before = _state(bundle.policy)
    copies = []
    real_copy = bundle_module._weights_in_memory
    monkeypatch.setattr(bundle_module, "_weights_in_memory", lambda p: copies.append(1) or real_copy(p))
    if running_file == "gone_before_the_swap":
        (running / "model.safetensors").unlink()

    def check(swapped):
        assert any(not torch.equal(v, before[k]) for k, v in swapped.policy.state_dict().items())
        shutil.rmtree(running, ignore_errors=True)  # the channel prunes the running checkpoint meanwhile
        raise ValueError("dry run failed")

    with pytest.raises(ValueError, match="dry run failed"):
        bundle.swap_weights(b, 5, check=check)
    after = bundle.policy.state_dict()
    assert after.keys() == before.keys() and all(torch.equal(after[k], before[k]) for k in before)
    assert copies == ([] if running_file == "kept" else [1])


def test_evaluation_repeats_exactly_and_leaves_the_global_rng_alone(checkpoints):
    """Common random numbers: the same checkpoint acts and scores the same, rollout for rollout."""
    from lerobot_lift.online.evaluate import evaluate_policy

    bundle = PolicyBundle.load(checkpoints[0], 0)
    actions: list[list] = []
    act = bundle.act
    bundle.act = lambda obs, task: actions[-1].append(act(obs, task)) or actions[-1][-1]
    torch.manual_seed(123)
    state = torch.random.get_rng_state()
    runs = []
    for _ in range(2):
        actions.append([])
        runs.append(evaluate_policy(bundle, "book_insertion", {"image_size": 32}, n_rollouts=2, max_steps=15))
    assert torch.equal(torch.random.get_rng_state(), state)
    assert len(actions[0]) == len(actions[1]) == sum(runs[0].steps)
    assert all(np.array_equal(x, y) for x, y in zip(actions[0], actions[1], strict=True))
    assert runs[0].steps == runs[1].steps and runs[0].scores == runs[1].scores
    assert not np.array_equal(actions[0][0], actions[0][runs[0].steps[0]])  # rollouts differ (seed + i)


def test_an_env_at_another_image_size_is_refused_naming_both_sizes(checkpoints):
    """A policy trained on 32 px images, evaluated on a 48 px env: an error, not a silent resize."""
    from lerobot_lift.online.evaluate import evaluate_policy

    bundle = PolicyBundle.load(checkpoints[0], 0)
    with pytest.raises(
        ImageSizeMismatchError, match=r"trained on 32x32 'wrist' images but the env renders 48x48"
    ):
        evaluate_policy(bundle, "book_insertion", {"image_size": 48}, n_rollouts=1, max_steps=2)
    bundle.check_env(make_env("book_insertion", image_size=32))  # the policy's own size passes
    bundle.check_env(make_env("book_insertion", obs_type="state"))  # no cameras, nothing to compare


def _channel_actor(tmp_path, initial):
    """An actor on the sim with an empty D_f and channel, running ``initial`` as step 0."""
    from lerobot_lift.data.recorder import ForceEpisodeRecorder
    from lerobot_lift.online.actor import Actor, ActorSettings
    from lerobot_lift.online.checkpoints import CheckpointChannel
    from lerobot_lift.online.config import DAggerConfig
    from lerobot_lift.online.corrector import ScriptedCorrector
    from lerobot_lift.online.dagger import ensure_online_dataset
    from lerobot_lift.sim.experts import make_expert

    cfg = DAggerConfig.from_dict(
        {
            "name": "t",
            "task": "book_insertion",
            "workdir": str(tmp_path / "run"),
            "offline": {"repo_id": "local/dv", "root": str(tmp_path / "dv")},
            "initial_policy": str(initial),
            "env": {"image_size": 32},
        }
    )
    ensure_online_dataset(cfg)
    env = make_env("book_insertion", image_size=32)
    return Actor(
        env,
        ScriptedCorrector(make_expert(env)),
        ForceEpisodeRecorder.open(cfg.online_root),
        CheckpointChannel(cfg.channel_root),
        cfg.actor_dir,
        initial,
        ActorSettings(),
    )


def _nan_weights(src, dst):
    shutil.copytree(src, dst)
    state = {k: v.clone() for k, v in PolicyBundle.load(src, 0).policy.state_dict().items()}
    key = next(k for k in state if k.endswith("o_proj.weight"))
    state[key][0, 0] = float("nan")
    save_file(state, str(dst / "model.safetensors"))
    return dst, key


def _action_dim_6(src, dst):
    """A checkpoint of another config: 6 action dims where the running policy has 7."""
    shutil.copytree(src, dst)
    config = json.loads((dst / "config.json").read_text())
    config["output_features"]["action"]["shape"] = [6]
    (dst / "config.json").write_text(json.dumps(config))
    return dst


def _overflowing_weights(src, dst):
    """Finite weights that overflow in the forward pass: only the dry run can tell."""
    shutil.copytree(src, dst)
    state = {k: v.clone() for k, v in PolicyBundle.load(src, 0).policy.state_dict().items()}
    state = {k: v * 1e30 if v.is_floating_point() and v.dim() >= 2 else v for k, v in state.items()}
    save_file(state, str(dst / "model.safetensors"))
    return dst


@pytest.mark.parametrize("defect", ["nan_weights", "action_dim_6", "overflowing_weights"])
def test_an_unfit_checkpoint_is_refused_before_the_swap_and_quarantined_for_a_restarted_actor(
    checkpoints, tmp_path, defect
):
    a, b = checkpoints
    actor = _channel_actor(tmp_path, a)
    try:
        actor.channel.publish(b, step=10)
        actor.maybe_swap_policy()
        assert actor.bundle.step == 10
        before = _state(actor.bundle.policy)
        if defect == "nan_weights":
            bad, _ = _nan_weights(b, tmp_path / "bad")
            reason = "NaN/Inf"
        elif defect == "action_dim_6":
            bad, reason = (
                _action_dim_6(b, tmp_path / "bad"),
                r"action: running \('ACTION', \(7,\)\), checkpoint \('ACTION', \(6,\)\)",
            )
        else:
            bad, reason = _overflowing_weights(b, tmp_path / "bad"), "non-finite action"
        actor.channel.publish(bad, step=20)
        actor.maybe_swap_policy()
        assert actor.bundle.step == 10  # the running policy kept, its weights untouched
        assert all(torch.equal(v, before[k]) for k, v in actor.bundle.policy.state_dict().items())
        assert re.search(reason, actor.channel.quarantined(20)["reason"])
        assert actor.channel.latest().step == 10  # a restarted actor does not take step 20 again
    finally:
        actor.recorder.finalize()


def test_an_unfit_checkpoint_in_a_read_only_channel_is_refused_by_this_actor(
    checkpoints, tmp_path, monkeypatch
):
    """A channel synced read-only cannot take the quarantine mark: the actor still refuses the checkpoint."""
    a, b = checkpoints
    actor = _channel_actor(tmp_path, a)
    try:
        actor.channel.publish(b, step=10)
        actor.maybe_swap_policy()
        bad, _ = _nan_weights(b, tmp_path / "bad")
        actor.channel.publish(bad, step=20)

        def read_only(ckpt, reason):
            raise PermissionError(13, "Read-only file system", str(ckpt.path))

        monkeypatch.setattr(actor.channel, "quarantine", read_only)
        actor.maybe_swap_policy()
        assert actor.bundle.step == 10 and 20 in actor.rejected
        actor.maybe_swap_policy()  # not tried again by this process
        assert actor.bundle.step == 10
    finally:
        actor.recorder.finalize()


@pytest.mark.parametrize("error", [OSError(28, "No space left on device"), MemoryError()])
def test_a_machine_error_in_the_dry_run_is_raised_as_itself_not_as_an_unfit_checkpoint(error, monkeypatch):
    """The actor quarantines only a CheckpointValidationError; a full disk or no memory is this machine's."""
    from types import SimpleNamespace

    from lerobot_lift.online.bundle import CheckpointValidationError

    bundle = PolicyBundle(SimpleNamespace(reset=lambda: None), None, None, step=1, source="ckpt")

    def act(observation, task):
        raise error

    monkeypatch.setattr(bundle, "act", act)
    with pytest.raises(type(error)) as raised:
        bundle.dry_run({}, "t")
    assert not isinstance(raised.value, CheckpointValidationError)

    def broken(observation, task):
        raise RuntimeError("mat1 and mat2 shapes cannot be multiplied")

    monkeypatch.setattr(bundle, "act", broken)
    with pytest.raises(CheckpointValidationError, match="dry forward pass failed"):
        bundle.dry_run({}, "t")
