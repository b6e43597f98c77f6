"""``LIFTConfig``: pi0.5's config plus the reactive force path (registered as policy type ``lift``)."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import draccus
from draccus.utils import DecodingError, ParsingError
from lerobot.configs import PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from lerobot_lift.compat import datasets as compat_datasets
from lerobot_lift.compat import pi05, variants
from lerobot_lift.keys import HAS_FORCE, OBS_WRENCH, WRENCH_DIM

FORCE_MODES = ("reactive", "newest_frame", "single_frame", "none")
# The modes that recompute each action at its own control step from the newest wrench (Algorithm 1).
REFRESHING_MODES = ("reactive", "newest_frame")
REACTIVE_NOISE_MODES = ("independent", "shared")
REFRESH_MODES = ("incremental", "naive", "compiled")
EXECUTION_MODES = ("sync", "async")


def check_checkpoint_path(path: str | Path) -> None:
    """Raise ``FileNotFoundError`` for a path that can only be meant as a local directory and is none.

    Without this, huggingface_hub reads it as a repo id and blames its form. A hub repo id is
    ``owner/name``: an absolute or ``.``/``~`` path, or one with another number of ``/`` is local.
    """
    text = str(path)
    if Path(text).expanduser().is_dir():
        return
    local = Path(text).is_absolute() or text.startswith((".", "~")) or text.count("/") != 1 or "\\" in text
    if local:
        raise FileNotFoundError(
            f"No such directory: {text!r} (a checkpoint is a local pretrained_model directory, "
            "e.g. outputs/train/checkpoints/last/pretrained_model, or a hub repo id 'owner/name')"
        )


@contextmanager
def config_file_errors(path: str | Path) -> Iterator[None]:
    """Re-raise draccus's bare "Couldn't instantiate class LIFTConfig" with the check that failed.

    draccus wraps every ``ValueError`` of ``__post_init__`` in a ``ParsingError`` whose message drops
    the cause, so a hand-edited ``config.json`` (e.g. ``latency_offset`` = 99) would not say what is wrong.
    """
    check_checkpoint_path(path)
    try:
        yield
    except json.JSONDecodeError as e:  # names no file
        raise ValueError(
            f"{Path(path) / 'config.json'} is not valid JSON ({e}): a cut or hand-edited file"
        ) from e
    except ParsingError as e:
        cause = e.__cause__
        if isinstance(cause, (TypeError, ValueError)):
            raise ValueError(f"Invalid config.json in {path}: {cause}") from e
        raise


def with_overrides(config: PreTrainedConfig, overrides: Mapping[str, Any]) -> PreTrainedConfig:
    """``config`` with ``overrides`` applied as ``--policy.<field>=...`` would be: decoded and checked again.

    A plain ``setattr`` would skip ``__post_init__`` and turn a misspelled name into a new attribute.
    """
    if not overrides:
        return config
    fields_ = {**draccus.encode(config), **overrides}
    try:
        return draccus.decode(type(config), fields_)
    except DecodingError as e:  # an unknown field, or a value of the wrong type
        raise ValueError(f"Invalid policy override(s) {dict(overrides)}: {e}") from e
    except ParsingError as e:  # draccus hides __post_init__'s message in __cause__
        cause = e.__cause__ if isinstance(e.__cause__, (TypeError, ValueError)) else e
        raise ValueError(f"Invalid policy override(s) {dict(overrides)}: {cause}") from e


@PreTrainedConfig.register_subclass("lift")
@dataclass
class LIFTConfig(PI05Config):
    """pi0.5 with a grafted reactive action expert and a latency-aligned force path.

    Defaults follow the paper's tables: chunk H = 10, L = 3, GRU hidden d_m / 2, constant LR 5e-5,
    AdamW (0.9, 0.95), weight decay 1e-10, gradient clip 1.0.
    """

    chunk_size: int = 10
    n_action_steps: int = 10

    # Force input.
    force_key: str = OBS_WRENCH
    force_dim: int = WRENCH_DIM
    has_force_key: str = HAS_FORCE
    # The wrench is divided by this before the GRU, after the normaliser. Keep 1 when the dataset's
    # wrench statistics normalise it; set a sensor range (e.g. 10 N) when there are none yet, as when an
    # online run starts from a vision-only D_v and an empty D_f (LeRobot fixes stats at start-up).
    force_scale: float = 1.0
    # GRU hidden width; None means half the action-expert width (d_h = d_m / 2).
    force_hidden_dim: int | None = None
    # r_i reads force memory m_j only where j <= i - L.
    latency_offset: int = 3
    # "reactive" (LIFT), "newest_frame" (ablation: refreshed within the chunk, but r_i reads only frame
    # i - L, encoded alone: no force memory), "single_frame" (ablation: the chunk's first frame only, no
    # memory, open loop) or "none" (plain pi0.5: no reactive expert, no force).
    force_mode: str = "reactive"
    # Reactive-expert layers that carry force cross attention; None means every layer.
    force_cross_attn_layers: list[int] | None = None
    # Inference noise of the reactive stream: drawn independently, or the same tensor as the base stream.
    reactive_noise: str = "independent"
    # Within-chunk refresh: "incremental" computes one new reactive token per control step against
    # cached prefix, base-stream and reactive KV; "naive" recomputes the whole suffix (the reference);
    # "compiled" is the incremental refresh with each layer's step compiled by torch.compile (fused
    # small ops; the first chunk compiles, a C++ compiler is needed on CPU).
    refresh: str = "incremental"
    # "sync": action i is computed when observation i arrives (sim, lerobot-eval). "async": the refresh
    # that reads force up to frame k runs while earlier actions execute; its action is used at step k + L.
    execution: str = "sync"
    # Seed of the inference noise. Set, each chunk's noise comes from a generator seeded at reset, so the same
    # observations give the same actions in any process (served by lerobot-policy-server or in process,
    # common random numbers across checkpoints); None: torch's global generator, as pi0.5.
    inference_seed: int | None = None

    # The tokenizer is pi0.5's `text_tokenizer_name`: PaliGemma's by name (gated, needs the hub) or a local
    # directory; "lift-tiny" is the small offline tokenizer this package builds (tests and the sim).
    # `tokenizer_name` is its name before LeRobot 0.7, still read from older checkpoints and the CLI.
    tokenizer_name: str | None = None

    # Sizes not in the variant registry (e.g. read from a non-standard pi0.5 instance when grafting),
    # name -> flat spec (see variants.VariantSpec.to_dict); registered when the config is built.
    custom_variants: dict[str, dict[str, int]] = field(default_factory=dict)

    # The paper's optimisation settings (constant LR).
    optimizer_lr: float = 5e-5
    optimizer_weight_decay: float = 1e-10
    lr_schedule: str = "constant"  # or "cosine" (pi0.5's warmup + cosine decay)
    # Learning rate of the force path (GRU encoder and cross attention), as a multiple of optimizer_lr.
    # These modules start from scratch (the cross attention's output at zero) while everything else is
    # pretrained; 1 is the paper's single learning rate.
    force_lr_scale: float = 1.0

    def __post_init__(self):
        for name, spec in self.custom_variants.items():
            variants.register_variant(
                name, variants.VariantSpec.from_dict(spec, f"custom_variants[{name!r}]")
            )
        if self.tokenizer_name is not None:
            self.text_tokenizer_name, self.tokenizer_name = self.tokenizer_name, None
        pi05.pi05_post_init(self)  # pi0.5's checks, accepting the extra sizes (no LeRobot name changes)
        # lerobot-train resolves a LIFT config's frame offsets per key (the wrench chunk, one image).
        compat_datasets.install()
        self._refuse_unsupported_pi05_options()
        for name, value, allowed in (
            ("force_mode", self.force_mode, FORCE_MODES),
            ("reactive_noise", self.reactive_noise, REACTIVE_NOISE_MODES),
            ("refresh", self.refresh, REFRESH_MODES),
            ("execution", self.execution, EXECUTION_MODES),
            ("lr_schedule", self.lr_schedule, ("constant", "cosine")),
        ):
            if value not in allowed:
                raise ValueError(f"Invalid {name}: {value!r}; expected one of {list(allowed)}")
        if self.inference_seed is not None and (
            isinstance(self.inference_seed, bool)
            or not isinstance(self.inference_seed, int)
            or not 0 <= self.inference_seed < 2**63
        ):
            raise ValueError(
                f"inference_seed must be an int in [0, 2**63) or None, got {self.inference_seed!r}"
            )
        if not (math.isfinite(self.force_scale) and self.force_scale > 0):
            raise ValueError(f"force_scale must be positive and finite, got {self.force_scale}")
        if not (math.isfinite(self.force_lr_scale) and self.force_lr_scale > 0):
            raise ValueError(f"force_lr_scale must be positive and finite, got {self.force_lr_scale}")
        if self.force_dim <= 0:
            raise ValueError(f"force_dim must be positive, got {self.force_dim}")
        if self.force_hidden_dim is not None and self.force_hidden_dim <= 0:
            raise ValueError(
                f"force_hidden_dim must be positive (or None for half the action-expert width), "
                f"got {self.force_hidden_dim}"
            )
        if self.num_inference_steps <= 0:
            # Zero flow-matching steps would return the initial noise as the action chunk.
            raise ValueError(f"num_inference_steps must be positive, got {self.num_inference_steps}")
        for name in ("latency_offset", "force_dim", "chunk_size", "n_action_steps", "num_inference_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{name} must be an int, got {value!r} ({type(value).__name__})")
        reserved = {OBS_STATE, ACTION, self.has_force_key}
        if self.force_key in reserved or self.force_key.startswith(OBS_IMAGES):
            raise ValueError(
                f"force_key {self.force_key!r} names another input (the state, an image, the action or has_force); "
                f"the wrench needs its own key, e.g. {OBS_WRENCH!r}"
            )
        if not 0 <= self.latency_offset < self.chunk_size:
            raise ValueError(
                f"latency_offset L={self.latency_offset} must be in [0, chunk_size={self.chunk_size}): "
                "with L >= H no action in the chunk could read any force"
            )
        if self.uses_force and self.force_cross_attn_layers is not None and not self.force_cross_attn_layers:
            raise ValueError(
                "force_cross_attn_layers is empty: no reactive layer would read force (a dead force path). "
                "Use None for every layer, list the layers, or force_mode='none' for a vision-only policy"
            )
        depth = variants.get_gemma_config(self.action_expert_variant).depth
        for layer in self.force_cross_attn_layers or []:
            if not 0 <= layer < depth:
                raise ValueError(
                    f"force_cross_attn_layers has {layer}, but {self.action_expert_variant} has {depth} layers"
                )

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, **kwargs: Any):  # type: ignore[override]
        """LeRobot's loader, with the real cause of an invalid ``config.json`` in the error."""
        with config_file_errors(pretrained_name_or_path):
            return super().from_pretrained(pretrained_name_or_path, **kwargs)

    def _refuse_unsupported_pi05_options(self) -> None:
        """pi0.5 options that LIFT's training and sampling paths do not implement: an error, not a no-op."""
        unsupported = {
            "use_visual_memory": (self.use_visual_memory, "MEM observation memory"),
            "use_proprioceptive_memory": (self.use_proprioceptive_memory, "MEM observation memory"),
            "rtc_training_max_delay": (
                self.rtc_training_max_delay != 0,
                "trained RTC (per-token flow times)",
            ),
        }
        for name, (is_set, what) in unsupported.items():
            if is_set:
                raise ValueError(
                    f"LIFT does not support pi0.5's {name}={getattr(self, name)!r} ({what}); leave it at its "
                    "default"
                )
        if self.uses_force and self.rtc_config is not None and self.rtc_config.enabled:
            raise ValueError(
                f"rtc_config.enabled: pi0.5's real-time chunking guides the base stream only; with "
                f"force_mode={self.force_mode!r} the reactive stream would ignore it. Use force_mode='none' "
                "for RTC, or leave rtc_config unset"
            )

    @property
    def expert_width(self) -> int:
        return variants.get_gemma_config(self.action_expert_variant).width

    @property
    def resolved_force_hidden_dim(self) -> int:
        return self.force_hidden_dim if self.force_hidden_dim is not None else self.expert_width // 2

    @property
    def uses_force(self) -> bool:
        return self.force_mode != "none"

    @property
    def refreshes_within_chunk(self) -> bool:
        return self.force_mode in REFRESHING_MODES

    def cross_attn_layer_indices(self) -> list[int]:
        depth = variants.get_gemma_config(self.action_expert_variant).depth
        if self.force_cross_attn_layers is None:
            return list(range(depth))
        return sorted(set(self.force_cross_attn_layers))

    @property
    def per_key_delta_indices(self) -> dict[str, list[int]]:
        """Frame offsets for single observation keys, on top of ``observation_delta_indices``.

        The reactive stream trains on the wrench of frames t..t+H-1; only that key is stacked, so the
        images are not decoded H times. Read by :mod:`lerobot_lift.compat.datasets`.
        """
        if self.refreshes_within_chunk:
            return {self.force_key: list(range(self.chunk_size))}
        return {}

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
            fused=self.optimizer_fused,
        )

    def get_scheduler_preset(self):
        if self.lr_schedule == "constant":
            return None
        return super().get_scheduler_preset()


# Fields that change how a policy is trained, not what it computes: a checkpoint differing only in them
# runs the same (the rollout's in-place swap ignores them).
TRAINING_ONLY_FIELDS: frozenset[str] = frozenset(
    {f.name for f in fields(LIFTConfig) if f.name.startswith(("optimizer_", "scheduler_"))}
    | {
        "lr_schedule",
        "force_lr_scale",
        "gradient_checkpointing",
        "freeze_vision_encoder",
        "train_expert_only",
    }
)
