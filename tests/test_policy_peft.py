"""LeRobot's PEFT with ``lift``: LoRA on both Gemmas, LIFT's own modules trained in full, round trips.

Expected parameter sets are built from the model's structure (layer counts, module names), not from the
policy's own target pattern, so a pattern that misses or over-matches a module fails here.
"""

import json

import pytest
import torch
from lerobot.common.train_utils import save_peft_adapter
from lerobot.configs import PreTrainedConfig
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy
from lift_test_utils import make_wrench_action_dataset, run_cli

from lerobot_lift import LIFTPolicy
from lerobot_lift.compat import variants
from lerobot_lift.policy.grafting import LIFT_ONLY_PREFIXES
from lerobot_lift.policy.tiny import random_batch, tiny_lift_config, tiny_pi05, tiny_pi05_config

RANK = 4
TOL = 1e-5
ATTENTION_AND_MLP = ("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj", "self_attn.o_proj")
ATTENTION_AND_MLP += ("mlp.gate_proj", "mlp.up_proj", "mlp.down_proj")
PEFT_PREFIX = "base_model.model."


def lora_modules(policy: LIFTPolicy) -> set[str]:
    """Every attention / MLP projection of the VLM's language model and of the base expert, and the base
    expert's action and time projections."""
    cfg = policy.config
    stacks = {
        "model.paligemma_with_expert.paligemma.model.language_model": cfg.paligemma_variant,
        "model.paligemma_with_expert.gemma_expert.model": cfg.action_expert_variant,
    }
    names = {
        f"{stack}.layers.{i}.{proj}"
        for stack, variant in stacks.items()
        for i in range(variants.get_gemma_config(variant).depth)
        for proj in ATTENTION_AND_MLP
    }
    return names | {
        f"model.{n}" for n in ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out")
    }


def lift_parameters(policy: LIFTPolicy) -> dict[str, int]:
    """LIFT's own parameters (name -> numel), but the reactive expert's LM head, which nothing reads."""
    return {
        n: p.numel()
        for n, p in policy.named_parameters()
        if n.startswith(LIFT_ONLY_PREFIXES) and ".reactive_expert.lm_head." not in n
    }


def original_name(peft_name: str) -> str:
    return peft_name.removeprefix(PEFT_PREFIX).replace(".modules_to_save.default", "")


def wrapped(policy: LIFTPolicy, path: str = "base") -> torch.nn.Module:
    policy.config.pretrained_path = path  # PEFT refuses to start from scratch
    return policy.wrap_with_peft(peft_cli_overrides={"r": RANK})


@pytest.fixture(scope="module")
def pair():
    torch.manual_seed(0)
    pi05 = tiny_pi05(tiny_pi05_config())
    return pi05, wrapped(LIFTPolicy.from_pi05(pi05))


def test_default_peft_trains_lora_on_both_gemmas_and_lift_modules_in_full():
    torch.manual_seed(0)
    plain = LIFTPolicy(tiny_lift_config())
    linears = {n: m for n, m in plain.named_modules() if isinstance(m, torch.nn.Linear)}
    lora = lora_modules(plain)
    full = lift_parameters(plain)
    assert lora <= set(linears) and full
    expected_count = sum(RANK * (linears[n].in_features + linears[n].out_features) for n in lora)
    expected_count += sum(full.values())

    model = wrapped(plain)
    trainable = {n: p.numel() for n, p in model.named_parameters() if p.requires_grad}
    lora_params = {n for n in trainable if ".lora_" in n}
    adapted = {n.removeprefix(PEFT_PREFIX).split(".lora_")[0] for n in lora_params}
    assert adapted == lora
    assert len(lora_params) == 2 * len(lora)  # A and B, no biases
    fully_trained = {original_name(n) for n in trainable if n not in lora_params}
    assert fully_trained == set(full)
    assert all(".modules_to_save.default." in n for n in trainable if n not in lora_params)
    assert sum(trainable.values()) == expected_count
    # The SigLIP tower, pi0.5's own weights and the frozen originals of the fully trained copies.
    frozen = [n for n, p in model.named_parameters() if not p.requires_grad]
    assert any(".vision_tower." in n for n in frozen)
    assert any(".original_module." in n and ".force_encoder." in n for n in frozen)
    assert not any(".reactive_expert.lm_head." in n for n in trainable)


def test_force_mode_none_has_no_lift_modules_to_save():
    plain = LIFTPolicy(tiny_lift_config(force_mode="none"))
    targets = plain._get_default_peft_targets()
    assert targets["modules_to_save"] == []
    model = wrapped(plain)
    adapted = {
        n.removeprefix(PEFT_PREFIX).split(".lora_")[0] for n, p in model.named_parameters() if p.requires_grad
    }
    assert adapted == lora_modules(plain)


def test_wrapped_lift_is_still_output_equivalent_to_pi05(pair, monkeypatch):
    """LoRA's B starts at zero and the saved copies equal their originals: wrapping changes nothing."""
    pi05, model = pair
    batch = random_batch(model.config, batch_size=2, generator=torch.Generator().manual_seed(1))
    batch["observation.wrench"] = 5.0 * torch.randn(2, model.config.chunk_size, 6)
    noise = torch.randn(2, model.config.chunk_size, model.config.max_action_dim)
    time = torch.tensor([0.3, 0.7])
    monkeypatch.setattr(pi05.model, "sample_noise", lambda shape, device: noise.clone())
    monkeypatch.setattr(pi05.model, "sample_time", lambda bsize, device: time.clone())
    expected = pi05.predict_action_chunk(batch)
    reactive = model.predict_action_chunk(batch, noise=noise, reactive_noise=noise)
    assert (reactive - expected).abs().max().item() <= TOL
    expected_loss, _ = pi05.forward(batch)
    _, info = model.forward(batch, noise=noise, time=time, reactive_noise=noise)
    assert abs(info["loss_base"] - expected_loss.item()) <= TOL
    assert abs(info["loss_reactive"] - expected_loss.item()) <= TOL


