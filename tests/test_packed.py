"""oneDNN-packed bf16 Linear layers for the incremental refresh (policy/packed.py)."""

import pytest
import torch
from lift_test_utils import force_reading_policy
from torch import nn

from lerobot_lift.policy import packed
from lerobot_lift.policy.tiny import random_batch

H = 10
needs_onednn = pytest.mark.skipif(not packed.available(), reason="no oneDNN bf16 on this CPU/torch build")


def test_the_private_ops_keep_the_schemas_relied_on():
    # A torch release that renames or changes them fails here, not inside a refresh.
    if not torch.backends.mkldnn.is_available():
        pytest.skip("torch built without oneDNN")
    assert str(torch.ops.mkldnn._reorder_linear_weight.default._schema) == packed.REORDER_SCHEMA
    assert str(torch.ops.mkldnn._linear_pointwise.default._schema) == packed.LINEAR_SCHEMA


@needs_onednn
@pytest.mark.parametrize("bias", [False, True])
@pytest.mark.parametrize("shape", [(1, 64), (3, 1, 64), (2, 5, 64)])
def test_packed_linear_gives_f_linear_s_output(bias, shape):
    g = torch.Generator().manual_seed(0)
    linear = nn.Linear(64, 96, bias=bias).to(torch.bfloat16)
    x = torch.randn(*shape, generator=g).to(torch.bfloat16)
    p = packed.PackedLinear(linear)
    assert p.weight is linear.weight
    with torch.no_grad():
        torch.testing.assert_close(p(x), nn.functional.linear(x, linear.weight, linear.bias), atol=0, rtol=0)
        strided = torch.randn(64, 2, generator=g).to(torch.bfloat16).t()  # not contiguous
        torch.testing.assert_close(p(strided), nn.functional.linear(strided, linear.weight, linear.bias))


@needs_onednn
def test_pack_linears_shares_the_parameters_and_leaves_float32_alone():
    module = nn.Sequential(nn.Linear(8, 16), nn.GELU(), nn.Sequential(nn.Linear(16, 4), nn.LayerNorm(4)))
    same, count = packed.pack_linears(module)
    assert same is module and count == 0  # float32: exact, nothing packed
    module = module.to(torch.bfloat16)
    clone, count = packed.pack_linears(module)
    assert count == 2 and clone is not module
    assert isinstance(clone[0], packed.PackedLinear) and isinstance(clone[2][0], packed.PackedLinear)
    assert type(module[0]) is nn.Linear  # the original is untouched
    original = dict(module.named_parameters())
    for name, param in clone.named_parameters():
        assert param is original[name], name  # no copy of the trained weights
    x = torch.randn(3, 8).to(torch.bfloat16)
    with torch.no_grad():
        torch.testing.assert_close(clone(x), module(x), atol=0, rtol=0)


@needs_onednn
def test_fused_gemma_mlp_and_qkv_give_the_separate_layers_outputs():
    from transformers import GemmaConfig
    from transformers.models.gemma.modeling_gemma import GemmaAttention, GemmaMLP

    cfg = GemmaConfig(
        hidden_size=64,
        intermediate_size=96,
        num_attention_heads=4,
        num_key_value_heads=1,
        head_dim=16,
        hidden_act="gelu_pytorch_tanh",
    )
    torch.manual_seed(0)
    block = nn.ModuleDict({"mlp": GemmaMLP(cfg), "attn": GemmaAttention(cfg, layer_idx=0)}).to(torch.bfloat16)
    clone, count = packed.pack_linears(block)
    assert count == 7 and isinstance(clone["mlp"], packed.FusedGatedMLP)
    attn = clone["attn"]
    assert attn.q_proj.weight is block["attn"].q_proj.weight  # unpacked, shared, beside the fused copy
    assert isinstance(attn.o_proj, packed.PackedLinear) and attn.qkv_proj.sizes == [64, 16, 16]
    x = torch.randn(2, 3, 64).to(torch.bfloat16)
    with torch.no_grad():
        torch.testing.assert_close(clone["mlp"](x), block["mlp"](x), atol=1e-2, rtol=1e-2)
        q, k, v = attn.qkv_proj(x).split(attn.qkv_proj.sizes, dim=-1)
        for got, proj in ((q, "q_proj"), (k, "k_proj"), (v, "v_proj")):
            torch.testing.assert_close(got, getattr(block["attn"], proj)(x), atol=1e-2, rtol=1e-2)
    unfused, count = packed.pack_linears(block, fuse=False)
    assert count == 7 and isinstance(unfused["mlp"].gate_proj, packed.PackedLinear)
    assert not hasattr(unfused["attn"], "qkv_proj")


def _rollout(policy, batch, steps):
    policy.reset()
    return torch.stack(
        [
            policy.select_action(dict(batch, **{"observation.wrench": batch["observation.wrench"][:, i % H]}))
            for i in range(steps)
        ],
        1,
    )


