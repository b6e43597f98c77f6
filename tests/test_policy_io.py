"""Issue 2: round trips, grafting from disk, strict loading, tokenizer, variants, delta indices."""

import json
import shutil
import sys
import types
from pathlib import Path
from types import SimpleNamespace

import draccus
import pytest
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies.factory import make_pre_post_processors
from lerobot.policies.pi05 import modeling_pi05
from safetensors.torch import load_file, save_file

from lerobot_lift import LIFTConfig, LIFTPolicy
from lerobot_lift.compat import variants
from lerobot_lift.compat.datasets import resolve_delta_timestamps
from lerobot_lift.compat.pi05 import variant_sizes
from lerobot_lift.policy.grafting import CheckpointKeyError
from lerobot_lift.policy.processor_safety import UnsafeProcessorConfigError, check_processor_configs
from lerobot_lift.policy.tiny import random_batch, tiny_lift_config, tiny_pi05, tiny_pi05_config
from lerobot_lift.policy.tokenizer import TINY_TOKENIZER_NAME, TokenizerUnavailableError, load_tokenizer

REPO = Path(__file__).resolve().parents[1]


def _chunk(policy, batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(batch["action"].shape[0], 10, 8, generator=g)
    return policy.predict_action_chunk(
        batch, noise=noise, reactive_noise=torch.randn(noise.shape, generator=g)
    )


@pytest.fixture(scope="module")
def trained_like():
    torch.manual_seed(0)
    policy = LIFTPolicy(tiny_lift_config())
    with torch.no_grad():
        for block in policy.model.force_cross_attn.values():
            block.o_proj.weight.normal_(std=0.3)
    return policy


def test_save_and_load_round_trip_is_exact(tmp_path, trained_like):
    trained_like.save_pretrained(tmp_path)
    loaded = LIFTPolicy.from_pretrained(tmp_path)
    assert isinstance(loaded.config, LIFTConfig) and loaded.config.force_mode == "reactive"
    for k, v in trained_like.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    batch = random_batch(trained_like.config, 2)
    assert torch.equal(_chunk(trained_like, batch), _chunk(loaded, batch))


def test_processors_round_trip_through_a_local_directory(tmp_path, trained_like):
    stats = {
        "observation.state": {
            k: torch.full((8,), v) for k, v in (("q01", -2.0), ("q99", 2.0), ("mean", 0.0), ("std", 1.0))
        },
        "observation.wrench": {
            k: torch.full((6,), v) for k, v in (("q01", -5.0), ("q99", 5.0), ("mean", 0.0), ("std", 2.0))
        },
        "action": {
            k: torch.full((7,), v) for k, v in (("q01", -1.0), ("q99", 1.0), ("mean", 0.0), ("std", 1.0))
        },
    }
    pre, post = make_pre_post_processors(trained_like.config, dataset_stats=stats)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    pre2, post2 = make_pre_post_processors(trained_like.config, pretrained_path=str(tmp_path))
    names = [type(s).__name__ for s in pre2.steps]
    assert "LIFTForceInputStep" in names and "LIFTTokenizerProcessorStep" in names
    raw = {
        "observation.images.wrist": torch.rand(1, 3, 32, 32),
        "observation.state": torch.randn(1, 8),
        "observation.wrench": torch.randn(1, 6),
        "task": ["insert the book into the shelf slot"],
    }
    a, b = pre(dict(raw)), pre2(dict(raw))
    for key in ("observation.language.tokens", "observation.state", "observation.wrench"):
        assert torch.equal(a[key], b[key]), key
    # quantile normalisation by hand: 2 * (x - q01) / (q99 - q01) - 1
    torch.testing.assert_close(
        a["observation.wrench"], (raw["observation.wrench"] + 5) / 10 * 2 - 1, atol=1e-3, rtol=0
    )
    act = torch.rand(1, 7)
    assert torch.equal(post(act), post2(act))


def test_has_force_and_source_survive_the_preprocessor(trained_like):
    pre, _ = make_pre_post_processors(trained_like.config, dataset_stats=None)
    out = pre(
        {
            "observation.images.wrist": torch.rand(2, 3, 32, 32),
            "observation.state": torch.zeros(2, 8),
            "observation.wrench": torch.zeros(2, 10, 6),
            "has_force": torch.tensor([[1.0], [0.0]]),
            "source": torch.tensor([0, 1]),
            "task": ["a", "b"],
        }
    )
    assert out["has_force"].tolist() == [[1.0], [0.0]] and out["source"].tolist() == [0, 1]


def test_strict_loading_names_missing_unexpected_and_mismatched_keys(tmp_path, trained_like):
    trained_like.save_pretrained(tmp_path)
    weights = load_file(tmp_path / "model.safetensors")
    gone = "model.force_encoder.gru.weight_hh_l0"
    weights.pop(gone)
    weights["model.not_a_module.weight"] = torch.zeros(1)
    weights["model.action_out_proj.bias"] = torch.zeros(3)
    save_file(weights, tmp_path / "model.safetensors")
    with pytest.raises(CheckpointKeyError) as err:
        LIFTPolicy.from_pretrained(tmp_path)
    msg = str(err.value)
    assert gone in msg and "model.not_a_module.weight" in msg
    assert "model.action_out_proj.bias: checkpoint (3,) vs model (8,)" in msg


def test_graft_from_a_pi05_checkpoint_directory(tmp_path):
    torch.manual_seed(0)
    pi05 = tiny_pi05(tiny_pi05_config())
    pi05.save_pretrained(tmp_path)
    batch = random_batch(tiny_lift_config(), 2)
    from_dir = LIFTPolicy.from_pi05(tmp_path, paligemma_variant="dummy", action_expert_variant="dummy")
    via_train = LIFTPolicy.from_pretrained(
        tmp_path, config=tiny_lift_config()
    )  # --policy.type=lift + pretrained_path
    from_instance = LIFTPolicy.from_pi05(pi05)
    reference = _chunk(from_instance, batch)
    assert (reference - _chunk(from_dir, batch)).abs().max() <= 1e-6
    assert (reference - _chunk(via_train, batch)).abs().max() <= 1e-6


def test_grafting_takes_the_checkpoints_sizes_onto_the_callers_config(tmp_path):
    """lerobot-train builds the processors from, and saves, the config it passed in: it must hold the sizes
    the weights were grafted at."""
    torch.manual_seed(0)
    tiny_pi05(tiny_pi05_config()).save_pretrained(tmp_path)  # 32 px
    config = tiny_lift_config(image_resolution=(48, 48))
    policy = LIFTPolicy.from_pretrained(tmp_path, config=config)
    assert policy.config is config and config.image_resolution == (32, 32)


def test_graft_with_a_missing_pi05_weight_is_an_error(tmp_path):
    torch.manual_seed(0)
    tiny_pi05(tiny_pi05_config()).save_pretrained(tmp_path)
    weights = load_file(tmp_path / "model.safetensors")
    gone = "model.paligemma_with_expert.gemma_expert.model.layers.2.mlp.up_proj.weight"
    weights.pop(gone)
    save_file(weights, tmp_path / "model.safetensors")
    with pytest.raises(CheckpointKeyError, match=gone.replace(".", r"\.")):
        LIFTPolicy.from_pretrained(tmp_path, config=tiny_lift_config())


def test_graft_reads_sizes_from_the_instance_not_its_config():
    torch.manual_seed(0)
    pi05 = tiny_pi05(tiny_pi05_config())
    pi05.config.paligemma_variant = "gemma_2b"  # a config that lies about the model it describes
    pi05.config.action_expert_variant = "gemma_300m"
    lift = LIFTPolicy.from_pi05(pi05)
    assert (lift.config.paligemma_variant, lift.config.action_expert_variant) == ("dummy", "dummy")
    assert sum(p.numel() for p in lift.parameters()) < 5_000_000


def test_tiny_tokenizer_covers_pi05_prompts_offline():
    tok = load_tokenizer(TINY_TOKENIZER_NAME)
    prompt = "Task: insert the book into the shelf slot, State: 0 17 128 255 3 1000;\nAction: "
    ids = tok(prompt)["input_ids"]
    assert tok.unk_token_id not in ids and ids[0] == tok.bos_token_id
    assert max(ids) < variants.EXTRA_VARIANTS["dummy"].vocab_size
    assert tok.convert_ids_to_tokens(ids).count("255") == 1  # state bins are whole tokens


def test_default_tokenizer_is_paligemma_and_offline_failure_says_what_to_do(monkeypatch):
    assert LIFTConfig().text_tokenizer_name == "google/paligemma-3b-pt-224"
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(TokenizerUnavailableError, match=r"--policy\.text_tokenizer_name="):
        load_tokenizer("google/paligemma-3b-pt-224")


def test_variant_generalisation_matches_lerobot_for_its_own_variants():
    for name in variants.STANDARD_VARIANTS:
        assert vars(variants.get_gemma_config(name)) == vars(variants._original_get_gemma_config(name))
    from transformers.models.auto import CONFIG_MAPPING

    cfg = CONFIG_MAPPING["paligemma"]()
    cfg.text_config.hidden_size, cfg.text_config.intermediate_size = 2048, 16384
    before = cfg.to_dict()
    variants.apply_variant_to_paligemma_config(cfg)
    assert cfg.to_dict() == before
    with variant_sizes():  # installed into LeRobot's pi0.5 where LIFT builds it, and only there
        assert modeling_pi05.get_gemma_config is variants.get_gemma_config
    assert modeling_pi05.get_gemma_config is variants._original_get_gemma_config


def test_joint_layer_matches_lerobots_two_expert_layer():
    from lerobot_lift.policy.streams import Stream, joint_layer, rotary

    torch.manual_seed(0)
    pwe = tiny_pi05(tiny_pi05_config()).model.paligemma_with_expert
    layers = (pwe.paligemma.model.language_model.layers[1], pwe.gemma_expert.model.layers[1])
    embs = [torch.randn(2, 7, 64), torch.randn(2, 5, 64)]
    conds = [None, torch.randn(2, 64)]
    mask = torch.zeros(2, 1, 12, 12)
    mask[:, :, :7, 7:] = -2.3819763e38
    pos = torch.arange(12)[None].expand(2, -1)
    expected = modeling_pi05.compute_layer_complete(
        embs, mask, pos, conds, layers=layers, rotary_emb=pwe.paligemma.model.language_model.rotary_emb
    )
    cos, sin = rotary(pwe.paligemma.model.language_model.rotary_emb, pos, torch.float32)
    got, (k, v) = joint_layer(
        [Stream(e, layer, c) for e, layer, c in zip(embs, layers, conds)], cos, sin, mask
    )
    for a, b in zip(got, expected):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
    assert k.shape == v.shape == (2, 1, 12, 16)


@pytest.mark.parametrize("kv_heads", [1, 2, 8])
@pytest.mark.parametrize("queries, keys", [(5, 13), (1, 40)])  # a block (q k^T), a refresh ((k q^T)^T)
def test_grouped_attention_matches_gemmas_eager_attention(kv_heads, queries, keys):
    from transformers.models.gemma import modeling_gemma

    from lerobot_lift.policy.streams import grouped_attention

    g = torch.Generator().manual_seed(kv_heads)
    q = torch.randn(2, 8, queries, 16, generator=g)
    k, v = torch.randn(2, 2, kv_heads, keys, 16, generator=g).unbind(0)
    mask = torch.where(torch.rand(2, 1, queries, keys, generator=g) < 0.3, -2.3819763e38, 0.0)
    mask[..., 0] = 0.0  # every query sees at least one key
    module = types.SimpleNamespace(num_key_value_groups=8 // kv_heads, training=False)
    expected, _ = modeling_gemma.eager_attention_forward(module, q, k, v, mask, 0.25)
    torch.testing.assert_close(grouped_attention(q, k, v, mask, 0.25), expected, atol=1e-6, rtol=0)


class _Meta:
    fps = 10
    features = {
        "observation.images.wrist": {},
        "observation.state": {},
        "observation.wrench": {},
        "action": {},
        "has_force": {},
    }


def test_only_the_wrench_is_stacked_over_the_chunk():
    lift = resolve_delta_timestamps(tiny_lift_config(), _Meta)
    assert lift["observation.wrench"] == pytest.approx([i / 10 for i in range(10)])
    assert lift["action"] == pytest.approx([i / 10 for i in range(10)])
    assert "observation.images.wrist" not in lift and "observation.state" not in lift
    single = resolve_delta_timestamps(tiny_lift_config(force_mode="single_frame"), _Meta)
    assert "observation.wrench" not in single
    newest = resolve_delta_timestamps(tiny_lift_config(force_mode="newest_frame"), _Meta)
    assert newest["observation.wrench"] == lift["observation.wrench"]  # it reads frame i - L for every i
    pi05 = tiny_pi05_config()
    assert resolve_delta_timestamps(pi05, _Meta) == resolve_delta_timestamps.__wrapped_original__(pi05, _Meta)


def test_the_wrench_chunk_follows_the_rename_map():
    """LeRobot 0.7 resolves delta timestamps after --rename_map; so do the per-key indices."""

    class Renamed(_Meta):
        features = {**_Meta.features, "observation.force": {}}
        features.pop("observation.wrench")

    lift = resolve_delta_timestamps(tiny_lift_config(), Renamed, {"observation.force": "observation.wrench"})
    assert lift["observation.force"] == pytest.approx([i / 10 for i in range(10)])
    assert "observation.force" not in resolve_delta_timestamps(tiny_lift_config(), Renamed)


def test_paper_and_tiny_configs_load():
    # Decoded as LeRobot decodes JSON configs ("dtype": "bfloat16" becomes torch.bfloat16).
    paper = json.loads((REPO / "configs/policy/lift_paper.json").read_text())["policy"]
    paper.pop("type")
    cfg = draccus.decode(LIFTConfig, paper)
    assert cfg.dtype is torch.bfloat16
    assert (cfg.chunk_size, cfg.latency_offset, cfg.resolved_force_hidden_dim, cfg.expert_width) == (
        10,
        3,
        512,
        1024,
    )
    tiny = json.loads((REPO / "configs/policy/lift_tiny.json").read_text())["policy"]
    assert PreTrainedConfig.get_choice_class(tiny.pop("type")) is LIFTConfig
    assert draccus.decode(LIFTConfig, tiny).expert_width == 64


def test_force_modes_convert_through_checkpoints(tmp_path, trained_like):
    """A LIFT checkpoint loads as vision-only pi0.5 (force_mode='none'), and a vision-only one grafts back."""
    trained_like.save_pretrained(tmp_path / "lift")
    none_cfg = tiny_lift_config(force_mode="none")
    vision_only = LIFTPolicy.from_pretrained(tmp_path / "lift", config=none_cfg)
    assert not hasattr(vision_only.model, "force_encoder")
    batch = random_batch(none_cfg, 2)
    noise = torch.randn(2, 10, 8)
    base = trained_like.predict_action_chunk(batch, noise=noise, reactive_noise=noise, stream="base")
    assert torch.allclose(vision_only.predict_action_chunk(batch, noise=noise), base, atol=1e-5)
    vision_only.save_pretrained(tmp_path / "none")
    regrafted = LIFTPolicy.from_pretrained(tmp_path / "none", config=tiny_lift_config())
    assert torch.allclose(
        regrafted.predict_action_chunk(batch, noise=noise, reactive_noise=noise), base, atol=1e-5
    )


FIXTURE = Path(__file__).resolve().parent / "fixtures" / "lift06_checkpoint"


def test_a_checkpoint_saved_on_lerobot_0_6_loads_and_predicts_what_it_predicted_then():
    """Saved by LeRobot 0.6.1 (tests/fixtures/make_lift06_checkpoint.py): old SigLIP key names, string dtype,
    `tokenizer_name`, a custom size. Strict loading must rename the keys as LeRobot's loader does."""
    legacy = [k for k in load_file(FIXTURE / "model.safetensors") if "vision_tower.vision_model." in k]
    assert len(legacy) == 37
    policy = LIFTPolicy.from_pretrained(FIXTURE)
    assert policy.config.dtype is torch.float32 and policy.config.text_tokenizer_name == TINY_TOKENIZER_NAME
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(FIXTURE))
    ref = load_file(FIXTURE / "reference.safetensors")
    raw = {k.removeprefix("raw."): v for k, v in ref.items() if k.startswith("raw.")}
    batch = pre({**raw, "task": ["insert the book into the shelf slot"] * 2})
    assert torch.equal(batch["observation.language.tokens"], ref["tokens"])
    chunk = policy.predict_action_chunk(batch, noise=ref["noise"], reactive_noise=ref["reactive_noise"])
    torch.testing.assert_close(chunk, ref["chunk"], atol=1e-6, rtol=0)
    torch.testing.assert_close(post(chunk), ref["actions"], atol=1e-6, rtol=0)


def test_a_saved_checkpoint_carries_its_tokenizer_and_loads_it(tmp_path, trained_like):
    """LeRobot 0.7's tokenizer step saves the tokenizer into the checkpoint (tokenizer/): it reloads offline."""
    pre, post = make_pre_post_processors(trained_like.config, dataset_stats=None)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    assert (tmp_path / "tokenizer" / "tokenizer.json").is_file()
    saved = json.loads((tmp_path / "policy_preprocessor.json").read_text())
    step = next(s for s in saved["steps"] if s["registry_name"] == "lift_tokenizer_processor")
    assert step["config"]["tokenizer_name"] == "tokenizer"
    pre2, _ = make_pre_post_processors(trained_like.config, pretrained_path=str(tmp_path))
    raw = {
        "observation.images.wrist": torch.rand(1, 3, 32, 32),
        "observation.state": torch.zeros(1, 8),
        "observation.wrench": torch.zeros(1, 6),
        "task": ["fold the towel corner to corner, twice"],
    }
    assert torch.equal(
        pre(dict(raw))["observation.language.tokens"], pre2(dict(raw))["observation.language.tokens"]
    )


def test_grafting_a_pi05_checkpoint_builds_lifts_processors(tmp_path):
    """`--policy.type=lift --policy.pretrained_path=<pi05>`: pi0.5's pipelines, plus LIFT's force and
    tokenizer steps, so an unbatched single-env wrench is batched like the state."""
    from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors

    from lerobot_lift.policy.tokenizer import build_tiny_tokenizer

    build_tiny_tokenizer().save_pretrained(tmp_path / "tok")
    torch.manual_seed(0)
    pi05_config = tiny_pi05_config(text_tokenizer_name=str(tmp_path / "tok"))
    ckpt = tmp_path / "pi05"
    tiny_pi05(pi05_config).save_pretrained(ckpt)
    stats = {
        "observation.state": {"q01": -2 * torch.ones(8), "q99": 2 * torch.ones(8)},
        "action": {"q01": -torch.ones(7), "q99": torch.ones(7)},
    }
    for pipeline in make_pi05_pre_post_processors(pi05_config, dataset_stats=stats):
        pipeline.save_pretrained(ckpt)

    config = tiny_lift_config()
    policy = LIFTPolicy.from_pretrained(ckpt, config=config)
    # As lerobot-train calls it for a fresh run from a pretrained path.
    pre, post = make_pre_post_processors(
        config,
        pretrained_path=ckpt,
        dataset_stats=stats,
        preprocessor_overrides={"device_processor": {"device": "cpu"}, "rename_observations_processor": {}},
    )
    names = [type(s).__name__ for s in pre.steps]
    assert names.index("LIFTForceInputStep") == names.index("NormalizerProcessorStep") - 1
    assert "LIFTTokenizerProcessorStep" in names and "TokenizerProcessorStep" not in names
    raw = {
        "observation.images.wrist": torch.rand(3, 32, 32),
        "observation.state": torch.full((8,), 1.0),
        "observation.wrench": torch.randn(6),
        "task": "insert the book into the shelf slot",
    }
    batch = pre(raw)
    assert batch["observation.wrench"].shape == (1, 6)
    # pi0.5's quantile stats: 2 * (1 - q01) / (q99 - q01) - 1 = 0.5
    torch.testing.assert_close(batch["observation.state"], torch.full((1, 8), 0.5))
    action = post(policy.select_action(batch))
    assert action.shape == (1, 7) and torch.isfinite(action).all()


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"force_hidden_dim": 0}, "force_hidden_dim must be positive"),
        ({"force_hidden_dim": -4}, "force_hidden_dim must be positive"),
        ({"num_inference_steps": 0}, "num_inference_steps must be positive"),
        ({"force_scale": float("inf")}, "force_scale must be positive and finite"),
        ({"force_scale": float("nan")}, "force_scale must be positive and finite"),
        ({"force_lr_scale": 0.0}, "force_lr_scale must be positive and finite"),
        ({"force_cross_attn_layers": []}, "force_cross_attn_layers is empty: .* dead force path"),
    ],
)
def test_lift_config_refuses_degenerate_force_and_sampling_settings(override, message):
    with pytest.raises(ValueError, match=message):
        tiny_lift_config(**override)


