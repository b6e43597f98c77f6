"""Issue 2, tests 3 and 4: force masking of vision-only samples, and the force path learning."""

import json
from types import SimpleNamespace

import pytest
import torch

from lerobot_lift import LIFTPolicy
from lerobot_lift.online.training import LIFTTrainPipelineConfig
from lerobot_lift.policy.tiny import random_batch, tiny_lift_config

H, L = 10, 3


def _force_params(policy):
    return {
        n: p
        for n, p in policy.named_parameters()
        if n.startswith(("model.force_encoder.", "model.force_cross_attn."))
    }


def _grads(policy, batch, sample: int | None = None):
    policy.zero_grad(set_to_none=False)
    per_sample, _ = policy.forward(batch, reduction="none")
    (per_sample.sum() if sample is None else per_sample[sample]).backward()
    return {n: p.grad.clone() for n, p in _force_params(policy).items()}


def _nonzero_cross_attn(policy):
    with torch.no_grad():
        for block in policy.model.force_cross_attn.values():
            block.o_proj.weight.normal_(std=0.1)


def test_vision_only_batch_gives_exactly_zero_force_gradients():
    torch.manual_seed(0)
    policy = LIFTPolicy(tiny_lift_config()).train()
    _nonzero_cross_attn(policy)
    batch = random_batch(policy.config, batch_size=3)
    batch["has_force"] = torch.zeros(3)  # zero placeholders are not needed: masking must suffice
    for name, grad in _grads(policy, batch).items():
        assert torch.count_nonzero(grad) == 0, name
    batch["has_force"] = torch.ones(3)
    nonzero = [n for n, g in _grads(policy, batch).items() if torch.count_nonzero(g) > 0]
    assert sorted(nonzero) == sorted(_force_params(policy))


def test_mixed_batch_vision_samples_add_no_force_gradient():
    torch.manual_seed(0)
    policy = LIFTPolicy(tiny_lift_config()).train()
    _nonzero_cross_attn(policy)
    batch = random_batch(policy.config, batch_size=2)
    batch["has_force"] = torch.tensor([1.0, 0.0])
    vision_sample = _grads(policy, batch, sample=1)
    assert all(torch.count_nonzero(g) == 0 for g in vision_sample.values())
    force_sample = _grads(policy, batch, sample=0)
    assert all(torch.count_nonzero(g) > 0 for g in force_sample.values())


def test_at_initialisation_only_the_zero_output_projection_gets_force_gradient():
    # Zero-initialised output projection: force cannot change the output yet, so the encoder and the
    # attention logits get no gradient until the projection has moved (ControlNet-style).
    torch.manual_seed(0)
    policy = LIFTPolicy(tiny_lift_config()).train()
    grads = _grads(policy, random_batch(policy.config, batch_size=2))
    for name, grad in grads.items():
        if name.endswith("o_proj.weight"):
            assert torch.count_nonzero(grad) > 0, name
        else:
            assert torch.count_nonzero(grad) == 0, name


def _force_task_batch(config, signs: torch.Tensor, generator: torch.Generator):
    """Targets that only force reveals: action dim 0 is +-1 from frame L on, by the sign of a push at 0."""
    bsz = signs.shape[0]
    batch = random_batch(config, batch_size=bsz, generator=generator)
    batch["observation.wrench"] = 0.1 * torch.randn(bsz, H, 6, generator=generator)
    batch["observation.wrench"][:, 0, 2] = 3.0 * signs
    action = torch.zeros(bsz, H, 7)
    action[:, L:, 0] = signs[:, None]
    batch["action"] = action
    # Same image and prompt for both signs, so vision cannot tell them apart.
    for key in ("observation.images.wrist", "observation.state", "observation.language.tokens"):
        batch[key] = batch[key][:1].expand_as(batch[key]).clone()
    return batch


