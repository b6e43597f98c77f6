"""LeRobot's pi0.5 with the extra model sizes of :mod:`lerobot_lift.compat.variants`.

``PI05Config.__post_init__`` accepts only ``gemma_2b`` / ``gemma_300m``, ``modeling_pi05.get_gemma_config``
knows only those, and ``PaliGemmaWithExpertModel`` builds a full SigLIP tower and a 257k vocabulary
whatever the size. :func:`install` replaces those four names with variant-aware versions that do
exactly what LeRobot's do for the standard variants, so ``PI05Policy`` itself builds at the ``dummy``
size (the equivalence tests compare LIFT against it).
"""

from __future__ import annotations

from lerobot.policies.pi05 import modeling_pi05
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi_gemma import PaliGemmaForConditionalGenerationWithPiGemma, PiGemmaForCausalLM

from lerobot_lift.compat import variants

LEROBOT_PI05_POST_INIT = getattr(PI05Config.__post_init__, "__wrapped__", PI05Config.__post_init__)


class VariantPaliGemma(PaliGemmaForConditionalGenerationWithPiGemma):
    """LeRobot's PaliGemma wrapper; an extra variant gets its small tower before the modules exist."""

    def __init__(self, config):
        variants.apply_variant_to_paligemma_config(config)
        super().__init__(config)


class VariantPiGemmaForCausalLM(PiGemmaForCausalLM):
    """LeRobot's action-expert wrapper; an extra variant gets its small (unused) LM head."""

    def __init__(self, config, **kwargs):
        spec = variants.extra_variant_for(config)
        if spec is not None and spec.vocab_size is not None:
            config.vocab_size = spec.vocab_size
        super().__init__(config, **kwargs)


def _pi05_post_init(self: PI05Config) -> None:
    """``PI05Config.__post_init__`` that accepts the registered extra variants.

    pi0.5's own checks run unchanged, with a standard name standing in for an extra one meanwhile.
    """
    variants.check_variant("paligemma_variant", self.paligemma_variant)
    variants.check_variant("action_expert_variant", self.action_expert_variant)
    names = (self.paligemma_variant, self.action_expert_variant)
    if names[0] in variants.EXTRA_VARIANTS:
        self.paligemma_variant = "gemma_2b"
    if names[1] in variants.EXTRA_VARIANTS:
        self.action_expert_variant = "gemma_300m"
    try:
        LEROBOT_PI05_POST_INIT(self)
    finally:
        self.paligemma_variant, self.action_expert_variant = names


_pi05_post_init.__wrapped__ = LEROBOT_PI05_POST_INIT  # type: ignore[attr-defined]


def install() -> None:
    PI05Config.__post_init__ = _pi05_post_init
    modeling_pi05.get_gemma_config = variants.get_gemma_config
    modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma = VariantPaliGemma
    modeling_pi05.PiGemmaForCausalLM = VariantPiGemmaForCausalLM
