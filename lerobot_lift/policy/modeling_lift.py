"""``LIFTPolicy``: LeRobot's pi0.5 with a grafted reactive action expert and a latency-aligned force path.

Three streams share one joint attention: the vision-language prefix, pi0.5's base action expert (left
exactly as it is) and the reactive expert, a copy of the base expert under shifted causal attention
whose layers read a causal force memory through zero-initialised cross attention. At initialisation
the reactive stream outputs what pi0.5 outputs (same noise); post-training teaches it to use force.

pi0.5's parameter names are kept, so its checkpoints load; the new modules live under
``model.paligemma_with_expert.reactive_expert``, ``model.reactive_*`` and ``model.force_*``.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable, Mapping, Sequence
from functools import partial
from pathlib import Path
from typing import Any, cast

import torch
from lerobot.policies.chunk import ChunkPolicySpec
from lerobot.policies.common.vla_utils import (
    create_sinusoidal_pos_embedding,
    make_att_2d_masks,
    prepare_attention_masks_4d,
)
from lerobot.policies.pi05.modeling_pi05 import PI05Policy, PI05Pytorch, _reduce_training_rtc_loss
from lerobot.policies.pi_gemma import PiGemmaForCausalLM
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from torch import Tensor, nn
from torch.nn.functional import mse_loss, silu

from lerobot_lift.compat import pi05 as compat_pi05
from lerobot_lift.compat import serving
from lerobot_lift.force_stats import placeholder_episodes, wrench_stats_differences
from lerobot_lift.keys import LOSS_OFFLINE, LOSS_ONLINE, SOURCE_OFFLINE, SOURCE_ONLINE, WRENCH_NAMES
from lerobot_lift.policy.configuration_lift import LIFTConfig
from lerobot_lift.policy.force import ForceCrossAttention, ForceEncoder, latency_mask, newest_frame_mask
from lerobot_lift.policy.grafting import FORCE_PATH_PREFIXES, LIFT_ONLY_PREFIXES, graft, load_pretrained
from lerobot_lift.policy.inputs import ForceInputError, force_inputs, source_ids
from lerobot_lift.policy.masks import suffix_mask, suffix_positions, training_mask
from lerobot_lift.policy.runtime import ReactiveRuntime
from lerobot_lift.policy.streams import (
    KV,
    ForceMemory,
    PrefixCache,
    TimeCondition,
    ada_norm,
    euler_times,
    joint_forward,
    rotary,
)
from lerobot_lift.wrench_state import LIFTWrenchFromStateStep


def _normed(hidden: Tensor | None) -> Tensor:
    """A stream's output of ``joint_forward``; only a stream without a final norm (the prefix) has none."""
    if hidden is None:
        raise RuntimeError("joint_forward returned no output for a stream with a final norm")
    return hidden


