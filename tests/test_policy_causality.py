"""Issue 2, test 2: causality by perturbation, on a policy whose force path is no longer zero."""

import pytest
import torch
from lift_test_utils import force_reading_policy

from lerobot_lift import LIFTPolicy
from lerobot_lift.policy.tiny import random_batch

H, L, D = 10, 3, 8
ATOL = 1e-6


@pytest.fixture(scope="module")
def policy():
    return force_reading_policy()


@pytest.fixture
def inputs(policy):
    g = torch.Generator().manual_seed(3)
    batch = random_batch(policy.config, batch_size=2, generator=g)
    return batch, torch.randn(2, H, D, generator=g), torch.randn(2, H, D, generator=g)


def _both(policy, batch, noise, rnoise):
    react = policy.predict_action_chunk(batch, noise=noise, reactive_noise=rnoise)
    base = policy.predict_action_chunk(batch, noise=noise, reactive_noise=rnoise, stream="base")
    return react, base


def _changed_steps(a, b) -> list[int]:
    return [i for i in range(H) if (a[:, i] - b[:, i]).abs().max().item() > ATOL]


@pytest.mark.parametrize("j", [0, 2, 5, 6])
def test_force_frame_j_changes_reactive_actions_from_j_plus_latency_only(policy, inputs, j):
    batch, noise, rnoise = inputs
    react, base = _both(policy, batch, noise, rnoise)
    poked = dict(batch)
    poked["observation.wrench"] = batch["observation.wrench"].clone()
    poked["observation.wrench"][:, j] += 20.0
    react2, base2 = _both(policy, poked, noise, rnoise)
    assert _changed_steps(react, react2) == list(range(j + L, H))
    assert torch.equal(base, base2)


@pytest.mark.parametrize("k", [0, 4, 9])
def test_reactive_noise_at_k_changes_r_i_only_for_i_at_least_k(policy, inputs, k):
    batch, noise, rnoise = inputs
    react, base = _both(policy, batch, noise, rnoise)
    rnoise2 = rnoise.clone()
    rnoise2[:, k] += 3.0
    react2, base2 = _both(policy, batch, noise, rnoise2)
    assert _changed_steps(react, react2) == list(range(k, H))
    assert torch.equal(base, base2)


def test_last_reactive_action_reads_no_base_token(policy, inputs):
    """r_{H-1} attends to no base token: corrupting every cached base key/value leaves it unchanged.

    (It still depends on the base *noise* indirectly, through r_0..r_{H-2}, which read later base
    tokens; so the cached keys/values of those earlier reactive tokens are kept.)
    """
    batch, noise, rnoise = inputs
    policy.config.refresh = "incremental"
    policy.reset()
    runtime = policy.runtime
    runtime.policy.draw_noise = lambda bsz, device, n, r: (noise, rnoise)
    try:
        for i in range(H - 1):
            runtime.step(dict(batch, **{"observation.wrench": batch["observation.wrench"][:, i]}))
        state = runtime.state
        state.base_k.fill_(float("nan"))
        state.base_v.fill_(float("nan"))
        last = runtime.step(dict(batch, **{"observation.wrench": batch["observation.wrench"][:, H - 1]}))
    finally:
        del runtime.policy.draw_noise
        policy.reset()
    expected = policy.predict_action_chunk(batch, noise=noise, reactive_noise=rnoise)[:, -1]
    assert torch.isfinite(last).all()
    assert (last - expected).abs().max().item() <= 1e-5


def test_last_reactive_action_ignores_base_noise_in_one_layer_one_step():
    """With one layer and one denoising step there is no indirect path: r_{H-1} is base-noise free."""
    one = {"width": 64, "depth": 1, "mlp_dim": 128, "num_heads": 8, "num_kv_heads": 1, "head_dim": 16}
    tower = {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2}
    spec = {**one, **{f"vision_{k}": v for k, v in tower.items()}, "vision_patch_size": 8, "vocab_size": 1024}
    policy = force_reading_policy(
        action_expert_variant="dummy_depth1",
        paligemma_variant="dummy_depth1",
        custom_variants={"dummy_depth1": spec},
        num_inference_steps=1,
    )
    g = torch.Generator().manual_seed(5)
    batch = random_batch(policy.config, batch_size=2, generator=g)
    noise, rnoise = torch.randn(2, H, D, generator=g), torch.randn(2, H, D, generator=g)
    react, base = _both(policy, batch, noise, rnoise)
    react2, base2 = _both(policy, batch, torch.randn(2, H, D, generator=g), rnoise)
    assert torch.equal(react[:, -1], react2[:, -1])
    assert (react[:, 0] - react2[:, 0]).abs().max().item() > 1e-3
    assert (base - base2).abs().max().item() > 1e-3


