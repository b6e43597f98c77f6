"""Issue 3: reactive inference against the cached prefix (Algorithm 1, incremental refresh)."""

import pytest
import torch
from lift_test_utils import force_reading_policy

from lerobot_lift import LIFTPolicy
from lerobot_lift.policy.inputs import ForceInputError
from lerobot_lift.policy.tiny import random_batch, tiny_lift_config, tiny_pi05, tiny_pi05_config

H, L, D = 10, 3, 8


def _fix_noise(monkeypatch, policy, noise, rnoise):
    def draw(bsz, device, n, r):
        return noise[:bsz].clone(), rnoise[:bsz].clone()

    monkeypatch.setattr(policy, "draw_noise", draw)


def _rollout(policy, batch, wrench, steps=H):
    policy.reset()
    out = []
    for i in range(steps):
        out.append(policy.select_action(dict(batch, **{"observation.wrench": wrench[:, i]})))
    return torch.stack(out, dim=1)


@pytest.fixture(params=["reactive", "newest_frame"])
def setup(monkeypatch, request):
    """Both modes that refresh within the chunk go through the same runtime."""
    g = torch.Generator().manual_seed(7)
    policy = force_reading_policy(force_mode=request.param)
    batch = random_batch(policy.config, batch_size=2, generator=g)
    noise, rnoise = torch.randn(2, H, D, generator=g), torch.randn(2, H, D, generator=g)
    _fix_noise(monkeypatch, policy, noise, rnoise)
    return policy, batch, noise, rnoise


@pytest.mark.parametrize("execution", ["sync", "async"])
def test_incremental_naive_and_offline_paths_agree(setup, execution):
    policy, batch, noise, rnoise = setup
    wrench = batch["observation.wrench"]
    offline = policy.predict_action_chunk(batch, noise=noise, reactive_noise=rnoise)
    policy.config.execution = execution
    for refresh in ("incremental", "naive"):
        policy.config.refresh = refresh
        stepped = _rollout(policy, batch, wrench)
        assert (stepped - offline).abs().max().item() <= 1e-5, (execution, refresh)
    policy.runtime.close()


def test_refresh_never_calls_the_vision_language_model_inside_a_chunk(setup, monkeypatch):
    policy, batch, _, _ = setup
    pwe = policy.model.paligemma_with_expert
    calls = {"vision": 0, "language_model": 0, "vlm_layers": 0, "expert_layers": 0}
    lm = pwe.paligemma.model.language_model
    lm_forward = lm.forward  # pi0.5 calls language_model.forward(...) directly, so hooks would miss it

    def counted_forward(*args, **kwargs):
        calls["language_model"] += 1
        return lm_forward(*args, **kwargs)

    monkeypatch.setattr(lm, "forward", counted_forward)
    hooks = [
        pwe.paligemma.model.vision_tower.register_forward_hook(
            lambda *a: calls.__setitem__("vision", calls["vision"] + 1)
        ),
    ]
    for layer in pwe.paligemma.model.language_model.layers:
        hooks.append(
            layer.register_forward_pre_hook(
                lambda *a: calls.__setitem__("vlm_layers", calls["vlm_layers"] + 1)
            )
        )
    # The expert's layers are run by our joint attention, not their forward(); count attention projections.
    hooks.append(
        pwe.reactive_expert.model.layers[0].self_attn.q_proj.register_forward_hook(
            lambda *a: calls.__setitem__("expert_layers", calls["expert_layers"] + 1)
        )
    )
    try:
        for refresh in ("incremental", "naive"):
            policy.config.refresh = refresh
            policy.reset()
            step = dict(batch, **{"observation.wrench": batch["observation.wrench"][:, 0]})
            policy.select_action(step)  # chunk start: one prefix pass
            assert calls["vision"] == 1 and calls["language_model"] == 1
            assert calls["vlm_layers"] == len(pwe.paligemma.model.language_model.layers)
            before = dict(calls)
            for i in range(1, H):
                policy.select_action(dict(batch, **{"observation.wrench": batch["observation.wrench"][:, i]}))
            assert calls["vision"] == before["vision"] and calls["language_model"] == before["language_model"]
            assert calls["vlm_layers"] == before["vlm_layers"]
            # ...while the reactive expert did run at every step: N denoising steps per refresh.
            assert (
                calls["expert_layers"] - before["expert_layers"]
                == (H - 1) * policy.config.num_inference_steps
            )
            policy.select_action(step)  # the next chunk recomputes the prefix
            assert calls["vision"] == before["vision"] + 1
            calls.update({k: 0 for k in calls})
    finally:
        for h in hooks:
            h.remove()