class LIFTPytorch(PI05Pytorch):
    """pi0.5's model plus the reactive expert, its projections and the force path."""

    def __init__(self, config: LIFTConfig, rtc_processor=None):
        with compat_pi05.variant_sizes():  # pi0.5's model at LIFT's size, LeRobot's names restored after
            super().__init__(config, rtc_processor=rtc_processor)
        self.config = config
        if not config.uses_force:
            return
        backbone = self.paligemma_with_expert
        width = self.action_in_proj.out_features
        expert_cfg = copy.deepcopy(backbone.gemma_expert.config)
        expert_cfg.vocab_size = 1  # the expert's LM head is never used; keep the copy's tiny
        backbone.reactive_expert = PiGemmaForCausalLM(config=expert_cfg)
        backbone.reactive_expert.model.embed_tokens = None
        backbone.reactive_expert.lm_head.requires_grad_(False)
        self.reactive_action_in_proj = nn.Linear(config.max_action_dim, width)
        self.reactive_action_out_proj = nn.Linear(width, config.max_action_dim)
        self.reactive_time_mlp_in = nn.Linear(width, width)
        self.reactive_time_mlp_out = nn.Linear(width, width)
        self.force_encoder = ForceEncoder(config.force_dim, config.resolved_force_hidden_dim, width)
        self.force_cross_attn = nn.ModuleDict(
            {
                str(layer): ForceCrossAttention(
                    width, width, backbone.gemma_expert.config.num_attention_heads
                )
                for layer in config.cross_attn_layer_indices()
            }
        )
        # pi0.5's mixed-precision rule (bf16 weights, fp32 norms) now covers the reactive expert too.
        backbone.to_bfloat16_for_selected_params(config.dtype)
        self.copy_base_to_reactive()

    # ----- initialisation -----------------------------------------------------------------------------
    @torch.no_grad()
    def copy_base_to_reactive(self) -> None:
        """Copy the base expert, its action in/out projections and adaRMS time MLP into the reactive ones."""
        backbone = self.paligemma_with_expert
        backbone.reactive_expert.model.load_state_dict(backbone.gemma_expert.model.state_dict())
        for name in ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out"):
            getattr(self, f"reactive_{name}").load_state_dict(getattr(self, name).state_dict())

    # ----- embeddings ---------------------------------------------------------------------------------
    def embed_reactive_suffix(self, noisy_actions: Tensor, timestep: Tensor) -> tuple[Tensor, Tensor]:
        """The reactive stream's ``embed_suffix``: its own action projection and adaRMS time condition."""
        return self.reactive_action_in_proj(noisy_actions), self.reactive_time_cond(timestep)

    def reactive_time_cond(self, timestep: Tensor) -> Tensor:
        """The reactive expert's adaRMS condition for timestep (B,), as pi0.5's ``embed_suffix``."""
        time_emb = create_sinusoidal_pos_embedding(
            timestep,
            self.reactive_action_in_proj.out_features,
            min_period=self.config.min_period,
            max_period=self.config.max_period,
            device=timestep.device,
        ).type(dtype=timestep.dtype)
        return silu(self.reactive_time_mlp_out(silu(self.reactive_time_mlp_in(time_emb))))

    def reactive_condition(self, time: float, device: torch.device) -> TimeCondition:
        """The reactive stream's condition at one denoising time, memoising its adaRMS modulations."""
        return TimeCondition(
            self.reactive_time_cond(torch.full((1,), time, dtype=torch.float32, device=device))
        )

    def _expert_dtype(self) -> torch.dtype:
        return self.paligemma_with_expert.gemma_expert.model.layers[0].self_attn.q_proj.weight.dtype

    # ----- force --------------------------------------------------------------------------------------
    def encode_force(
        self, force: Tensor, valid: Tensor, hidden: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """GRU memory for force frames (B, T, 6); vision-only samples get zero input and zero memory."""
        keep = valid[:, None, None]
        force = torch.where(keep, force, torch.zeros_like(force)) / self.config.force_scale
        memory, hidden = self.force_encoder(force, hidden)
        memory = torch.where(keep, memory, torch.zeros_like(memory))
        return memory, hidden

    def encode_frames(self, force: Tensor, valid: Tensor) -> Tensor:
        """Each frame of force (B, T, 6) encoded alone, from a zero GRU state: no memory across frames."""
        bsz, t, dim = force.shape
        memory, _ = self.encode_force(force.reshape(bsz * t, 1, dim), valid.repeat_interleave(t))
        return memory.reshape(bsz, t, -1)

    def force_memory(
        self, force: Tensor, valid: Tensor, pad: Tensor | None = None, first_index: int = 0
    ) -> ForceMemory:
        """Memory and admissibility for the chunk's reactive tokens.

        force: (B, T, 6), the chunk's frames first_index..first_index+T-1 that are known so far.
        reactive: r_i reads m_j iff j <= i - L; newest_frame: r_i reads only frame i - L, encoded alone;
        single_frame: every r_i reads the chunk's first frame.
        """
        horizon = self.config.chunk_size
        if self.config.force_mode == "single_frame":
            memory, _ = self.encode_force(force[:, :1], valid)
            allowed = valid[:, None, None].expand(-1, horizon, 1)
            return ForceMemory(memory, allowed)
        t = force.shape[1]
        latency = self.config.latency_offset
        if self.config.force_mode == "newest_frame":
            memory = self.encode_frames(force, valid)
            allowed = newest_frame_mask(horizon, first_index + t, latency, force.device)
        else:
            memory, _ = self.encode_force(force, valid)
            allowed = latency_mask(horizon, first_index + t, latency, force.device)
        allowed = allowed[None, :, first_index:] & valid[:, None, None]
        if pad is not None:
            allowed = allowed & ~pad[:, None, :]
        return ForceMemory(memory, allowed)

    def reactive_crosses(
        self, memory: ForceMemory | None, blocks: Mapping[str, nn.Module] | None = None
    ) -> list[Callable[[Tensor], Tensor] | None]:
        """Per reactive layer, its force cross attention over ``memory`` (None: no such layer).

        ``blocks``: the cross attention modules to run, by layer (default ``force_cross_attn``), e.g.
        ``force_blocks_in(dtype)``'s copies.
        """
        depth = len(self.paligemma_with_expert.reactive_expert.model.layers)
        crosses: list[Callable[[Tensor], Tensor] | None] = [None] * depth
        if memory is None:
            return crosses
        for key, module in (blocks if blocks is not None else self.force_cross_attn).items():
            block = cast(ForceCrossAttention, module)
            # Keys/values once per call, not per use: the incremental refresh reuses them across steps.
            kv = block.memory_kv(memory.memory)
            crosses[int(key)] = partial(block.attend, kv=kv, allowed=memory.allowed)
        return crosses

    @torch.no_grad()
    def force_blocks_in(self, dtype: torch.dtype) -> Mapping[str, nn.Module]:
        """The force cross attention with its projections in ``dtype``, for inference.

        The blocks themselves where they already are (float32 stays exact); otherwise copies whose
        Linear weights are cast (the norm stays float32, as pi0.5 keeps its norms). Under a bf16 expert
        this halves the bytes that each denoising step reads from the cross attention. Copies, so a
        later weight update needs a new call (the reactive runtime makes one whenever the weights change).
        """
        if all(block.q_proj.weight.dtype == dtype for block in self.force_cross_attn.values()):
            return self.force_cross_attn
        blocks = {}
        for key, block in self.force_cross_attn.items():
            block = copy.deepcopy(block)
            for proj in (block.q_proj, block.k_proj, block.v_proj, block.o_proj):
                proj.to(dtype)
            blocks[key] = block
        return blocks

    def reactive_layers(self) -> nn.ModuleList:
        """The reactive expert's decoder layers."""
        return self.paligemma_with_expert.reactive_expert.model.layers

    def expert_dtype(self) -> torch.dtype:
        """The dtype of the action experts' projections (bf16 or float32)."""
        return self._expert_dtype()

    # ----- training -----------------------------------------------------------------------------------
    def forward_lift(
        self,
        images,
        img_masks,
        tokens,
        masks,
        actions: Tensor,
        noise: Tensor,
        reactive_noise: Tensor,
        time: Tensor,
        memory: ForceMemory,
    ) -> tuple[Tensor, Tensor]:
        """Both streams' flow-matching losses (B, H, D) in one pass: independent noises, one time."""
        t = time[:, None, None]
        x_t = t * noise + (1 - t) * actions
        xr_t = t * reactive_noise + (1 - t) * actions
        u_t = noise - actions
        ur_t = reactive_noise - actions

        prefix_embs, prefix_pad, prefix_att = self.embed_prefix(images, img_masks, tokens, masks)
        base_embs, base_pad, base_att, base_cond = self.embed_suffix(x_t, time)
        react_embs, react_cond = self.embed_reactive_suffix(xr_t, time)
        dtype = self.paligemma_with_expert.paligemma.model.language_model.layers[
            0
        ].self_attn.q_proj.weight.dtype
        if dtype == torch.bfloat16:
            prefix_embs, base_embs, react_embs = (
                x.to(torch.bfloat16) for x in (prefix_embs, base_embs, react_embs)
            )

        mask, position_ids = training_mask(prefix_pad, prefix_att, base_pad, base_att, self.config.chunk_size)
        backbone = self.paligemma_with_expert
        cos, sin = rotary(backbone.paligemma.model.language_model.rotary_emb, position_ids, prefix_embs.dtype)
        depth = len(backbone.gemma_expert.model.layers)
        outs, _ = joint_forward(
            [
                backbone.paligemma.model.language_model.layers,
                backbone.gemma_expert.model.layers,
                backbone.reactive_expert.model.layers,
            ],
            [None, backbone.gemma_expert.model.norm, backbone.reactive_expert.model.norm],
            [prefix_embs, base_embs, react_embs],
            [None, base_cond, react_cond],
            cos,
            sin,
            prepare_attention_masks_4d(mask),
            crosses=[[None] * depth, [None] * depth, self.reactive_crosses(memory)],
            checkpoint=self.gradient_checkpointing_enabled and self.training,
        )
        v_t = self.action_out_proj(_normed(outs[1]).to(torch.float32))
        vr_t = self.reactive_action_out_proj(_normed(outs[2]).to(torch.float32))
        return mse_loss(u_t, v_t, reduction="none"), mse_loss(ur_t, vr_t, reduction="none")

    # ----- inference ----------------------------------------------------------------------------------
    @torch.no_grad()
    def encode_prefix(self, images, img_masks, tokens, masks) -> PrefixCache:
        """pi0.5's prefix pass (``sample_actions``), keeping the per-layer KV cache."""
        prefix_embs, prefix_pad, prefix_att = self.embed_prefix(images, img_masks, tokens, masks)
        att_2d = make_att_2d_masks(prefix_pad, prefix_att)
        position_ids = torch.cumsum(prefix_pad, dim=1) - 1
        lm = self.paligemma_with_expert.paligemma.model.language_model
        lm.config._attn_implementation = "eager"
        _, past = self.paligemma_with_expert.forward(
            attention_mask=prepare_attention_masks_4d(att_2d),
            position_ids=position_ids,
            past_key_values=None,
            inputs_embeds=[prefix_embs, None],
            use_cache=True,
        )
        return PrefixCache([(k, v) for k, v, *_ in past], prefix_pad)

    def _suffix_rotary(self, position_ids: Tensor) -> tuple[Tensor, Tensor]:
        rotary_emb = self.paligemma_with_expert.gemma_expert.model.rotary_emb
        return rotary(rotary_emb, position_ids, self._expert_dtype())

    @torch.no_grad()
    def velocity_base(
        self, prefix: PrefixCache, x_t: Tensor, time: float, collect_kv: bool = False
    ) -> tuple[Tensor, list[KV]]:
        """Base-stream velocity against the cached prefix (pi0.5's ``denoise_step``), and its per-layer KV."""
        bsz, horizon = x_t.shape[:2]
        t = torch.full((bsz,), time, dtype=torch.float32, device=x_t.device)
        embs, _, _, cond = self.embed_suffix(x_t, t)
        backbone = self.paligemma_with_expert
        cos, sin = self._suffix_rotary(suffix_positions(prefix.pad, horizon, with_reactive=False))
        outs, kvs = joint_forward(
            [backbone.gemma_expert.model.layers],
            [backbone.gemma_expert.model.norm],
            [embs.to(self._expert_dtype())],
            [cond],
            cos,
            sin,
            prepare_attention_masks_4d(suffix_mask(prefix.pad, horizon, with_reactive=False)),
            past_kvs=prefix.kvs,
            collect_kv=collect_kv,
        )
        return self.action_out_proj(_normed(outs[0]).to(torch.float32)), kvs

    @torch.no_grad()
    def velocity_joint(
        self, prefix: PrefixCache, x_t: Tensor, xr_t: Tensor, time: float, memory: ForceMemory | None
    ) -> tuple[Tensor, Tensor]:
        """Both streams' velocities against the cached prefix: the full 2H-token suffix."""
        bsz, horizon = x_t.shape[:2]
        t = torch.full((bsz,), time, dtype=torch.float32, device=x_t.device)
        base_embs, _, _, base_cond = self.embed_suffix(x_t, t)
        react_embs, react_cond = self.embed_reactive_suffix(xr_t, t)
        backbone = self.paligemma_with_expert
        dtype = self._expert_dtype()
        cos, sin = self._suffix_rotary(suffix_positions(prefix.pad, horizon))
        depth = len(backbone.gemma_expert.model.layers)
        outs, _ = joint_forward(
            [backbone.gemma_expert.model.layers, backbone.reactive_expert.model.layers],
            [backbone.gemma_expert.model.norm, backbone.reactive_expert.model.norm],
            [base_embs.to(dtype), react_embs.to(dtype)],
            [base_cond, react_cond],
            cos,
            sin,
            prepare_attention_masks_4d(suffix_mask(prefix.pad, horizon)),
            past_kvs=prefix.kvs,
            crosses=[[None] * depth, self.reactive_crosses(memory)],
        )
        return (
            self.action_out_proj(_normed(outs[0]).to(torch.float32)),
            self.reactive_action_out_proj(_normed(outs[1]).to(torch.float32)),
        )

    def reactive_token_inputs(self, prefix_pad: Tensor, index: Tensor, n_suffix: int) -> tuple[Tensor, ...]:
        """(cos, sin, additive mask) of reactive tokens ``index`` (B,) seeing the prefix and n_suffix tokens.

        The same at every denoising step: computed once per refresh, for ``velocity_reactive_token``.
        r_i takes a_i's position id; every cached token behind the prefix is visible.
        """
        cos, sin = self._suffix_rotary((torch.sum(prefix_pad, dim=-1) + index)[:, None])
        mask = torch.cat([prefix_pad, prefix_pad.new_ones(prefix_pad.shape[0], n_suffix)], dim=1)
        return cos, sin, prepare_attention_masks_4d(mask[:, None, :])

    @torch.no_grad()
    def velocity_reactive_token(
        self,
        past: list[KV],
        inputs: tuple[Tensor, ...],
        x_tok: Tensor,
        condition: TimeCondition,
        crosses: list[Callable[[Tensor], Tensor] | None],
        layers: Sequence[nn.Module] | None = None,
    ) -> tuple[Tensor, list[KV]]:
        """Velocity of one reactive token per env (its own index each), reading cached keys/values.

        past: per layer (B, kv, P + H, hd), a preallocated cache: the prefix, the H - 1 suffix tokens
        r_index sees at this denoising step (a_{index+1..}, r_0..r_{index-1}; their order is free, RoPE
        is already in the keys), then one slot that receives r_index's own key/value in place.
        inputs: ``reactive_token_inputs``; condition: ``reactive_condition`` at this step's time;
        crosses: ``reactive_crosses`` of the tokens' force memory (all reused across calls).
        layers: the reactive decoder layers to run (default ``reactive_layers()``; e.g. packed copies).
        Returns the velocity (B, 1, D) and, per layer, views of the filled slot.
        """
        cos, sin, mask = inputs
        backbone = self.paligemma_with_expert
        embs = self.reactive_action_in_proj(x_tok).to(self._expert_dtype())
        outs, kvs = joint_forward(
            [self.reactive_layers() if layers is None else layers],
            [backbone.reactive_expert.model.norm],
            [embs],
            [condition],
            cos,
            sin,
            mask,
            past_kvs=past,
            crosses=[crosses],
            collect_kv=True,
            fill_past=True,
        )
        return self.reactive_action_out_proj(_normed(outs[0]).to(torch.float32)), kvs

    @torch.no_grad()
    def velocity_reactive_stack(
        self, x_tok: Tensor, condition: TimeCondition, layer_stack: Callable[[Tensor], Tensor]
    ) -> Tensor:
        """``velocity_reactive_token`` with its layers run by ``layer_stack`` (the compiled refresh's:
        the tokens' hidden (B, 1, W) in, the last layer's out, the caches filled): the embedding, the
        final norm and the output projection around them. Returns the velocity (B, 1, D)."""
        embs = self.reactive_action_in_proj(x_tok).to(self._expert_dtype())
        norm = self.paligemma_with_expert.reactive_expert.model.norm
        hidden, _ = ada_norm(norm, layer_stack(embs), condition)
        return self.reactive_action_out_proj(_normed(hidden).to(torch.float32))

    @torch.no_grad()
    def sample_joint(
        self,
        prefix: PrefixCache,
        noise: Tensor,
        reactive_noise: Tensor,
        memory: ForceMemory | None,
        num_steps: int | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Euler integration of both streams from noise (t = 1) to actions (t = 0)."""
        num_steps = num_steps or self.config.num_inference_steps
        dt = -1.0 / num_steps
        x_t, xr_t = noise, reactive_noise
        for time in euler_times(num_steps):
            v_t, vr_t = self.velocity_joint(prefix, x_t, xr_t, time, memory)
            x_t = x_t + dt * v_t
            xr_t = xr_t + dt * vr_t
        return x_t, xr_t


class LIFTPolicy(PI05Policy):
    """LeRobot policy ``lift``: pi0.5 plus a reactive, force-injected action expert."""

    config_class = LIFTConfig
    name = "lift"
    model_class = LIFTPytorch
    _runtime: ReactiveRuntime | None = (
        None  # built on first use; a class default so pi0.5's __init__ can reset()
    )
    _noise: torch.Generator | None = None  # config.inference_seed's generator, reseeded at reset()
    _served_split: LIFTWrenchFromStateStep | None = None  # a served state that carries the wrench

    def __init__(self, config: LIFTConfig, **kwargs: Any):
        # LeRobot's make_policy passes the dataset's metadata when the policy is made from a dataset.
        check_dataset_has_force(config, kwargs.get("dataset_meta"))
        serving.install()  # where LeRobot's policy server will run it: one refreshed action per request
        super().__init__(config, **kwargs)

    # ----- loading ------------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(
        cls, pretrained_name_or_path: str | Path, *, config: LIFTConfig | None = None, **kwargs
    ):
        """Load a ``lift`` checkpoint, or graft a ``pi05`` one; missing or mismatched keys are errors."""
        policy = load_pretrained(cls, pretrained_name_or_path, config=config, **kwargs)
        check_dataset_has_force(policy.config, kwargs.get("dataset_meta"))
        return policy

    @classmethod
    def from_pi05(cls, pi05: PI05Policy | str | Path, **config_overrides: Any) -> LIFTPolicy:
        """Graft LIFT onto a pi0.5: an instance, a local checkpoint directory or a hub id."""
        return graft(cls, pi05, **config_overrides)

    # ----- runtime state ------------------------------------------------------------------------------
    def reset(self, env_indices: list[int] | None = None) -> None:
        """Clear action queues and reactive chunk state; ``env_indices`` resets only those batch entries."""
        if env_indices is None:
            super().reset()
            if self.config.inference_seed is not None:
                self._noise = torch.Generator().manual_seed(self.config.inference_seed)
        if self._runtime is not None:
            self._runtime.reset(env_indices)

    @property
    def runtime(self) -> ReactiveRuntime:
        """The runtime that ``select_action`` steps when actions refresh within the chunk."""
        if self._runtime is None:
            self._runtime = ReactiveRuntime(self)
        return self._runtime

    def drop_queued_actions(self) -> None:
        """Start a fresh chunk at the next ``select_action`` (pi0.5's queue, or the reactive chunk)."""
        super().drop_queued_actions()
        if self._runtime is not None:
            self._runtime.drop_chunk()

    def count_queued_actions(self) -> int:
        """Actions still to be served from the current chunk; 0 when the next step starts a new one.

        In reactive mode each action is computed at its own step, but from the chunk's cached prefix and
        base stream: this counts the steps left before that cache is replaced.
        """
        if self.config.refreshes_within_chunk:
            return self._runtime.queued_actions() if self._runtime is not None else 0
        return super().count_queued_actions()

    # ----- serving capabilities -----------------------------------------------------------------------
    def supports_rtc(self) -> bool:
        """Real-time chunking guides pi0.5's sampler: only the vision-only mode (``force_mode="none"``)."""
        return not self.config.uses_force

    def chunk_inference_spec(self) -> ChunkPolicySpec:
        """What ``lerobot-policy-server`` serves. ``single_frame`` and ``none``: whole chunks, as pi0.5. The modes
        that refresh within the chunk: one refreshed action executed per request (``execution_steps = 1``),
        the session keeping the cached prefix and the force memory, so each control tick's request carries
        the newest wrench and gets back ``select_action``'s action for it (:meth:`serve_step`, through
        :mod:`lerobot_lift.compat.serving`). Run its client with ``--inference.chunk_merge=append``."""
        if self.config.refreshes_within_chunk:
            return ChunkPolicySpec(
                prediction_steps=self.config.chunk_size, execution_steps=1, retains_session_state=True
            )
        return super().chunk_inference_spec()

    @property
    def serves_steps(self) -> bool:
        """Whether a chunk server asks this policy for one refreshed action per request."""
        return self.config.refreshes_within_chunk

    @torch.no_grad()
    def serve_step(self, batch: dict[str, Tensor]) -> Tensor:
        """A served request: ``select_action`` for its observation, first of a chunk (B, H, A) that repeats it.

        Only that first action is executed (``execution_steps = 1``): the next request refreshes it from the
        next wrench. The chunk is H long because LeRobot's client asks for up to its measured turnaround in
        steps of overlap (which only a chunk as long as the policy's horizon admits)."""
        action = self.select_action(batch)
        return action[:, None].expand(-1, self.config.chunk_size, -1).contiguous()

    def validate_chunk_input_features(self, features: tuple[Any, ...]) -> None:
        """LeRobot's serving contract, also admitting a served ``observation.state`` that carries the wrench as
        named components (a robot's F/T features, LeRobot's sim robot): it is split before the preprocessor
        (:meth:`served_batch`)."""
        self._served_split = None
        state = next((f for f in features if f.name == OBS_STATE), None)
        names = list(getattr(state, "names", None) or [])
        expected = self.config.input_features or {}
        carried = (
            state is not None
            and self.config.force_key in expected
            and all(f.name != self.config.force_key for f in features)
            and all(n in names for n in WRENCH_NAMES)
        )
        if carried:
            self._served_split = LIFTWrenchFromStateStep(state_names=names, force_key=self.config.force_key)
            kept = tuple(self._served_split.kept_names)
            features = (
                *(f for f in features if f.name != OBS_STATE),
                dataclasses.replace(state, shape=(len(kept),), names=kept),
                dataclasses.replace(
                    state, name=self.config.force_key, shape=(len(WRENCH_NAMES),), names=WRENCH_NAMES
                ),
            )
        super().validate_chunk_input_features(features)

    def served_batch(self, batch: dict[str, Any]) -> dict[str, Any]:
        """A served request's batch in the policy's layout: the wrench out of the state where it rides there."""
        if self._served_split is None:
            return batch
        state, wrench = self._served_split.split(batch[OBS_STATE])
        return {**batch, OBS_STATE: state, self.config.force_key: wrench}

    # ----- inference ----------------------------------------------------------------------------------
    def prefix_inputs(self, batch: Mapping[str, Any]) -> tuple[list[Tensor], list[Tensor], Tensor, Tensor]:
        """(images, image masks, prompt tokens, prompt mask): what the vision-language prefix reads."""
        images, img_masks = self._preprocess_images(batch)
        return images, img_masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]

    def unpad(self, actions: Tensor) -> Tensor:
        """Actions (..., max_action_dim) cut to the policy's action dimension."""
        return actions[..., : self.config.output_features[ACTION].shape[0]]

    def draw_noise(
        self, bsz: int, device: torch.device, noise: Tensor | None, reactive_noise: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """Both streams' initial noise; given tensors are kept, the reactive one follows ``reactive_noise``."""
        shape = (bsz, self.config.chunk_size, self.config.max_action_dim)
        if noise is None:
            noise = self.sample_inference_noise(shape, device)
        if reactive_noise is None:
            shared = self.config.reactive_noise == "shared"
            reactive_noise = noise if shared else self.sample_inference_noise(shape, device)
        return noise, reactive_noise

    def sample_inference_noise(self, shape: tuple[int, ...], device: torch.device) -> Tensor:
        """N(0, 1) noise of ``shape``: pi0.5's draw, or from ``config.inference_seed``'s generator if set."""
        if self.config.inference_seed is None:
            return self.model.sample_noise(shape, device)
        if self._noise is None:
            self._noise = torch.Generator().manual_seed(self.config.inference_seed)
        return torch.normal(0.0, 1.0, size=shape, generator=self._noise, dtype=torch.float32).to(device)

    def chunk_force_memory(self, batch: Mapping[str, Any], first_index: int = 0) -> ForceMemory:
        """Force memory for the reactive tokens from ``batch[force_key]`` (validated)."""
        force, valid, pad = force_inputs(batch, self.config, training=False)
        return self.model.force_memory(force, valid, pad, first_index)

    @torch.no_grad()
    def predict_action_chunk(
        self,
        batch: dict[str, Tensor],
        noise: Tensor | None = None,
        reactive_noise: Tensor | None = None,
        stream: str = "reactive",
        **kwargs: Any,
    ) -> Tensor:
        """A chunk of actions (B, H, action_dim).

        ``batch[config.force_key]``: (B, T, 6) with T <= H, the chunk's force frames known so far (frames
        not given are not yet available, so actions that would read them read none), or (B, 6). The mask
        ``batch[config.has_force_key]`` (B,) defaults to 1. ``stream="base"`` returns the base expert's
        chunk. With ``force_mode="none"`` this is exactly pi0.5's ``predict_action_chunk``.
        """
        if stream not in ("reactive", "base"):
            raise ValueError(f"stream must be 'reactive' or 'base', got {stream!r}")
        self.eval()
        rtc = sorted(k for k, v in kwargs.items() if v is not None)
        if rtc and self.config.uses_force:
            raise ValueError(
                f"Real-time chunking arguments {rtc} are not supported with force_mode="
                f"{self.config.force_mode!r} (supports_rtc() is False); only force_mode='none' takes them"
            )
        if not self.config.uses_force:
            if noise is None and self.config.inference_seed is not None:
                tokens = batch[OBS_LANGUAGE_TOKENS]
                shape = (tokens.shape[0], self.config.chunk_size, self.config.max_action_dim)
                noise = self.sample_inference_noise(shape, tokens.device)
            if noise is None:
                return super().predict_action_chunk(batch, **kwargs)
            return self.unpad(self.model.sample_actions(*self.prefix_inputs(batch), noise=noise, **kwargs))
        prefix = self.model.encode_prefix(*self.prefix_inputs(batch))
        bsz = prefix.pad.shape[0]
        noise, reactive_noise = self.draw_noise(bsz, prefix.pad.device, noise, reactive_noise)
        memory = self.chunk_force_memory(batch) if stream == "reactive" else None
        base, reactive = self.model.sample_joint(prefix, noise, reactive_noise, memory)
        return self.unpad(reactive if stream == "reactive" else base)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor]) -> Tensor:
        """One action per env. Reactive mode refreshes it from the newest wrench (Algorithm 1)."""
        self.eval()
        if self.config.refreshes_within_chunk:
            return self.runtime.step(batch)
        return super().select_action(batch)

    # ----- training -----------------------------------------------------------------------------------
    def forward(
        self,
        batch: dict[str, Tensor],
        reduction: str = "mean",
        noise: Tensor | None = None,
        time: Tensor | None = None,
        reactive_noise: Tensor | None = None,
    ) -> tuple[Tensor, dict[str, Any]]:
        """Base-stream plus reactive-stream flow-matching loss, from one forward pass."""
        if reduction not in ("mean", "none"):
            raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
        images, img_masks, tokens, masks = self.prefix_inputs(batch)
        actions = self.prepare_action(batch)
        bsz, device = actions.shape[0], actions.device
        if noise is None:
            noise = self.model.sample_noise(actions.shape, device)
        if time is None:
            time = self.model.sample_time(bsz, device)

        if self.config.uses_force:
            if reactive_noise is None:
                reactive_noise = self.model.sample_noise(actions.shape, device)
            force, valid, pad = force_inputs(batch, self.config, training=True)
            memory = self.model.force_memory(force, valid, pad)
            base_losses, react_losses = self.model.forward_lift(
                images, img_masks, tokens, masks, actions, noise, reactive_noise, time, memory
            )
        else:
            base_losses = self.model.forward(images, img_masks, tokens, masks, actions, noise, time)
            react_losses = None

        # As pi0.5: padded action steps past an episode's end (`action_is_pad`) are left out of both
        # streams' losses; "mean" averages over every valid step, "none" over each sample's.
        base_losses = self.unpad(base_losses)
        pad = self._action_pad(batch, base_losses)
        valid = base_losses.new_ones(base_losses.shape[:2]) if pad is None else (~pad).to(base_losses.dtype)
        per_dim = (base_losses * valid[..., None]).sum(dim=(0, 1)) / valid.sum().clamp(min=1)
        per_sample = _reduce_training_rtc_loss(base_losses, pad, reduction="none")
        mean = _reduce_training_rtc_loss(base_losses, pad, reduction="mean")
        loss_dict: dict[str, Any] = {
            "loss_per_dim": per_dim.detach().cpu().numpy().tolist(),
            "loss_base": mean.item(),
        }
        if react_losses is not None:
            react_losses = self.unpad(react_losses)
            react_mean = _reduce_training_rtc_loss(react_losses, pad, reduction="mean")
            loss_dict["loss_reactive"] = react_mean.item()
            per_sample = per_sample + _reduce_training_rtc_loss(react_losses, pad, reduction="none")
            mean = mean + react_mean
        loss_dict.update(self._per_source(batch, per_sample))
        if reduction == "none":
            loss_dict["loss"] = per_sample.mean().item()
            return per_sample, loss_dict
        loss_dict["loss"] = mean.item()
        return mean, loss_dict

    @staticmethod
    def _action_pad(batch: Mapping[str, Any], losses: Tensor) -> Tensor | None:
        """``action_is_pad`` as bool (B, H), checked against the losses, or None."""
        pad = batch.get(f"{ACTION}_is_pad")
        if pad is None:
            return None
        pad = torch.as_tensor(pad, dtype=torch.bool, device=losses.device)
        if pad.shape != losses.shape[:2]:
            raise ValueError(
                f"action_is_pad must have shape {tuple(losses.shape[:2])}, got {tuple(pad.shape)}"
            )
        return pad

    @staticmethod
    def _per_source(batch: Mapping[str, Any], per_sample: Tensor) -> dict[str, float]:
        """Mean loss of the offline (source 0) and online (source 1) samples present in the batch."""
        source = source_ids(batch, per_sample.shape[0])
        if source is None:
            return {}
        source = source.to(per_sample.device)
        out: dict[str, float] = {}
        detached = per_sample.detach()
        for name, loss_key, value in (
            ("offline", LOSS_OFFLINE, SOURCE_OFFLINE),
            ("online", LOSS_ONLINE, SOURCE_ONLINE),
        ):
            sel = source == value
            out[f"n_{name}"] = float(sel.sum().item())
            if sel.any():
                out[loss_key] = detached[sel].mean().item()
        return out

    # ----- PEFT ---------------------------------------------------------------------------------------
    def _get_default_peft_targets(self) -> dict[str, Any]:
        """LoRA on the VLM's language model and the base expert; LIFT's new modules trained in full.

        As openpi's ``gemma_2b_lora`` / ``gemma_300m_lora``: every attention and MLP projection of both
        Gemmas, plus the base expert's action and time projections (pi0.5's own LoRA targets). The SigLIP
        tower and its projector stay frozen. The reactive expert, its projections, the force GRU and the
        force cross attention have no pretrained weights worth keeping low-rank (a copy of the base expert
        and zero-initialised layers), so they go to ``modules_to_save``: fully trained and stored with the
        adapter. The pattern names whole modules (PEFT full-matches it), so ``reactive_*`` never matches.
        """
        targets = dict(super()._get_default_peft_targets() or {})
        gemmas = r"model\.paligemma_with_expert\.(paligemma\.model\.language_model|gemma_expert\.model)"
        blocks = r"layers\.\d+\.(self_attn\.(q|k|v|o)_proj|mlp\.(gate|up|down)_proj)"
        projections = r"model\.(action_in_proj|action_out_proj|time_mlp_in|time_mlp_out)"
        targets["target_modules"] = rf"({gemmas}\.{blocks}|{projections})"
        targets["modules_to_save"] = [*targets.get("modules_to_save", []), *self.lift_module_names()]
        return targets

    def lift_module_names(self) -> list[str]:
        """The modules LIFT adds over pi0.5, by name; the reactive expert's unused LM head left out."""
        if not self.config.uses_force:
            return []
        return [
            "model.paligemma_with_expert.reactive_expert.model",
            *(
                f"model.reactive_{n}"
                for n in ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out")
            ),
            "model.force_encoder",
            # One entry per block: PEFT cannot wrap a ModuleDict.
            *(f"model.force_cross_attn.{key}" for key in self.model.force_cross_attn),
        ]

    def get_optim_params(self) -> list[nn.Parameter] | list[dict[str, Any]]:
        """The trainable parameters (the reactive expert's unused LM head is frozen).

        With ``force_lr_scale`` != 1 and a force path, two groups: the rest at the optimiser's lr, the
        force path at ``optimizer_lr * force_lr_scale`` (an absolute rate, as LeRobot builds the optimiser
        from ``optimizer_lr``; its warm-up and cosine schedulers scale each group's own rate).
        """
        trainable = [(name, p) for name, p in self.named_parameters() if p.requires_grad]
        force = [p for name, p in trainable if name.startswith(FORCE_PATH_PREFIXES)]
        if self.config.force_lr_scale == 1 or not force:
            return [p for _, p in trainable]
        rest = [p for name, p in trainable if not name.startswith(FORCE_PATH_PREFIXES)]
        lr = self.config.optimizer_lr * self.config.force_lr_scale
        return [{"params": rest}, {"params": force, "lr": lr}]

    def num_lift_parameters(self) -> int:
        """Parameters LIFT adds over pi0.5 (reactive expert, its projections, GRU, cross attention)."""
        return sum(
            p.numel()
            for name, p in self.named_parameters()
            if name.startswith(LIFT_ONLY_PREFIXES) and p.requires_grad
        )


def check_dataset_has_force(config: LIFTConfig, dataset_meta: Any) -> None:
    """Refuse a dataset without a wrench for a force-using LIFT when the policy is made, not at its first step.

    A wrench under another name (``--rename_map``) is found in the policy's input features, which LeRobot
    fills from the renamed dataset features.
    """
    features = getattr(dataset_meta, "features", None)
    if not config.uses_force or features is None:
        return
    name = getattr(dataset_meta, "repo_id", "the dataset")
    if config.force_key in features:
        check_dataset_force_stats(config, dataset_meta)
        return
    if config.force_key in (config.input_features or {}):
        return
    raise ForceInputError(
        f"LIFT with force_mode={config.force_mode!r} reads a wrench '{config.force_key}', which {name} does "
        f"not have (its features: {sorted(features)}). Convert a vision-only dataset with "
        "`lift-convert-vision --repo_id=... --output_dir=...` (a zero wrench with has_force=0), or train "
        "vision-only with --policy.force_mode=none."
    )


def check_dataset_force_stats(config: LIFTConfig, dataset_meta: Any) -> None:
    """Refuse a dataset whose wrench would be normalised by other statistics than its force frames', or whose
    force mask was removed: a LeRobot edit (``lerobot-edit-dataset merge`` of a D_v and a D_f, its
    ``recompute_stats``) averages the zero placeholders in; ``remove_feature`` can drop ``has_force``. The policy
    would train on a wrench scaled wrongly, silently."""
    name = getattr(dataset_meta, "repo_id", "the dataset")
    root = getattr(dataset_meta, "root", None)
    if config.has_force_key not in dataset_meta.features:
        # Without the mask every frame counts as measured (a force-only dataset); refused where some
        # episodes hold the vision-only placeholder (the mask was removed, e.g. by remove_feature).
        placeholders = placeholder_episodes(root, config.force_key)
        if placeholders:
            raise ForceInputError(
                f"{name} has no '{config.has_force_key}', so every frame's '{config.force_key}' would count as "
                f"measured, but episodes {placeholders[:10]}{' ...' if len(placeholders) > 10 else ''} hold the "
                "vision-only zero placeholder (the mask was removed?). Restore the feature, or convert the "
                "vision-only episodes again with lift-convert-vision"
            )
        return
    if getattr(dataset_meta, "wrench_stats_from_frames", False):
        return  # stats computed from the frames themselves (lift-train's mix)
    problems = wrench_stats_differences(getattr(dataset_meta, "stats", None), root, config.force_key)
    if problems:
        raise ForceInputError(
            f"{name}: its '{config.force_key}' statistics (meta/stats.json) are not those of its force frames: "
            + "; ".join(problems)
            + ". A tool averaged the vision-only frames' zero placeholders in (lerobot-edit-dataset merge or "
            f"recompute_stats). Repair them with: python -m lerobot_lift.data.repair --root={root}"
        )
