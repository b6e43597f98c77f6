"""Issue 2, test 1: at initialisation LIFT is output-equivalent to LeRobot's own PI05Policy."""

import pytest
import torch

from lerobot_lift import LIFTPolicy
from lerobot_lift.policy.tiny import random_batch, tiny_pi05, tiny_pi05_config

TOL = 1e-5


@pytest.fixture(scope="module")
def pair():
    torch.manual_seed(0)
    pi05 = tiny_pi05(tiny_pi05_config())
    lift = LIFTPolicy.from_pi05(pi05)
    return pi05, lift


@pytest.fixture
def batch(pair):
    _, lift = pair
    b = random_batch(lift.config, batch_size=3, generator=torch.Generator().manual_seed(1))
    b["observation.wrench"] = 5.0 * torch.randn(3, lift.config.chunk_size, 6)  # nonzero force
    return b


def _fixed(monkeypatch, model, noise, time):
    monkeypatch.setattr(model, "sample_noise", lambda shape, device: noise.clone())
    monkeypatch.setattr(model, "sample_time", lambda bsize, device: time.clone())


def test_chunks_equal_pi05_with_shared_noise(pair, batch, monkeypatch):
    pi05, lift = pair
    noise = torch.randn(3, lift.config.chunk_size, lift.config.max_action_dim)
    _fixed(monkeypatch, pi05.model, noise, torch.zeros(3))
    expected = pi05.predict_action_chunk(batch)  # LeRobot's own sampling, noise drawn inside
    reactive = lift.predict_action_chunk(batch, noise=noise, reactive_noise=noise)
    base = lift.predict_action_chunk(batch, noise=noise, reactive_noise=noise, stream="base")
    assert expected.shape == reactive.shape == (3, lift.config.chunk_size, 7)
    assert (reactive - expected).abs().max().item() <= TOL
    assert (base - expected).abs().max().item() <= TOL


def test_base_loss_equals_pi05_loss(pair, batch, monkeypatch):
    pi05, lift = pair
    noise = torch.randn(3, lift.config.chunk_size, lift.config.max_action_dim)
    time = torch.tensor([0.1, 0.5, 0.9])
    _fixed(monkeypatch, pi05.model, noise, time)
    expected, _ = pi05.forward(batch)
    expected_none, _ = pi05.forward(batch, reduction="none")
    loss, info = lift.forward(batch, noise=noise, time=time, reactive_noise=noise)
    per_sample, _ = lift.forward(batch, reduction="none", noise=noise, time=time, reactive_noise=noise)
    assert abs(info["loss_base"] - expected.item()) <= TOL
    # Shared noise: the reactive stream is the same function at init, so its loss is the same too.
    assert abs(info["loss_reactive"] - expected.item()) <= TOL
    assert abs(loss.item() - 2 * expected.item()) <= 2 * TOL
    assert per_sample.shape == (3,)
    torch.testing.assert_close(per_sample, 2 * expected_none, atol=2 * TOL, rtol=0)


def test_independent_noise_changes_only_the_reactive_loss(pair, batch):
    _, lift = pair
    noise = torch.randn(3, lift.config.chunk_size, lift.config.max_action_dim)
    other = torch.randn_like(noise)
    time = torch.full((3,), 0.4)
    _, shared = lift.forward(batch, noise=noise, time=time, reactive_noise=noise)
    _, indep = lift.forward(batch, noise=noise, time=time, reactive_noise=other)
    assert indep["loss_base"] == pytest.approx(shared["loss_base"], abs=1e-7)
    assert abs(indep["loss_reactive"] - shared["loss_reactive"]) > 1e-3


def test_grafted_reactive_expert_is_a_copy_and_force_path_is_zero_initialised(pair):
    _, lift = pair
    pwe = lift.model.paligemma_with_expert
    base = pwe.gemma_expert.model.state_dict()
    for k, v in pwe.reactive_expert.model.state_dict().items():
        assert torch.equal(v, base[k]), k
    for name in ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out"):
        for (k, a), b in zip(
            getattr(lift.model, name).state_dict().items(),
            getattr(lift.model, f"reactive_{name}").state_dict().values(),
        ):
            assert torch.equal(a, b), (name, k)
    for block in lift.model.force_cross_attn.values():
        assert torch.count_nonzero(block.o_proj.weight) == 0


def test_pi05_weights_are_carried_over_unchanged(pair):
    pi05, lift = pair
    lift_sd = lift.state_dict()
    for k, v in pi05.state_dict().items():
        assert torch.equal(lift_sd[k], v), k


def test_padded_action_steps_are_left_out_of_both_losses_as_in_pi05(pair, batch, monkeypatch):
    """LeRobot 0.7's PI05Policy.forward ignores `action_is_pad` steps; LIFT's base and reactive losses too."""
    pi05, lift = pair
    noise = torch.randn(3, lift.config.chunk_size, lift.config.max_action_dim)
    time = torch.tensor([0.2, 0.6, 0.8])
    _fixed(monkeypatch, pi05.model, noise, time)
    pad = torch.zeros(3, lift.config.chunk_size, dtype=torch.bool)
    pad[0, 7:] = True  # episodes ending 3, 6 and 0 steps before the chunk does
    pad[1, 4:] = True
    padded = {**batch, "action_is_pad": pad}
    expected, expected_info = pi05.forward(padded)
    expected_none, _ = pi05.forward(padded, reduction="none")
    unpadded, _ = pi05.forward(batch)
    assert abs(expected.item() - unpadded.item()) > 1e-4  # the padding matters for this batch

    loss, info = lift.forward(padded, noise=noise, time=time, reactive_noise=noise)
    per_sample, _ = lift.forward(padded, reduction="none", noise=noise, time=time, reactive_noise=noise)
    assert abs(info["loss_base"] - expected.item()) <= TOL
    assert abs(info["loss_reactive"] - expected.item()) <= TOL
    assert abs(loss.item() - 2 * expected.item()) <= 2 * TOL
    torch.testing.assert_close(per_sample, 2 * expected_none, atol=2 * TOL, rtol=0)
    assert info["loss_per_dim"] == pytest.approx(expected_info["loss_per_dim"], abs=TOL)