def test_force_path_learns_the_direction_force_reveals():
    torch.manual_seed(0)
    config = tiny_lift_config(num_inference_steps=2)
    policy = LIFTPolicy(config).train()
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    signs = torch.tensor([1.0, -1.0] * 4)
    for _ in range(60):
        loss, _ = policy.forward(_force_task_batch(config, signs, g))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    policy.eval()
    test = _force_task_batch(config, torch.tensor([1.0, -1.0, 1.0, -1.0]), torch.Generator().manual_seed(9))
    # One noise for every sample: the inputs then differ only in force.
    noise = torch.randn(1, H, 8, generator=torch.Generator().manual_seed(1)).expand(4, -1, -1).contiguous()
    reactive = policy.predict_action_chunk(test, noise=noise, reactive_noise=noise)
    base = policy.predict_action_chunk(test, noise=noise, reactive_noise=noise, stream="base")
    moved = (reactive - base)[:, L:, 0].mean(dim=1)  # per sample, over the actions that can read the push
    assert moved[0] > 0.2 and moved[2] > 0.2, moved
    assert moved[1] < -0.2 and moved[3] < -0.2, moved
    # The base stream cannot see force: its chunk is the same whichever way the push went.
    assert (base - base[:1]).abs().max() < 1e-5
    assert (reactive[0] - reactive[1]).abs().max() > 1.0


def test_force_lr_scale_gives_the_force_path_its_own_learning_rate():
    # AdamW's first step moves every weight whose gradient is well above eps by lr (m / sqrt(v) = sign(g)),
    # so the largest first-step change of a parameter is its group's learning rate, a value read off here
    # independently of how the groups were built.
    torch.manual_seed(0)
    policy = LIFTPolicy(tiny_lift_config(force_lr_scale=10.0)).train()
    _nonzero_cross_attn(policy)
    lr = policy.config.optimizer_lr
    groups = policy.get_optim_params()
    optimizer = policy.config.get_optimizer_preset().build(groups)  # LeRobot's factory does the same
    assert [g["lr"] for g in optimizer.param_groups] == [lr, 10 * lr]
    trainable = {id(p) for p in policy.parameters() if p.requires_grad}
    grouped = [id(p) for g in optimizer.param_groups for p in g["params"]]
    assert sorted(grouped) == sorted(trainable)  # every trainable parameter once
    assert {id(p) for p in optimizer.param_groups[1]["params"]} == {
        id(p) for p in _force_params(policy).values()
    }

    before = {n: p.detach().clone() for n, p in policy.named_parameters()}
    loss, _ = policy.forward(random_batch(policy.config, batch_size=2))
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    step_lr = [lr, 10 * lr]
    moved = {n: (p.detach() - before[n]).abs().max().item() for n, p in policy.named_parameters()}
    force = _force_params(policy)
    for name in force:
        assert abs(moved[name] - step_lr[1]) < 0.01 * step_lr[1], (name, moved[name], step_lr)
    others = [n for n, p in policy.named_parameters() if p.requires_grad and n not in force and moved[n] > 0]
    assert others
    for name in others:
        assert moved[name] < step_lr[0] * 1.01, (name, moved[name], step_lr)


def test_force_lr_scale_survives_pi05s_cosine_schedule():
    policy = LIFTPolicy(tiny_lift_config(force_lr_scale=4.0, lr_schedule="cosine"))
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = policy.config.get_scheduler_preset().build(optimizer, num_training_steps=100)
    for _ in range(30):  # through the warm-up into the decay
        optimizer.step()
        scheduler.step()
    rest, force = (g["lr"] for g in optimizer.param_groups)
    assert 0 < rest < policy.config.optimizer_lr and abs(force / rest - 4) < 1e-9


def test_force_lr_scale_one_keeps_a_single_parameter_group():
    policy = LIFTPolicy(tiny_lift_config())
    params = policy.get_optim_params()
    assert all(isinstance(p, torch.nn.Parameter) for p in params)
    assert len(params) == sum(p.requires_grad for p in policy.parameters())


def test_lift_train_refuses_a_force_lr_scale_it_would_ignore(tmp_path):
    check = LIFTTrainPipelineConfig._check_force_lr_scale
    run = SimpleNamespace(
        policy=tiny_lift_config(force_lr_scale=2.0), use_policy_training_preset=False, resume=False
    )
    with pytest.raises(ValueError, match="use_policy_training_preset=false trains every parameter at one"):
        check(run)
    run.use_policy_training_preset = True
    check(run)  # a new run: any scale
    (tmp_path / "pretrained_model").mkdir()
    (tmp_path / "pretrained_model" / "config.json").write_text(
        json.dumps({"type": "lift"})
    )  # before the field
    run.resume, run.checkpoint_path = True, tmp_path
    with pytest.raises(ValueError, match=r"cannot change on resume: .* has 1.0, this run asks for 2.0"):
        check(run)
    run.policy.force_lr_scale = 1.0
    check(run)  # resumed as saved
