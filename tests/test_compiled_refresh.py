"""Issue 16: the compiled refresh (``refresh="compiled"``) against the eager incremental one and the chunk.

torch.compile traces and builds the layer step on first use (tens of seconds on a small CPU), so these
are marked slow. Float32, tiny size: the paths agree to 1e-5.
"""

import pytest
import torch
import torch._dynamo.utils as dynamo_utils
from lift_test_utils import force_reading_policy

from lerobot_lift import LIFTPolicy
from lerobot_lift.policy import packed
from lerobot_lift.policy.compiled import _BANKS
from lerobot_lift.policy.configuration_lift import LIFTConfig
from lerobot_lift.policy.tiny import random_batch

pytestmark = pytest.mark.slow

H, L, D = 10, 3, 8


def _rollout(
    policy: LIFTPolicy, batch: dict, wrench: torch.Tensor, refresh: str, resets=None
) -> torch.Tensor:
    """Actions of ``wrench.shape[1]`` control steps; ``resets``: {step: env} restarts env mid-chunk."""
    policy.config.refresh = refresh
    policy.reset()
    out = []
    for t in range(wrench.shape[1]):
        if resets and t in resets:
            policy.reset(env_indices=[resets[t]])
        out.append(policy.select_action(dict(batch, **{"observation.wrench": wrench[:, t]})))
    return torch.stack(out, dim=1)