def test_peft_checkpoint_round_trips_through_lerobots_make_policy(tmp_path):
    """What lerobot-train saves for a PEFT run (adapter + config), loaded by LeRobot's make_policy, which
    builds the base with LIFTPolicy.from_pretrained (the strict loader) and then applies the adapter."""
    torch.manual_seed(0)
    LIFTPolicy(tiny_lift_config()).save_pretrained(tmp_path / "base")
    base = LIFTPolicy.from_pretrained(tmp_path / "base")
    model = wrapped(base, str(tmp_path / "base"))
    with torch.no_grad():  # a trained adapter: no longer the identity
        for p in model.parameters():
            if p.requires_grad:
                p.add_(0.05 * torch.randn_like(p))
    out = tmp_path / "adapter"
    save_peft_adapter(model, out)  # as lerobot_train's save_checkpoint
    model.config.save_pretrained(out)
    assert json.loads((out / "adapter_config.json").read_text())["base_model_name_or_path"] == str(
        tmp_path / "base"
    )
    assert not (out / "model.safetensors").exists()

    cfg = PreTrainedConfig.from_pretrained(out)
    cfg.pretrained_path = out
    assert cfg.use_peft
    meta = LeRobotDatasetMetadata.create(
        "local/peft_meta",
        fps=10,
        root=tmp_path / "meta",
        use_videos=False,
        features={"action": {"dtype": "float32", "shape": (7,), "names": None}},
    )
    loaded = make_policy(cfg, ds_meta=meta)
    saved = {n: p for n, p in model.named_parameters() if p.requires_grad}
    restored = dict(loaded.named_parameters())
    assert set(saved) <= set(restored)
    for name, value in saved.items():
        assert torch.equal(restored[name], value), name

    batch = random_batch(model.config, batch_size=2, generator=torch.Generator().manual_seed(2))
    noise = torch.randn(2, model.config.chunk_size, model.config.max_action_dim)
    expected = model.predict_action_chunk(batch, noise=noise, reactive_noise=noise)
    got = loaded.predict_action_chunk(batch, noise=noise, reactive_noise=noise)
    torch.testing.assert_close(got, expected, atol=1e-6, rtol=0)
    plain = LIFTPolicy.from_pretrained(tmp_path / "base")
    untouched = plain.predict_action_chunk(batch, noise=noise, reactive_noise=noise)
    assert (got - untouched).abs().max().item() > 1e-3  # the adapter was applied, not only the base

    with pytest.raises(FileNotFoundError, match=r"PEFT adapter.*make_policy"):
        LIFTPolicy.from_pretrained(out)


@pytest.mark.slow
def test_lerobot_train_with_peft_trains_and_saves_an_adapter(tmp_path):
    """`lerobot-train --policy.path=<lift> --peft.*`: LeRobot wraps the policy after make_policy."""
    from lerobot.policies.factory import make_pre_post_processors

    ds = make_wrench_action_dataset(tmp_path / "ds", episodes=2, length=12)
    torch.manual_seed(0)
    config = tiny_lift_config()
    base = tmp_path / "base"
    pre, post = make_pre_post_processors(config, dataset_stats=ds.meta.stats)
    for obj in (LIFTPolicy(config), pre, post):
        obj.save_pretrained(base)
    out = tmp_path / "out"
    run = run_cli(
        [
            "lerobot-train",
            f"--policy.path={base}",
            "--policy.push_to_hub=false",
            f"--peft.r={RANK}",
            "--dataset.repo_id=local/lift_tiny",
            f"--dataset.root={tmp_path / 'ds'}",
            "--dataset.video_backend=pyav",
            "--trackio.enable=false",
            "--num_workers=0",
            "--steps=2",
            "--batch_size=2",
            "--save_freq=2",
            "--log_freq=1",
            f"--output_dir={out}",
        ],
        cwd=tmp_path,
    )
    log = run.stdout + run.stderr
    plain = LIFTPolicy(config)
    expected = sum(
        RANK * (m.in_features + m.out_features) for n, m in plain.named_modules() if n in lora_modules(plain)
    )
    expected += sum(lift_parameters(plain).values())
    assert f"num_learnable_params={expected} " in log and "step:2" in log and "loss_reactive" in log

    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "adapter_model.safetensors").is_file() and not (ckpt / "model.safetensors").exists()
    cfg = PreTrainedConfig.from_pretrained(ckpt)
    cfg.pretrained_path = ckpt
    loaded = make_policy(cfg, ds_meta=ds.meta)
    params = dict(loaded.named_parameters())
    cross = [
        p for n, p in params.items() if "force_cross_attn" in n and "modules_to_save" in n and "o_proj" in n
    ]
    assert cross and any(torch.count_nonzero(p) > 0 for p in cross)  # the zero-initialised output moved
    frozen = {
        n.replace(PEFT_PREFIX, "").replace(".base_layer", ""): p
        for n, p in params.items()
        if "lora_" not in n
    }
    base_sd = LIFTPolicy.from_pretrained(base).state_dict()
    name = "model.paligemma_with_expert.paligemma.model.language_model.layers.0.self_attn.q_proj.weight"
    assert torch.equal(frozen[name], base_sd[name])  # LoRA leaves the base weight as it was