def test_single_frame_mode_reads_only_the_first_frame():
    policy = force_reading_policy(force_mode="single_frame")
    g = torch.Generator().manual_seed(4)
    batch = random_batch(policy.config, batch_size=2, generator=g)
    noise, rnoise = torch.randn(2, H, D, generator=g), torch.randn(2, H, D, generator=g)
    react, _ = _both(policy, batch, noise, rnoise)
    later = dict(batch, **{"observation.wrench": batch["observation.wrench"].clone()})
    later["observation.wrench"][:, 1:] += 20.0
    assert torch.allclose(react, _both(policy, later, noise, rnoise)[0], atol=ATOL)
    first = dict(batch, **{"observation.wrench": batch["observation.wrench"].clone()})
    first["observation.wrench"][:, 0] += 20.0
    # No latency mask and no memory: the first frame reaches every action of the open-loop chunk.
    assert _changed_steps(react, _both(policy, first, noise, rnoise)[0]) == list(range(H))


def _depth1(**overrides) -> LIFTPolicy:
    one = {"width": 64, "depth": 1, "mlp_dim": 128, "num_heads": 8, "num_kv_heads": 1, "head_dim": 16}
    tower = {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2}
    spec = {**one, **{f"vision_{k}": v for k, v in tower.items()}, "vision_patch_size": 8, "vocab_size": 1024}
    return force_reading_policy(
        action_expert_variant="dummy_depth1",
        paligemma_variant="dummy_depth1",
        custom_variants={"dummy_depth1": spec},
        num_inference_steps=1,
        **overrides,
    )


@pytest.mark.parametrize("mode", ["reactive", "newest_frame"])
def test_one_layer_one_step_frame_j_reaches_r_j_plus_l_and_only_reactive_keeps_it(mode):
    """One layer, one denoising step: r_i sees force only through its own cross attention (the other
    reactive tokens' keys/values come from their noise), so what r_i reads is visible directly.
    Reactive: r_i reads frames <= i - L (the GRU carries frame j on). newest_frame: only frame i - L."""
    policy = _depth1(force_mode=mode)
    g = torch.Generator().manual_seed(6)
    batch = random_batch(policy.config, batch_size=2, generator=g)
    noise, rnoise = torch.randn(2, H, D, generator=g), torch.randn(2, H, D, generator=g)
    react, _ = _both(policy, batch, noise, rnoise)
    j = 2
    poked = dict(batch, **{"observation.wrench": batch["observation.wrench"].clone()})
    poked["observation.wrench"][:, j] += 20.0
    changed = _changed_steps(react, _both(policy, poked, noise, rnoise)[0])
    assert changed == ([j + L] if mode == "newest_frame" else list(range(j + L, H)))


def test_newest_frame_memory_encodes_each_frame_alone_and_admits_only_frame_i_minus_l():
    policy = force_reading_policy(force_mode="newest_frame")
    model = policy.model
    g = torch.Generator().manual_seed(8)
    force = torch.randn(2, H, 6, generator=g)
    valid = torch.tensor([True, False])
    with torch.no_grad():
        mem = model.force_memory(force, valid)
        alone = torch.stack([model.encode_force(force[:, j : j + 1], valid)[0][:, 0] for j in range(H)], 1)
    assert torch.allclose(mem.memory, alone, atol=1e-6)
    expected = torch.zeros(H, H, dtype=torch.bool)
    for i in range(L, H):
        expected[i, i - L] = True
    assert torch.equal(mem.allowed[0], expected)
    assert not mem.allowed[1].any()  # has_force = 0 reads nothing