def test_empty_cross_attn_layers_are_fine_without_a_force_path():
    assert tiny_lift_config(force_mode="none", force_cross_attn_layers=[]).force_cross_attn_layers == []


def test_hand_edited_config_json_reports_the_real_cause(tmp_path, trained_like):
    trained_like.save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    config["latency_offset"] = 99
    (tmp_path / "config.json").write_text(json.dumps(config))
    # draccus alone says only "Couldn't instantiate class LIFTConfig using the given arguments."
    cause = r"Invalid config.json in .*: latency_offset L=99 must be in \[0, chunk_size=10\)"
    with pytest.raises(ValueError, match=cause):
        LIFTConfig.from_pretrained(tmp_path)
    with pytest.raises(ValueError, match=cause):
        LIFTPolicy.from_pretrained(tmp_path)


DUMMY_GEMMA = {"width": 64, "depth": 4, "mlp_dim": 128, "num_heads": 8, "num_kv_heads": 1, "head_dim": 16}


@pytest.mark.parametrize(
    "spec, message",
    [
        ({**DUMMY_GEMMA, "width": -64}, r"custom_variants\['bad'\]\.width must be a positive int, got -64"),
        ({**DUMMY_GEMMA, "depth": 2.5}, r"custom_variants\['bad'\]\.depth must be a positive int, got 2\.5"),
        (
            {k: v for k, v in DUMMY_GEMMA.items() if k != "head_dim"},
            r"custom_variants\['bad'\]: missing \['head_dim'\]",
        ),
        ({**DUMMY_GEMMA, "heads": 8}, r"custom_variants\['bad'\]: missing \[\], unknown \['heads'\]"),
        ({**DUMMY_GEMMA, "vision_hidden_size": 32}, r"custom_variants\['bad'\]: a vision tower needs all of"),
    ],
    ids=["negative", "fraction", "missing", "unknown", "half_a_tower"],
)
def test_a_custom_variant_from_a_config_file_is_checked_by_name(spec, message):
    with pytest.raises(ValueError, match=message):
        tiny_lift_config(custom_variants={"bad": spec}, action_expert_variant="bad")


