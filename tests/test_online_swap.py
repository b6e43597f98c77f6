"""Swapping a running policy and its pipelines to a newer checkpoint in place (``lerobot_lift.online.swap``)."""

import json
import shutil

import pytest
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies.factory import make_pre_post_processors
from lift_rollout_fakes import learner_checkpoint, stage_one
from safetensors.torch import load_file, save_file

from lerobot_lift import LIFTPolicy
from lerobot_lift.online.bundle import PolicyBundle
from lerobot_lift.online.swap import CheckpointMismatchError, config_differences, swap_in_place
from lerobot_lift.policy.grafting import CheckpointKeyError


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    root = tmp_path_factory.mktemp("swap")
    stage = stage_one(root / "stage")
    return stage, learner_checkpoint(stage, root / "learner")


def running(path):
    policy = LIFTPolicy.from_pretrained(path)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(path))
    return policy, pre, post, PreTrainedConfig.from_pretrained(path)


def normalizer(pipeline):
    return next(s for s in pipeline.steps if s.state_dict())


def test_weights_and_normaliser_stats_are_copied_into_the_running_objects(checkpoints):
    stage, learner = checkpoints
    policy, pre, post, config = running(stage)
    objects = (id(policy), id(pre), id(post), id(normalizer(pre)))
    new_config = swap_in_place(policy, pre, post, config, learner)
    assert (id(policy), id(pre), id(post), id(normalizer(pre))) == objects  # in place
    expected = load_file(str(learner / "model.safetensors"))
    state = policy.state_dict()
    assert all(torch.equal(state[k], v) for k, v in expected.items())
    assert torch.equal(normalizer(pre).state_dict()["observation.state.q99"], torch.full((7,), 2.0))
    _, learner_pre, learner_post, _ = running(learner)
    for a, b in ((post, learner_post), (pre, learner_pre)):
        for k, v in normalizer(b).state_dict().items():
            assert torch.equal(normalizer(a).state_dict()[k], v), k
    assert new_config.type == "lift"


def test_a_learner_checkpoints_naming_fields_do_not_count_as_differences(checkpoints):
    stage, _ = checkpoints
    a = PreTrainedConfig.from_pretrained(stage)
    b = PreTrainedConfig.from_pretrained(stage)
    b.pretrained_path, b.push_to_hub, b.action_feature_names = "stage", False, ["a0"] * 7
    assert config_differences(a, b) == []
    b.latency_offset = 2
    assert config_differences(a, b) == ["latency_offset: 3 -> 2"]


def test_a_learner_trained_at_another_rate_still_swaps_in(checkpoints):
    # The shipped DAgger learners train at 3e-4 from a stage one trained at 1e-3: same inference.
    stage, _ = checkpoints
    a = PreTrainedConfig.from_pretrained(stage)
    b = PreTrainedConfig.from_pretrained(stage)
    b.optimizer_lr, b.force_lr_scale, b.lr_schedule, b.scheduler_warmup_steps = 3e-4, 10.0, "cosine", 7
    assert config_differences(a, b) == []


def test_a_checkpoint_with_other_settings_is_refused_and_nothing_changes(checkpoints, tmp_path):
    stage, learner = checkpoints
    other = tmp_path / "other"
    shutil.copytree(learner, other)
    cfg = json.loads((other / "config.json").read_text())
    cfg["latency_offset"] = 2
    (other / "config.json").write_text(json.dumps(cfg))
    policy, pre, post, config = running(stage)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    with pytest.raises(CheckpointMismatchError, match=r"latency_offset: 3 -> 2"):
        swap_in_place(policy, pre, post, config, other)
    assert all(torch.equal(policy.state_dict()[k], v) for k, v in before.items())


def test_weights_that_do_not_fit_are_refused_before_anything_is_written(checkpoints, tmp_path):
    stage, learner = checkpoints
    broken = tmp_path / "broken"
    shutil.copytree(learner, broken)
    weights = load_file(str(broken / "model.safetensors"))
    key = next(k for k in weights if "force_encoder" in k)
    del weights[key]
    save_file(weights, str(broken / "model.safetensors"))
    policy, pre, post, config = running(stage)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    stats_before = normalizer(pre).state_dict()
    with pytest.raises(CheckpointKeyError, match=key.replace(".", r"\.")):
        swap_in_place(policy, pre, post, config, broken)
    assert all(torch.equal(policy.state_dict()[k], v) for k, v in before.items())
    assert all(torch.equal(normalizer(pre).state_dict()[k], v) for k, v in stats_before.items())


def test_a_checkpoint_with_nan_weights_is_refused_before_anything_is_written(checkpoints, tmp_path):
    stage, learner = checkpoints
    broken = tmp_path / "nan"
    shutil.copytree(learner, broken)
    weights = load_file(str(broken / "model.safetensors"))
    key = next(k for k in weights if "force_encoder" in k and weights[k].is_floating_point())
    weights[key].view(-1)[0] = float("nan")
    save_file(weights, str(broken / "model.safetensors"))
    policy, pre, post, config = running(stage)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    with pytest.raises(CheckpointMismatchError, match="NaN/Inf in 1 tensor.*" + key.replace(".", r"\.")):
        swap_in_place(policy, pre, post, config, broken)
    assert all(torch.equal(policy.state_dict()[k], v) for k, v in before.items())


def test_a_peft_adapter_is_swapped_into_a_running_peft_policy_and_loaded_by_the_actor(checkpoints, tmp_path):
    from lerobot.common.train_utils import save_peft_adapter
    from peft import get_peft_model_state_dict

    stage, _ = checkpoints

    def adapter(out, shift):
        policy = LIFTPolicy.from_pretrained(stage)
        policy.config.pretrained_path = stage
        model = policy.wrap_with_peft(peft_cli_overrides={"r": 2})
        with torch.no_grad():
            for p in model.parameters():
                if p.requires_grad:
                    p.add_(shift)
        save_peft_adapter(model, out)
        model.config.save_pretrained(out)
        for name in stage.iterdir():  # the processors, as lerobot-train saves them beside the adapter
            if name.name.startswith("policy_") or name.name == "tokenizer":
                (shutil.copytree if name.is_dir() else shutil.copy)(name, out / name.name)
        return model

    model = adapter(tmp_path / "a", 0.0)
    published = adapter(tmp_path / "b", 0.01)
    pre, post = make_pre_post_processors(model.config, pretrained_path=str(stage))
    swap_in_place(model, pre, post, PreTrainedConfig.from_pretrained(tmp_path / "a"), tmp_path / "b")
    got, expected = get_peft_model_state_dict(model), get_peft_model_state_dict(published)
    assert set(got) == set(expected) and all(torch.equal(got[k], expected[k]) for k in got)

    # The sim actor loads such a checkpoint whole as LeRobot's make_policy does: base, then adapter.
    bundle = PolicyBundle.load(tmp_path / "b", step=1)
    loaded = get_peft_model_state_dict(bundle.policy)
    assert set(loaded) == set(expected) and all(torch.equal(loaded[k], expected[k]) for k in loaded)