def _bf16_policy(monkeypatch):
    policy = force_reading_policy(dtype=torch.bfloat16)
    g = torch.Generator().manual_seed(1)
    batch = random_batch(policy.config, batch_size=2, generator=g)
    noise, rnoise = torch.randn(2, H, 8, generator=g), torch.randn(2, H, 8, generator=g)  # padded to 8
    monkeypatch.setattr(policy, "draw_noise", lambda b, d, n, r: (noise[:b].clone(), rnoise[:b].clone()))
    return policy, batch


# bf16 actions: packed and F.linear compute the same products (bitwise equal on the CPUs tried); the
# bound allows oneDNN another summation order on another CPU, a few bf16 roundings of actions up to ~4.
BF16 = {"atol": 1e-2, "rtol": 0.0}


@needs_onednn
def test_a_bf16_refresh_on_packed_layers_matches_the_unpacked_one(monkeypatch):
    policy, batch = _bf16_policy(monkeypatch)
    runtime = policy.runtime
    runtime.pack_linears = False
    plain = _rollout(policy, batch, H + 2)
    assert runtime._reactive_layers() is policy.model.reactive_layers()
    runtime.pack_linears = True
    fast = _rollout(policy, batch, H + 2)
    layers = runtime._reactive_layers()
    assert all(isinstance(layer.mlp, packed.FusedGatedMLP) for layer in layers)
    assert all(isinstance(layer.self_attn.qkv_proj, packed.PackedConcat) for layer in layers)
    assert all(isinstance(layer.self_attn.o_proj, packed.PackedLinear) for layer in layers)
    blocks = runtime._force_blocks()
    assert all(isinstance(b.q_proj, packed.PackedLinear) for b in blocks.values())
    torch.testing.assert_close(fast, plain, **BF16)


@needs_onednn
def test_packed_copies_follow_an_in_place_weight_change_at_the_next_chunk(monkeypatch):
    policy, batch = _bf16_policy(monkeypatch)
    runtime = policy.runtime
    weight = policy.model.reactive_layers()[0].mlp.down_proj.weight
    original = weight.detach().clone()

    def episode(pack: bool, change: bool):
        runtime.pack_linears = pack
        with torch.no_grad():
            weight.copy_(original)
            policy.reset()
            actions = []
            for i in range(2 * H):
                if i == H and change:  # between chunks, within the episode (no reset)
                    weight.add_(
                        torch.randn(weight.shape, generator=torch.Generator().manual_seed(2)).to(weight)
                    )
                step = dict(batch, **{"observation.wrench": batch["observation.wrench"][:, i % H]})
                actions.append(policy.select_action(step))
        return torch.stack(actions, 1)

    fast = episode(True, change=True)
    plain = episode(False, change=True)
    torch.testing.assert_close(fast, plain, **BF16)
    unchanged = episode(True, change=False)
    # Stale copies would have given the unchanged episode's second chunk: far from what was given.
    assert (fast[:, H:] - unchanged[:, H:]).abs().max() > 20 * BF16["atol"]
    torch.testing.assert_close(fast[:, :H], unchanged[:, :H], atol=0, rtol=0)


def test_without_onednn_the_runtime_runs_the_layers_themselves(monkeypatch):
    monkeypatch.setattr(packed, "available", lambda: False)
    policy, batch = _bf16_policy(monkeypatch)
    fast = _rollout(policy, batch, H)
    assert policy.runtime._reactive_layers() is policy.model.reactive_layers()
    policy.runtime.pack_linears = False
    torch.testing.assert_close(_rollout(policy, batch, H), fast, atol=0, rtol=0)


@needs_onednn
def test_copies_survive_chunk_drops_and_partial_resets_not_a_full_reset_and_a_policy_still_deepcopies(
    monkeypatch,
):
    import copy

    policy, batch = _bf16_policy(monkeypatch)
    runtime = policy.runtime
    _rollout(policy, batch, 2)
    layers = runtime._layer_cache
    policy.drop_queued_actions()  # LeRobot calls this on a task change: not a weights change
    policy.reset(env_indices=[1])  # one env's new episode
    step = dict(batch, **{"observation.wrench": batch["observation.wrench"][:, 0]})
    policy.select_action(step)
    assert runtime._layer_cache is layers
    twin = copy.deepcopy(policy)  # packed weights are opaque tensors: the copy remakes its own
    assert twin.runtime._layer_cache is None
    with torch.no_grad():
        torch.testing.assert_close(twin.select_action(step), policy.select_action(step))
    policy.reset()
    assert runtime._layer_cache is None and runtime._force_block_cache is None


@needs_onednn
def test_packed_layers_refuse_autograd():
    layer = packed.PackedLinear(nn.Linear(8, 4).to(torch.bfloat16))
    with pytest.raises(RuntimeError, match="for inference: call them under torch"):
        layer(torch.randn(2, 8).to(torch.bfloat16))