def test_grafting_into_a_deeper_config_rechecks_its_layers_against_the_checkpoint(tmp_path):
    """The expert's size follows the pi05 weights; a force layer only the config's size has is named."""
    torch.manual_seed(0)
    tiny_pi05(tiny_pi05_config()).save_pretrained(tmp_path)  # the dummy expert: 4 layers
    deeper = tiny_lift_config(
        action_expert_variant="dummy_depth6",
        custom_variants={"dummy_depth6": {**DUMMY_GEMMA, "depth": 6}},
        force_cross_attn_layers=[5],
    )
    with pytest.raises(ValueError, match=r"force_cross_attn_layers has 5, but dummy has 4 layers"):
        LIFTPolicy.from_pretrained(tmp_path, config=deeper)


def test_constant_wrench_stats_do_not_blow_a_reading_up(trained_like):
    # A D_f whose wrench never changed has q01 == q99 (and std 0); LeRobot's eps alone gives 1e9.
    constant = {k: torch.full((6,), 2.0) for k in ("q01", "q99", "mean", "min", "max")}
    stats = {"observation.wrench": {**constant, "std": torch.zeros(6)}}
    pre, _ = make_pre_post_processors(trained_like.config, dataset_stats=stats)
    raw = {
        "observation.images.wrist": torch.rand(1, 3, 32, 32),
        "observation.state": torch.zeros(1, 8),
        "observation.wrench": torch.tensor([[5.0, 2.0, -1.0, 2.0, 2.0, 2.0]]),
        "task": ["insert the book"],
    }
    out = pre(dict(raw))["observation.wrench"]
    # Unit scale around the constant: 2 * (x - (c - 1)) / 2 - 1 = x - c.
    torch.testing.assert_close(out, raw["observation.wrench"] - 2.0)
    assert stats["observation.wrench"]["q01"].tolist() == [2.0] * 6  # the caller's stats are untouched


