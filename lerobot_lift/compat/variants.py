"""Model sizes beyond LeRobot's two pi0.5 variants, generalised in this one place.

LeRobot's pi0.5 knows only ``gemma_2b`` and ``gemma_300m`` (``modeling_pi05.get_gemma_config``), and
``PaliGemmaWithExpertModel`` hard-codes a 400M-parameter SigLIP tower and a 257k vocabulary. The
``dummy`` variant (openpi's test size) with a tiny vision tower lets the whole stack, LeRobot's own
``PI05Policy`` included, run in seconds on a CPU.

:mod:`lerobot_lift.compat.pi05` makes LeRobot's pi0.5 use this registry. For the standard variants
everything here returns exactly what LeRobot's originals return (tested), so real checkpoints build and
load unchanged; only the registered extra sizes take a different path.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from lerobot.policies.pi05 import modeling_pi05

STANDARD_VARIANTS: tuple[str, ...] = ("gemma_300m", "gemma_2b")

_original_get_gemma_config = modeling_pi05.get_gemma_config


@dataclass(frozen=True)
class VisionSpec:
    """A SigLIP tower size; ``projection_dim`` always follows the language model width."""

    hidden_size: int
    intermediate_size: int
    num_hidden_layers: int
    num_attention_heads: int
    patch_size: int


@dataclass(frozen=True)
class VariantSpec:
    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int
    # Used when this variant is the vision-language model: its vision tower and vocabulary.
    vision: VisionSpec | None = None
    vocab_size: int | None = None

    def gemma_config(self) -> modeling_pi05.GemmaConfig:
        return modeling_pi05.GemmaConfig(
            width=self.width,
            depth=self.depth,
            mlp_dim=self.mlp_dim,
            num_heads=self.num_heads,
            num_kv_heads=self.num_kv_heads,
            head_dim=self.head_dim,
        )

    def same_gemma(self, other: VariantSpec) -> bool:
        fields = ("width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim")
        return all(getattr(self, f) == getattr(other, f) for f in fields)

    def to_dict(self) -> dict[str, int]:
        """Flat ints, so a config file can carry a custom size."""
        out = {
            f: getattr(self, f)
            for f in ("width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim")
        }
        if self.vision is not None:
            out.update({f"vision_{k}": v for k, v in vars(self.vision).items()})
        if self.vocab_size is not None:
            out["vocab_size"] = self.vocab_size
        return out

    @classmethod
    def from_dict(cls, d: dict[str, int], where: str = "variant") -> VariantSpec:
        """The spec a config file carries (``to_dict``'s form); ``where`` names it in an error."""
        if not isinstance(d, dict):
            raise ValueError(f"{where} must be a dict of sizes, got {type(d).__name__}")
        gemma = ("width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim")
        tower = tuple(f"vision_{f.name}" for f in dataclasses.fields(VisionSpec))
        missing = [f for f in gemma if f not in d]
        unknown = sorted(set(d) - {*gemma, *tower, "vocab_size"})
        if missing or unknown:
            raise ValueError(
                f"{where}: missing {missing}, unknown {unknown}; expected the ints {list(gemma)}, "
                f"optionally {list(tower)} (all or none) and vocab_size"
            )
        for k, v in d.items():
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ValueError(f"{where}.{k} must be a positive int, got {v!r}")
        vision = {k.removeprefix("vision_"): v for k, v in d.items() if k.startswith("vision_")}
        if vision and len(vision) != len(tower):
            raise ValueError(f"{where}: a vision tower needs all of {list(tower)}, got {sorted(vision)}")
        plain = {k: v for k, v in d.items() if not k.startswith("vision_")}
        return cls(**plain, vision=VisionSpec(**vision) if vision else None)

    def matches(self, text_config) -> bool:
        return (
            text_config.hidden_size == self.width
            and text_config.num_hidden_layers == self.depth
            and text_config.intermediate_size == self.mlp_dim
            and text_config.head_dim == self.head_dim
        )


EXTRA_VARIANTS: dict[str, VariantSpec] = {
    # openpi's `gemma.get_config("dummy")`, with a two-layer SigLIP and a small vocabulary.
    "dummy": VariantSpec(
        width=64,
        depth=4,
        mlp_dim=128,
        num_heads=8,
        num_kv_heads=1,
        head_dim=16,
        vision=VisionSpec(
            hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2, patch_size=8
        ),
        vocab_size=1024,
    ),
}


# The vision tower LeRobot's PaliGemmaWithExpertModel builds for the standard variants.
STANDARD_VISION = VisionSpec(
    hidden_size=1152, intermediate_size=4304, num_hidden_layers=27, num_attention_heads=16, patch_size=14
)
STANDARD_VOCAB = 257152


def register_variant(name: str, spec: VariantSpec) -> None:
    """Add a size under ``name``; re-registering the same spec is a no-op."""
    if name in STANDARD_VARIANTS:
        raise ValueError(f"{name!r} is one of LeRobot's own variants")
    existing = EXTRA_VARIANTS.get(name)
    if existing is not None and existing != spec:
        raise ValueError(f"Variant {name!r} is already registered with other sizes: {existing}")
    # A vision-language size is found by its transformer sizes when the model is built: keep that unique.
    for other_name, other in EXTRA_VARIANTS.items():
        clash = other_name != name and spec.vision is not None and other.vision is not None
        if (
            clash
            and other.same_gemma(spec)
            and (other.vision, other.vocab_size) != (spec.vision, spec.vocab_size)
        ):
            raise ValueError(
                f"Variant {name!r} has the transformer sizes of {other_name!r} but another tower"
            )
    EXTRA_VARIANTS[name] = spec


def spec_from_hf(text_config, vision_config=None) -> VariantSpec:
    """The sizes of a built model, read from its HF configs (vision only for the VLM)."""
    vision = None
    if vision_config is not None:
        vision = VisionSpec(
            hidden_size=vision_config.hidden_size,
            intermediate_size=vision_config.intermediate_size,
            num_hidden_layers=vision_config.num_hidden_layers,
            num_attention_heads=vision_config.num_attention_heads,
            patch_size=vision_config.patch_size,
        )
    return VariantSpec(
        width=text_config.hidden_size,
        depth=text_config.num_hidden_layers,
        mlp_dim=text_config.intermediate_size,
        num_heads=text_config.num_attention_heads,
        num_kv_heads=text_config.num_key_value_heads,
        head_dim=text_config.head_dim,
        vision=vision,
        vocab_size=text_config.vocab_size if vision_config is not None else None,
    )


def name_for(spec: VariantSpec) -> str:
    """The registered variant with these sizes; an unknown size is registered as ``custom_...``.

    An action expert (``spec.vision is None``) matches on transformer sizes alone.
    """
    is_vlm = spec.vision is not None
    for name in STANDARD_VARIANTS:
        std = _original_get_gemma_config(name)
        std_spec = VariantSpec(
            std.width, std.depth, std.mlp_dim, std.num_heads, std.num_kv_heads, std.head_dim
        )
        if std_spec.same_gemma(spec) and (
            not is_vlm or (spec.vision == STANDARD_VISION and spec.vocab_size == STANDARD_VOCAB)
        ):
            return name
    for name, extra in EXTRA_VARIANTS.items():
        if extra.same_gemma(spec) and (
            not is_vlm or (extra.vision, extra.vocab_size) == (spec.vision, spec.vocab_size)
        ):
            return name
    name = "custom_" + "_".join(str(v) for v in spec.to_dict().values())
    register_variant(name, spec)
    return name


def available_variants() -> tuple[str, ...]:
    return STANDARD_VARIANTS + tuple(EXTRA_VARIANTS)


def check_variant(field_name: str, variant: str) -> None:
    if variant not in available_variants():
        raise ValueError(f"Invalid {field_name}: {variant!r}; expected one of {list(available_variants())}")


def get_gemma_config(variant: str) -> modeling_pi05.GemmaConfig:
    """Drop-in for ``modeling_pi05.get_gemma_config`` that also knows :data:`EXTRA_VARIANTS`."""
    if variant in EXTRA_VARIANTS:
        return EXTRA_VARIANTS[variant].gemma_config()
    return _original_get_gemma_config(variant)


def extra_variant_for(text_config, need_vision: bool = False) -> VariantSpec | None:
    """The registered extra variant whose sizes a HF Gemma config has, if any."""
    for spec in EXTRA_VARIANTS.values():
        if spec.matches(text_config) and (spec.vision is not None or not need_vision):
            return spec
    return None


def apply_variant_to_paligemma_config(config) -> None:
    """Shrink the vision tower and vocabulary of a PaliGemma config built for an extra variant."""
    spec = extra_variant_for(config.text_config, need_vision=True)
    if spec is None:
        return
    if spec.vision is not None:
        vc = config.vision_config
        vc.hidden_size = spec.vision.hidden_size
        vc.intermediate_size = spec.vision.intermediate_size
        vc.num_hidden_layers = spec.vision.num_hidden_layers
        vc.num_attention_heads = spec.vision.num_attention_heads
        vc.patch_size = spec.vision.patch_size
        vc.projection_dim = config.text_config.hidden_size
        config.projection_dim = config.text_config.hidden_size
    if spec.vocab_size is not None:
        config.text_config.vocab_size = spec.vocab_size
        config.vocab_size = spec.vocab_size
        config.image_token_index = spec.vocab_size