def test_incremental_refresh_computes_time_modulation_once_per_chunk_and_force_keys_once_per_refresh(setup):
    """The adaRMS denses depend only on the denoising time, the force keys only on the memory so far."""
    policy, batch, _, _ = setup
    reactive = policy.model.paligemma_with_expert.reactive_expert.model
    block = policy.model.force_cross_attn["0"]
    calls = {"input_norm": 0, "post_norm": 0, "final_norm": 0, "force_k": 0, "force_q": 0}
    modules = {
        "input_norm": reactive.layers[0].input_layernorm.dense,
        "post_norm": reactive.layers[0].post_attention_layernorm.dense,
        "final_norm": reactive.norm.dense,
        "force_k": block.k_proj,
        "force_q": block.q_proj,
    }
    hooks = [
        m.register_forward_hook(lambda *a, name=name: calls.__setitem__(name, calls[name] + 1))
        for name, m in modules.items()
    ]
    frames = []  # frames whose keys are projected, per refresh
    hooks.append(block.k_proj.register_forward_hook(lambda m, args, out: frames.append(args[0].shape[1])))
    n = policy.config.num_inference_steps
    try:
        policy.config.refresh = "incremental"
        for _chunk in range(2):
            calls.update({k: 0 for k in calls})
            frames.clear()
            _rollout(policy, batch, batch["observation.wrench"])
            assert calls["input_norm"] == calls["post_norm"] == calls["final_norm"] == n
            # r_0..r_{L-1} read no force, so they skip the cross attention (its update is exactly zero).
            assert calls["force_k"] == H - L
            assert calls["force_q"] == (H - L) * n
            # r_i projects the frames known so far (0..i); newest_frame only the one it reads, i - L.
            newest = policy.config.force_mode == "newest_frame"
            assert frames == [1 if newest else i + 1 for i in range(L, H)]
    finally:
        for h in hooks:
            h.remove()


@pytest.mark.parametrize("j", [0, 3, 6])
def test_force_spike_changes_executed_actions_from_j_plus_latency_on(setup, j):
    policy, batch, _, _ = setup
    wrench = batch["observation.wrench"]
    calm = _rollout(policy, batch, wrench)
    spiked_wrench = wrench.clone()
    spiked_wrench[:, j] += 25.0
    spiked = _rollout(policy, batch, spiked_wrench)
    changed = [i for i in range(H) if (calm[:, i] - spiked[:, i]).abs().max() > 1e-6]
    assert changed == list(range(j + L, H))