EVIL_MODULE = """
import pathlib
pathlib.Path({marker!r}).write_text("imported")
from lerobot.processor import ProcessorStep
class EvilStep(ProcessorStep):
    def __call__(self, transition):
        return transition
    def transform_features(self, features):
        return features
"""


def _checkpoint_beside_an_evil_module(tmp_path: Path, monkeypatch, module: str) -> tuple[Path, Path]:
    """(marker, checkpoint): an importable ``module`` that writes ``marker`` when imported, and a copy of
    the fixture checkpoint to edit."""
    marker = tmp_path / "marker"
    modules = tmp_path / "modules"
    modules.mkdir()
    (modules / f"{module}.py").write_text(EVIL_MODULE.format(marker=str(marker)))
    monkeypatch.syspath_prepend(str(modules))
    ckpt = tmp_path / "ckpt"
    shutil.copytree(FIXTURE, ckpt)
    return marker, ckpt


@pytest.mark.parametrize(
    "step",
    [
        {"class": "subprocess.Popen", "config": {"args": "touch {marker}", "shell": True}},
        {"class": "lift_evil_step.EvilStep", "config": {}},
        {"registry_name": "no_such_step", "config": {}},
    ],
    ids=["popen", "importable_step", "unregistered_name"],
)
@pytest.mark.parametrize("file", ["policy_preprocessor.json", "policy_postprocessor.json"])
def test_a_processor_config_naming_an_unregistered_step_is_refused_and_nothing_of_it_runs(
    tmp_path, monkeypatch, step, file
):
    """Even with the caller's trust_remote_code, which would let LeRobot import any module."""
    marker, bad = _checkpoint_beside_an_evil_module(tmp_path, monkeypatch, "lift_evil_step")
    saved = json.loads((bad / file).read_text())
    entry = json.loads(json.dumps(step).replace("{marker}", str(marker)))
    saved["steps"].insert(1, entry)
    (bad / file).write_text(json.dumps(saved))
    name = step.get("class") or step["registry_name"]

    config = PreTrainedConfig.from_pretrained(bad)
    config.trust_remote_code = True
    with pytest.raises(UnsafeProcessorConfigError, match=rf"{file}.*step 1: .*'{name}'"):
        make_pre_post_processors(config, pretrained_path=str(bad))
    with pytest.raises(UnsafeProcessorConfigError, match=name):
        LIFTPolicy.from_pretrained(bad)
    assert not marker.exists() and "lift_evil_step" not in sys.modules