def _fixed_noise(policy: LIFTPolicy, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    draws = [(torch.randn(2, H, D, generator=g), torch.randn(2, H, D, generator=g)) for _ in range(4)]
    calls = iter(range(10**6))

    def draw(bsz, device, n, r):  # the k-th chunk start of a rollout gets draw k, whatever the path
        noise, rnoise = draws[next(calls) % len(draws)]
        return noise[:bsz].clone(), rnoise[:bsz].clone()

    policy.draw_noise = draw


def _graphs() -> int:
    return dynamo_utils.counters["stats"]["unique_graphs"]


@pytest.mark.parametrize("force_mode", ["reactive", "newest_frame"])
def test_compiled_refresh_equals_the_eager_incremental_one_and_the_offline_chunk(force_mode):
    policy = force_reading_policy(force_mode=force_mode)
    g = torch.Generator().manual_seed(7)
    batch = random_batch(policy.config, batch_size=2, generator=g)
    noise, rnoise = torch.randn(2, H, D, generator=g), torch.randn(2, H, D, generator=g)
    policy.draw_noise = lambda bsz, device, n, r: (noise[:bsz].clone(), rnoise[:bsz].clone())
    wrench = batch["observation.wrench"]
    offline = policy.predict_action_chunk(batch, noise=noise, reactive_noise=rnoise)
    graphs = _graphs()
    compiled = _rollout(policy, batch, wrench, "compiled")
    # One graph for every layer, denoising step and refresh, with or without an admissible frame.
    assert _graphs() - graphs <= 1
    assert (compiled - offline).abs().max().item() <= 1e-5
    assert (compiled - _rollout(policy, batch, wrench, "incremental")).abs().max().item() <= 1e-5


def test_compiled_refresh_follows_new_weights_and_envs_at_other_phases_without_recompiling():
    """Two chunks, env 1 restarted mid-chunk (phases differ), then new weights loaded in place, then
    another policy: each time the compiled actions are the eager ones, and the graphs traced on the
    first rollout serve all."""
    policy = force_reading_policy()
    g = torch.Generator().manual_seed(5)
    batch = random_batch(policy.config, batch_size=2, generator=g)
    wrench = torch.randn(2, 2 * H, 6, generator=g)
    resets = {4: 1}

    def both() -> tuple[torch.Tensor, torch.Tensor]:
        _fixed_noise(policy, 1)
        eager = _rollout(policy, batch, wrench, "incremental", resets)
        _fixed_noise(policy, 1)
        return eager, _rollout(policy, batch, wrench, "compiled", resets)

    eager, compiled = both()
    assert (compiled - eager).abs().max().item() <= 1e-5
    graphs = _graphs()
    state = {k: v.clone() for k, v in policy.state_dict().items()}
    with torch.no_grad():  # a checkpoint swap: new values in the same parameters
        for name, value in state.items():
            if "reactive_expert" in name or "force_cross_attn" in name:
                value.add_(0.05 * torch.randn_like(value))
    policy.load_state_dict(state)
    eager2, compiled2 = both()
    assert (compiled2 - eager2).abs().max().item() <= 1e-5
    assert (eager2 - eager).abs().max().item() > 1e-3  # the swap did change the actions
    assert _graphs() == graphs, "the compiled layer step was traced again for new weights"
    policy = force_reading_policy()  # another runtime, same sizes
    eager3, compiled3 = both()
    assert (compiled3 - eager3).abs().max().item() <= 1e-5
    assert _graphs() == graphs, "the compiled layer step was traced again for another runtime"


def test_compiled_refresh_through_packed_gemvs_equals_the_eager_refresh(monkeypatch):
    """The packed path (oneDNN GEMVs called by bank, kind and layer) in float32: where bf16 oneDNN
    is missing, float32 packing stands in for it, so the custom op and its bank are exercised."""
    monkeypatch.setattr(packed, "available", lambda: True)
    monkeypatch.setattr(
        packed,
        "eligible",
        lambda m: type(m) is torch.nn.Linear and m.weight.device.type == "cpu",
    )
    policy = force_reading_policy()
    runtime = policy.runtime
    g = torch.Generator().manual_seed(9)
    batch = random_batch(policy.config, batch_size=2, generator=g)
    wrench = torch.randn(2, H, 6, generator=g)
    _fixed_noise(policy, 2)
    eager = _rollout(policy, batch, wrench, "incremental")
    _fixed_noise(policy, 2)
    compiled = _rollout(policy, batch, wrench, "compiled")
    assert isinstance(runtime._reactive_layers()[0].mlp, packed.FusedGatedMLP)
    assert runtime._compiled._spec.packed_out is not None and runtime._compiled._bank in _BANKS
    assert (compiled - eager).abs().max().item() <= 1e-5
    runtime.drop_weight_copies()  # releases the bank's references to the packed copies
    assert runtime._compiled._bank not in _BANKS


def test_compiled_is_a_refresh_mode_and_other_modes_are_refused():
    assert LIFTConfig(refresh="compiled").refresh == "compiled"
    with pytest.raises(ValueError, match="Invalid refresh: 'fused'"):
        LIFTConfig(refresh="fused")


def test_compiled_refresh_serves_other_batch_sizes_with_few_graphs():
    """A new batch size makes the batch dimension symbolic instead of adding a graph per size (dynamo's
    recompile limit is 8 per function: a graph per size would fail from the ninth)."""
    policy = force_reading_policy()
    g = torch.Generator().manual_seed(13)
    graphs = {}
    for bsz in (1, 3, 5, 7):
        batch = random_batch(policy.config, batch_size=bsz, generator=g)
        wrench = torch.randn(bsz, H, 6, generator=g)
        noise, rnoise = torch.randn(bsz, H, D, generator=g), torch.randn(bsz, H, D, generator=g)
        policy.draw_noise = lambda b, device, n, r, x=noise, y=rnoise: (x.clone(), y.clone())
        eager = _rollout(policy, batch, wrench, "incremental")
        compiled = _rollout(policy, batch, wrench, "compiled")
        assert (compiled - eager).abs().max().item() <= 1e-5, bsz
        graphs[bsz] = _graphs()
    assert graphs[7] == graphs[5] == graphs[3], graphs  # sizes after the second add no graph


def test_compiled_async_refresh_drains_the_worker_before_its_copies_are_released(monkeypatch):
    """execution='async' runs refreshes in a worker thread: a reset mid-chunk must wait for it before
    the compiled step's inference copies are let go, and the actions stay the eager ones."""
    from lerobot_lift.policy.compiled import CompiledLayers

    policy = force_reading_policy(execution="async")
    runtime = policy.runtime
    release = CompiledLayers.release

    def checked_release(self):
        assert not runtime._pending, "copies released while a refresh was pending"
        release(self)

    monkeypatch.setattr(CompiledLayers, "release", checked_release)
    g = torch.Generator().manual_seed(17)
    batch = random_batch(policy.config, batch_size=2, generator=g)
    wrench = torch.randn(2, 2 * H, 6, generator=g)
    outs = {}
    for refresh in ("incremental", "compiled"):
        _fixed_noise(policy, 3)
        policy.config.refresh = refresh
        policy.reset()
        steps = []
        for t in range(2 * H):
            if t == 6:
                policy.reset()  # a new episode while refreshes r_7.. are pending in the worker
            steps.append(policy.select_action(dict(batch, **{"observation.wrench": wrench[:, t]})))
        outs[refresh] = torch.stack(steps, 1)
    runtime.close()
    assert (outs["compiled"] - outs["incremental"]).abs().max().item() <= 1e-5


def test_compiled_refresh_keeps_its_inputs_across_refreshes_whatever_cast_force_blocks_says(monkeypatch):
    """The compiled step runs the force blocks in the expert's dtype: with ``cast_force_blocks = False``
    it still takes its copies once per weights, not at every refresh."""
    from lerobot_lift.policy.compiled import CompiledLayers

    policy = force_reading_policy()
    policy.runtime.cast_force_blocks = False
    updates = []
    update = CompiledLayers.update
    monkeypatch.setattr(CompiledLayers, "update", lambda self, *a: (updates.append(1), update(self, *a)))
    g = torch.Generator().manual_seed(19)
    batch = random_batch(policy.config, batch_size=2, generator=g)
    wrench = torch.randn(2, 2 * H, 6, generator=g)
    _fixed_noise(policy, 4)
    eager = _rollout(policy, batch, wrench, "incremental")
    _fixed_noise(policy, 4)
    compiled = _rollout(policy, batch, wrench, "compiled")
    assert len(updates) == 1
    assert (compiled - eager).abs().max().item() <= 1e-5