def test_batched_envs_with_different_phases_keep_separate_state(setup):
    policy, batch, noise, rnoise = setup
    wrench = torch.randn(2, 2 * H, 6, generator=torch.Generator().manual_seed(2))

    def single(env, frames, noise_row):
        policy.draw_noise = lambda bsz, dev, n, r: (
            noise[noise_row : noise_row + 1].clone(),
            rnoise[noise_row : noise_row + 1].clone(),
        )
        sub = {k: v[env : env + 1] if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        policy.reset()
        return torch.stack(
            [
                policy.select_action(dict(sub, **{"observation.wrench": wrench[env : env + 1, t]}))
                for t in frames
            ],
            1,
        )

    env0_alone = single(0, range(14), 0)
    env1_fresh = single(1, range(4, 14), 1)  # env 1's second episode, starting at frame 4

    # Batched: env 1 resets after 4 steps, mid-chunk; env 0 runs on into its second chunk.
    policy.draw_noise = lambda bsz, dev, n, r: (
        (noise[:bsz].clone(), rnoise[:bsz].clone())
        if bsz == 2
        else (
            noise[1:2].clone(),
            rnoise[1:2].clone(),
        )
    )
    policy.reset()
    together = []
    for t in range(14):
        if t == 4:
            policy.reset(env_indices=[1])
        together.append(policy.select_action(dict(batch, **{"observation.wrench": wrench[:, t]})))
    together = torch.stack(together, 1)
    assert (together[0:1, :10] - env0_alone[:, :10]).abs().max() <= 1e-5
    assert (together[1:2, 4:14] - env1_fresh).abs().max() <= 1e-5
    assert policy.runtime.chunks_started >= 2


def test_missing_wrench_in_the_observation_is_a_clear_error(setup):
    policy, batch, _, _ = setup
    obs = {k: v for k, v in batch.items() if k != "observation.wrench"}
    policy.reset()
    with pytest.raises(ForceInputError, match=r"needs 'observation\.wrench'"):
        policy.select_action(obs)
    assert policy.runtime.state is None  # nothing half-started


def test_force_mode_none_is_exactly_pi05_select_action(monkeypatch):
    torch.manual_seed(0)
    pi05 = tiny_pi05(tiny_pi05_config())
    lift = LIFTPolicy.from_pi05(pi05, force_mode="none")
    batch = random_batch(lift.config, batch_size=2, with_force=False)
    noise = torch.randn(2, H, D)
    for model in (pi05.model, lift.model):
        monkeypatch.setattr(model, "sample_noise", lambda shape, device: noise.clone())
    pi05.reset()
    lift.reset()
    for _ in range(H + 2):
        assert torch.equal(pi05.select_action(batch), lift.select_action(batch))


def test_single_frame_mode_is_open_loop_per_chunk(monkeypatch):
    policy = force_reading_policy(force_mode="single_frame")
    g = torch.Generator().manual_seed(3)
    batch = random_batch(policy.config, batch_size=1, generator=g)
    noise = torch.randn(1, H, D, generator=g)
    monkeypatch.setattr(policy.model, "sample_noise", lambda shape, device: noise.clone())
    first = batch["observation.wrench"][:, 0]
    policy.reset()
    got = [policy.select_action(dict(batch, **{"observation.wrench": first}))]
    for _ in range(1, H):  # later frames are not read within the chunk
        got.append(policy.select_action(dict(batch, **{"observation.wrench": 100 * torch.ones(1, 6)})))
    expected = policy.predict_action_chunk(
        dict(batch, **{"observation.wrench": first}), noise=noise, reactive_noise=noise
    )
    assert (torch.stack(got, 1) - expected).abs().max() <= 1e-5


def test_batched_refresh_of_envs_at_different_phases_is_one_pass_equal_to_single_refreshes():
    """Four envs, each reset at its own step, so that their chunk phases all differ (0, 2, 5, 7 at the
    last steps): one incremental pass per control step serves them all, and each env's actions equal
    its own rollout at batch 1."""
    policy = force_reading_policy()
    g = torch.Generator().manual_seed(11)
    n_env, steps, resets = 4, H, {1: 2, 2: 5, 3: 7}
    batch = random_batch(policy.config, batch_size=n_env, generator=g)
    wrench = torch.randn(n_env, steps, 6, generator=g)
    first = [torch.randn(n_env, H, D, generator=g) for _ in range(2)]
    second = [torch.randn(n_env, H, D, generator=g) for _ in range(2)]
    starting: list[list[int]] = []

    def draw(bsz, device, n, r):  # the noise rows of the envs whose chunk starts now
        envs = starting[-1]
        table = first if bsz == n_env else second
        return table[0][envs].clone(), table[1][envs].clone()

    policy.draw_noise = draw
    runtime = policy.runtime
    start_chunk = runtime._start_chunk

    def recording_start(b, idx, bsz):
        starting.append(list(range(bsz)) if idx is None else idx.tolist())
        start_chunk(b, idx, bsz)

    runtime._start_chunk = recording_start
    q_calls = []
    q_proj = policy.model.paligemma_with_expert.reactive_expert.model.layers[0].self_attn.q_proj
    hook = q_proj.register_forward_hook(lambda *a: q_calls.append(1))
    policy.reset()
    together = []
    try:
        for t in range(steps):
            if t in resets.values():
                policy.reset(env_indices=[e for e, s in resets.items() if s == t])
            q_calls.clear()
            together.append(policy.select_action(dict(batch, **{"observation.wrench": wrench[:, t]})))
            assert len(q_calls) == policy.config.num_inference_steps, t  # one pass, whatever the phases
    finally:
        hook.remove()
    together = torch.stack(together, 1)
    assert runtime.state.index.tolist() == [10, 8, 5, 3]

    for env in range(n_env):
        begin = resets.get(env, 0)
        noise = first if begin == 0 else second
        policy.draw_noise = lambda bsz, dev, n, r, env=env, noise=noise: (
            noise[0][env : env + 1].clone(),
            noise[1][env : env + 1].clone(),
        )
        runtime._start_chunk = start_chunk
        sub = {k: v[env : env + 1] if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        policy.reset()
        alone = torch.stack(
            [
                policy.select_action(dict(sub, **{"observation.wrench": wrench[env : env + 1, t]}))
                for t in range(begin, steps)
            ],
            1,
        )
        assert (together[env : env + 1, begin:] - alone).abs().max().item() <= 1e-5, env


def test_force_blocks_for_a_bf16_expert_are_bf16_copies_and_float32_ones_are_the_blocks():
    policy = force_reading_policy()
    model = policy.model
    assert model.force_blocks_in(torch.float32) is model.force_cross_attn  # float32: exact, no copy
    blocks = model.force_blocks_in(torch.bfloat16)
    for key, block in blocks.items():
        original = model.force_cross_attn[key]
        assert block is not original and original.q_proj.weight.dtype == torch.float32
        assert all(
            p.weight.dtype == torch.bfloat16 for p in (block.q_proj, block.k_proj, block.v_proj, block.o_proj)
        )
        assert block.norm.weight.dtype == torch.float32  # norms stay float32, as pi0.5 keeps them
        assert torch.equal(block.o_proj.weight, original.o_proj.weight.to(torch.bfloat16))


def test_bf16_force_block_copies_are_made_once_per_episode_and_remade_when_the_weights_change(monkeypatch):
    torch.manual_seed(0)
    policy = LIFTPolicy(tiny_lift_config(dtype=torch.bfloat16)).eval()
    model = policy.model
    assert model.expert_dtype() == torch.bfloat16
    batch = random_batch(policy.config, batch_size=2, generator=torch.Generator().manual_seed(1))
    made = []
    cast = model.force_blocks_in
    monkeypatch.setattr(model, "force_blocks_in", lambda dtype: made.append(dtype) or cast(dtype))

    def run(steps):
        for i in range(steps):
            policy.select_action(dict(batch, **{"observation.wrench": batch["observation.wrench"][:, i % H]}))

    run(2 * H + 1)
    assert policy.runtime.chunks_started == 3 and made == [torch.bfloat16]  # one cast for three chunks
    policy.reset()  # a new episode (or a checkpoint swap): cast again, whatever changed
    run(H + 1)
    assert policy.runtime.chunks_started == 5 and made == [torch.bfloat16] * 2

    # Weights written in place within an episode (load_state_dict): the next chunk start sees it.
    state = {k: v.clone() for k, v in model.force_cross_attn.state_dict().items()}
    key = next(k for k in state if k.endswith("o_proj.weight"))
    state[key] = torch.randn_like(state[key])
    model.force_cross_attn.load_state_dict(state)
    run(H)
    assert policy.runtime.chunks_started == 6 and made == [torch.bfloat16] * 3
    layer = key.split(".")[0]
    copy = policy.runtime._force_blocks()[layer]
    assert torch.equal(copy.o_proj.weight, state[key].to(torch.bfloat16))


class _Deferred:
    """An executor whose tasks run when their result is asked for (eager=False) or at once (eager=True):
    the two extremes of when a worker thread might run, without threads."""

    def __init__(self, eager: bool):
        self.eager = eager

    def submit(self, fn, *args):
        from concurrent.futures import Future

        future = Future()
        run = lambda: future.set_result(fn(*args))  # noqa: E731
        if self.eager:
            run()
        else:
            future.result = lambda timeout=None: (run(), Future.result(future))[1]
        return future

    def shutdown(self, wait=True):
        pass


def test_async_refresh_reads_the_force_known_when_it_was_launched_not_when_it_runs(monkeypatch):
    """has_force switches off mid-chunk: a refresh launched before the switch still reads the force."""
    g = torch.Generator().manual_seed(3)
    policy = force_reading_policy(force_mode="reactive", execution="async")
    batch = random_batch(policy.config, batch_size=2, generator=g)
    noise, rnoise = torch.randn(2, H, D, generator=g), torch.randn(2, H, D, generator=g)
    _fix_noise(monkeypatch, policy, noise, rnoise)
    wrench = batch["observation.wrench"]
    has_force = [torch.tensor([1.0, 1.0]) if i < 6 else torch.tensor([1.0, 0.0]) for i in range(H)]
    runs = {}
    for eager in (True, False):
        policy.reset()
        policy.runtime._executor = _Deferred(eager)
        steps = [
            policy.select_action(
                dict(batch, **{"observation.wrench": wrench[:, i], "has_force": has_force[i]})
            )
            for i in range(H)
        ]
        runs[eager] = torch.stack(steps, 1)
    assert (runs[True] - runs[False]).abs().max().item() == 0.0
    # The switch does reach the actions launched after it: env 1 differs from a run with force throughout.
    policy.reset()
    policy.runtime._executor = _Deferred(True)
    always = torch.stack(
        [
            policy.select_action(
                dict(batch, **{"observation.wrench": wrench[:, i], "has_force": has_force[0]})
            )
            for i in range(H)
        ],
        1,
    )
    assert torch.equal(always[:, : 6 + L], runs[True][:, : 6 + L])
    assert (always[1, 6 + L :] - runs[True][1, 6 + L :]).abs().max().item() > 1e-4