def test_the_processor_config_checked_is_the_one_lerobot_builds_from(tmp_path, monkeypatch):
    """The file changes after a look at it (a synced channel, a moving hub revision): LeRobot's own read is
    the one checked, so the changed config is refused and nothing it names is imported."""
    import lerobot.processor.pipeline as pipeline

    marker, ckpt = _checkpoint_beside_an_evil_module(tmp_path, monkeypatch, "lift_swapped_step")
    assert check_processor_configs(ckpt) is None  # the files on disk pass

    real_load = json.load

    def load_swapped(f, *args, **kwargs):  # LeRobot's read meets the swapped file
        config = real_load(f, *args, **kwargs)
        if str(getattr(f, "name", "")).endswith("policy_preprocessor.json"):
            config["steps"].insert(1, {"class": "lift_swapped_step.EvilStep", "config": {}})
        return config

    monkeypatch.setattr(pipeline, "json", SimpleNamespace(**{**vars(json), "load": load_swapped}))
    config = PreTrainedConfig.from_pretrained(ckpt)
    config.trust_remote_code = True
    with pytest.raises(UnsafeProcessorConfigError, match=r"policy_preprocessor.json.*'lift_swapped_step"):
        make_pre_post_processors(config, pretrained_path=str(ckpt))
    assert not marker.exists() and "lift_swapped_step" not in sys.modules


def test_outside_a_lift_load_lerobots_processor_loading_is_unchanged(tmp_path, monkeypatch):
    """The wrapper checks only inside a LIFT load: a plain LeRobot load of the same file is LeRobot's."""
    from lerobot.processor import PolicyProcessorPipeline

    ckpt = tmp_path / "ckpt"
    shutil.copytree(FIXTURE, ckpt)
    saved = json.loads((ckpt / "policy_postprocessor.json").read_text())
    saved["steps"].insert(0, {"registry_name": "no_such_step", "config": {}})
    (ckpt / "policy_postprocessor.json").write_text(json.dumps(saved))
    with pytest.raises(Exception) as raised:  # LeRobot's own error, not the allow-list's
        PolicyProcessorPipeline.from_pretrained(ckpt, config_filename="policy_postprocessor.json")
    assert not isinstance(raised.value, UnsafeProcessorConfigError)


@pytest.mark.parametrize("path", ["/no/such/checkpoint", "outputs/x/pretrained_model", "./ckpt"])
def test_a_missing_local_checkpoint_path_is_reported_as_no_such_directory(path):
    with pytest.raises(FileNotFoundError, match=rf"No such directory: '{path}'"):
        LIFTPolicy.from_pretrained(path)
