"""The config defaults the docs state, and docs/online.md's preset table, against the code they describe.

The claims written in the docs' forms ("`name`, default V", "`name` (default V", "`name` (config, default V",
"`name="v"` (default)", and "`section.field` (V)" for DAggerConfig's sections) are found by pattern, so a new
claim in one of these forms is checked without being listed here, and compared with the default of the
config it names: LIFTConfig, LIFTEnvConfig, or DAggerConfig's sections."""

import ast
import dataclasses
import json
import re
from pathlib import Path

import pytest

from lerobot_lift import LIFTConfig
from lerobot_lift.online.config import DAggerConfig
from lerobot_lift.sim.lerobot_env import LIFTEnvConfig

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
# "`name`, default V", "`name` (default V", "`name` (config, default V"
DEFAULT = re.compile(r"`([A-Za-z_][\w.]*)(?:=N)?`,? \(?(?:config, )?(?:default:?|by default) ?([^,;)\s]+)")
# "`name="v"` (default" / "`name=v` (default": the value inside the backticks
INLINE = re.compile(r"`([A-Za-z_]\w*)=([^`]+)` \(default[;:)]")
DOTTED_PAREN = re.compile(r"`((?:learner|actor|evaluation)\.[\w.]+)(?:=N)?` \((\d[\w.]*)[,)]")
# Words the docs use for a None default, and what None means there (checked below).
WORDS = {"d_m/2": None, "all": None, "None": None}


def _text(path: Path) -> str:
    return " ".join(path.read_text().split())  # claims wrap across lines


def claims() -> list[tuple[str, str, str]]:
    found = []
    for path in DOCS:
        text = _text(path)
        found += [(path.name, m[1], m[2]) for m in DEFAULT.finditer(text)]
        found += [(path.name, m[1], m[2]) for m in DOTTED_PAREN.finditer(text)]
        found += [(path.name, m[1], m[2]) for m in INLINE.finditer(text)]
    return found


def _field_default(cls, name: str):
    (f,) = [f for f in dataclasses.fields(cls) if f.name == name]
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


def code_default(name: str):
    """The default of ``name``: a DAggerConfig path (``learner.max_restarts``) or a LIFTConfig /
    LIFTEnvConfig field. Unknown names fail, naming the claim."""
    if "." in name:
        cls, value = DAggerConfig, None
        for part in name.split("."):
            value = _field_default(cls, part)
            cls = type(value)
        return value
    for cls in (LIFTConfig, LIFTEnvConfig):
        if name in {f.name for f in dataclasses.fields(cls)}:
            return _field_default(cls, name)
    raise AssertionError(f"the docs state a default for `{name}`, which no config has")


def test_the_finder_sees_the_claims_it_must():
    names = {name for _, name, _ in claims()}
    assert {"latency_offset", "force_lr_scale", "evaluation.rollouts", "learner.max_restarts"} <= names
    assert {"wrench_noise_std", "safety_wrench_threshold", "evaluation.every", "force_hidden_dim"} <= names
    assert {"refresh", "execution", "inference_seed"} <= names  # string and None defaults too


@pytest.mark.parametrize("doc,name,stated", claims(), ids=lambda v: str(v))
def test_a_stated_default_is_the_codes(doc, name, stated):
    actual = code_default(name)
    if stated in WORDS:
        assert actual is WORDS[stated], f"{doc}: `{name}` default {stated!r}, the code's is {actual!r}"
    else:
        value = ast.literal_eval(stated)
        assert value == actual and type(value) in (type(actual), int), (
            f"{doc}: `{name}` default {stated}, the code's is {actual!r}"
        )


def test_the_words_for_none_mean_what_the_docs_say():
    # d_m/2: half the action expert's width; all: every layer of the action expert reads force.
    from lerobot_lift.compat import variants
    from lerobot_lift.policy.tiny import tiny_lift_config

    cfg = tiny_lift_config()
    expert = variants.get_gemma_config(cfg.action_expert_variant)
    assert cfg.force_hidden_dim is None and cfg.resolved_force_hidden_dim == expert.width // 2
    assert cfg.force_cross_attn_layers is None and cfg.cross_attn_layer_indices() == list(range(expert.depth))


PRESET_ROW = re.compile(r"^\| `(\w+)\.json` \| (.*?) \| (.*?) \|$", re.M)


def test_the_preset_table_lists_every_preset_with_its_force_mode_sampler_and_mode():
    rows = PRESET_ROW.findall((REPO / "docs" / "online.md").read_text())
    presets = {
        p.stem: json.loads(p.read_text()) for p in sorted((REPO / "configs" / "dagger").glob("*.json"))
    }
    assert sorted(name for name, _, _ in rows) == sorted(presets)  # every preset, once
    for name, _, what in rows:
        preset = presets[name]
        mode = preset.get("policy_overrides", {}).get("force_mode", "reactive")
        stated = re.search(r"`force_mode=(\w+)`", what)
        like = re.search(r"as `(\w+)\.json`", what)
        if stated:
            assert stated[1] == mode, f"{name}: the table says force_mode={stated[1]}, the preset {mode}"
        else:  # "as `X.json`, ...": X's force mode; nothing said: the config's default
            want = (
                presets[like[1]].get("policy_overrides", {}).get("force_mode", "reactive")
                if like
                else "reactive"
            )
            assert mode == want, f"{name}: the table implies force_mode={want}, the preset has {mode}"
        kind = preset["learner"].get("sampler", {}).get("kind", "symmetric")
        assert ("sampler.kind=adaptive" in what) == (kind == "adaptive"), f"{name}: sampler {kind}"
        assert ("offline" in what) == (preset.get("mode") == "offline"), f"{name}: mode {preset.get('mode')}"
