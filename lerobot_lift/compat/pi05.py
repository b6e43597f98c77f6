"""LeRobot's pi0.5 with the extra model sizes of :mod:`lerobot_lift.compat.variants`, only where LIFT asks.

``PI05Config.__post_init__`` accepts only ``gemma_2b`` / ``gemma_300m``, ``modeling_pi05.get_gemma_config``
knows only those, and ``PaliGemmaWithExpertModel`` builds a full SigLIP tower and a 257k vocabulary
whatever the size. Nothing here is installed by importing the plugin:

- :func:`pi05_post_init` is pi0.5's config check for a config that may name an extra variant (LIFT's
  config calls it instead of its parent's, so no name of LeRobot's changes for it);
- :func:`variant_sizes` is a context in which those four names of LeRobot's are the variant-aware versions
  (doing exactly what LeRobot's do for the standard variants): LIFT's model is built inside it, and so is
  a pi0.5 at the ``dummy`` size (the equivalence tests compare LIFT against one). On leaving it, LeRobot's
  own names are back.

Upstream, a size registry in pi0.5 (``get_gemma_config`` reading registered variants) would replace both.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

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


def pi05_post_init(self: PI05Config) -> None:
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


pi05_post_init.__wrapped__ = LEROBOT_PI05_POST_INIT  # type: ignore[attr-defined]

# LeRobot's names, and what stands in for each inside variant_sizes().
_TARGETS = (
    (PI05Config, "__post_init__", pi05_post_init),
    (modeling_pi05, "get_gemma_config", variants.get_gemma_config),
    (modeling_pi05, "PaliGemmaForConditionalGenerationWithPiGemma", VariantPaliGemma),
    (modeling_pi05, "PiGemmaForCausalLM", VariantPiGemmaForCausalLM),
)
_LOCK = threading.RLock()
_depth = 0
_saved: list = []


@contextmanager
def variant_sizes() -> Iterator[None]:
    """While active, LeRobot's pi0.5 config and model take the extra variants (re-entrant); then LeRobot's
    own names are restored. Held under a lock: another thread building a pi0.5 meanwhile waits."""
    global _depth
    with _LOCK:
        if _depth == 0:
            _saved[:] = [getattr(owner, name) for owner, name, _ in _TARGETS]
            for owner, name, replacement in _TARGETS:
                setattr(owner, name, replacement)
        _depth += 1
        try:
            yield
        finally:
            _depth -= 1
            if _depth == 0:
                for (owner, name, _), original in zip(_TARGETS, _saved, strict=True):
                    setattr(owner, name, original)
