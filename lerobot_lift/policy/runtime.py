"""Reactive inference (paper Algorithm 1): one vision-language prefix per chunk, an action per control step.

Per chunk start (per env): the prefix KV cache is computed once, base and reactive noise are drawn, the
force history is cleared, and -- our step beyond the paper -- the whole base stream is denoised once,
keeping its keys/values at every denoising step and layer (it never reads force or reactive tokens).

Per control step i: the newest wrench frame is appended and the causal GRU advances by one frame (the
``newest_frame`` ablation encodes it alone, from a zero state); then reactive token r_i is computed. r_i depends only on r_0..r_{i-1}, a_{i+1..} and force <= i - L, so
the ``incremental`` refresh denoises that one token across the N steps against cached prefix, base and
earlier reactive keys/values (O(1) tokens); ``naive`` re-denoises the whole 2H-token suffix against the
cached prefix (the reference). No vision-language forward happens inside a chunk.

Latency semantics: action i reads force frames <= i - L. On a robot whose refresh takes up to L control
periods, a refresh started once frame k has been read yields the action to execute at step k + L. The
``async`` execution mode does exactly that: at step k it launches the refresh of r_{k+L} in a worker
thread and executes r_k, launched L steps earlier. Both modes give the same actions (tested) while
``has_force`` is constant within the chunk; where it changes, each refresh reads it as it was when the
refresh started (step i - L in ``async``, step i in ``sync``). ``sync`` (the sim, ``lerobot-eval``)
simply computes r_i when observation i arrives.

The policy uses this module one way, as LeRobot's pi0.5 uses its RTC processor: the runtime reads the
policy through :class:`ReactivePolicy` and the types of :mod:`~lerobot_lift.policy.streams`, and never
imports the model's module.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from torch import Tensor, nn

from lerobot_lift.policy.compiled import CompiledLayers, modulations
from lerobot_lift.policy.configuration_lift import LIFTConfig
from lerobot_lift.policy.force import latency_mask
from lerobot_lift.policy.inputs import ForceInputError, force_inputs
from lerobot_lift.policy.packed import FusedGatedMLP, PackedLinear, pack_linears
from lerobot_lift.policy.streams import ForceMemory, PrefixCache, TimeCondition, euler_times


class ReactivePolicy(Protocol):
    """What the runtime needs of :class:`~lerobot_lift.policy.modeling_lift.LIFTPolicy`."""

    config: LIFTConfig
    model: nn.Module

    def prefix_inputs(self, batch: Mapping[str, Any]) -> tuple[Any, Any, Tensor, Tensor]: ...

    def draw_noise(
        self, bsz: int, device: torch.device, noise: Tensor | None, reactive_noise: Tensor | None
    ) -> tuple[Tensor, Tensor]: ...

    def unpad(self, actions: Tensor) -> Tensor: ...


@dataclass
class ChunkState:
    """Per-env state of the current chunk; dim B everywhere (for the KV tensors after (N, depth))."""

    # (depth, B, kv, P + H, hd): the prefix's keys/values, then H slots that each incremental refresh
    # fills per denoising step (the suffix tokens the new one sees, then its own): one preallocated
    # cache instead of a concatenation that copies the prefix per layer and step.
    past_k: Tensor
    past_v: Tensor
    prefix_pad: Tensor  # (B, P)
    noise: Tensor  # (B, H, D)
    reactive_noise: Tensor
    # (N, depth, B, kv, 2H, hd) at every denoising step: the base stream, then the reactive tokens
    # computed so far. r_i sees a_{i+1..H-1} and r_0..r_{i-1}: the contiguous slots i+1..i+H-1.
    suffix_k: Tensor
    suffix_v: Tensor
    force: Tensor  # (B, H, 6) frames read this chunk
    memory: Tensor  # (B, H, W) GRU memory
    hidden: Tensor  # (1, B, d_h) GRU state
    valid: Tensor  # (B,) has_force
    index: Tensor  # (B,) next control step in the chunk; -1: start a new chunk
    actions: Tensor  # (B, H, D) reactive actions computed so far

    @property
    def horizon(self) -> int:
        return self.noise.shape[1]

    @property
    def prefix_k(self) -> Tensor:  # (depth, B, kv, P, hd), a view
        return self.past_k[:, :, :, : self.prefix_pad.shape[1]]

    @property
    def prefix_v(self) -> Tensor:
        return self.past_v[:, :, :, : self.prefix_pad.shape[1]]

    @property
    def base_k(self) -> Tensor:  # (N, depth, B, kv, H, hd), a view
        return self.suffix_k[..., : self.horizon, :]

    @property
    def base_v(self) -> Tensor:
        return self.suffix_v[..., : self.horizon, :]

    @property
    def react_k(self) -> Tensor:
        return self.suffix_k[..., self.horizon :, :]

    @property
    def react_v(self) -> Tensor:
        return self.suffix_v[..., self.horizon :, :]


def _take(t: Tensor, idx: Tensor | None, dim: int = 0) -> Tensor:
    return t if idx is None else t.index_select(dim, idx)


def _batch_subset(batch: dict, idx: Tensor, bsz: int) -> dict:
    return {k: v[idx] if isinstance(v, Tensor) and v.shape[:1] == (bsz,) else v for k, v in batch.items()}


class ReactiveRuntime:
    """Steps a :class:`~lerobot_lift.policy.modeling_lift.LIFTPolicy` through its chunks."""

    def __init__(self, policy: ReactivePolicy):
        self.policy = policy
        self.config = policy.config
        self.model = policy.model
        self.state: ChunkState | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._pending: dict[int, Future] = {}
        self._chunk_conditions: list[TimeCondition] | None = None
        # (weights key, modules): the inference copies the incremental refresh runs (the force blocks in
        # the expert's dtype, the packed reactive layers). They are copies of the weights: made at a chunk
        # start (its cost hides in the prefix's), kept across chunks while the key holds (a deepcopy and
        # repack per chunk cost more than refreshes), dropped by a full reset(), which a checkpoint swap and
        # every new episode call. Packed, they hold one more copy of the reactive expert's bf16 Linear
        # weights (about 0.6 GB at gemma_300m).
        self._force_block_cache: tuple[tuple, Mapping[str, nn.Module]] | None = None
        self._layer_cache: tuple[tuple, Sequence[nn.Module]] | None = None
        # The incremental refresh runs the force cross attention in the expert's dtype (bf16 under a
        # bf16 expert: half its bytes); False keeps the trained float32 blocks.
        self.cast_force_blocks = True
        # bf16 Linear layers of the refresh run on oneDNN-packed weight copies (CPU; same outputs,
        # faster matrix-vector products); False runs them as they are.
        self.pack_linears = True
        # refresh="compiled": the compiled layer step, the inference copies it was given, and the chunk's
        # adaRMS modulations (N, depth, 6, W).
        self._compiled: CompiledLayers | None = None
        self._compiled_inputs: tuple[Any, Any] | None = None
        self._chunk_modulations: Tensor | None = None
        # Counters for tests and benchmarks.
        self.chunks_started = 0
        self.refreshes = 0

    # ----- lifecycle ----------------------------------------------------------------------------------
    def reset(self, env_indices: list[int] | None = None) -> None:
        """A new episode for every env (None: also drops the weight copies, whatever their key) or for
        ``env_indices`` only (their next step starts a chunk; the copies stay for the others)."""
        if env_indices is None:
            self.drop_weight_copies()
        self.drop_chunk(env_indices)

    def drop_weight_copies(self) -> None:
        """Drop the weights' inference copies (cast force blocks, packed layers); the next chunk start
        remakes them. For weights written where the key cannot see it (``.data``, a fused optimiser)."""
        self._drain()  # a refresh in the worker may be reading them
        self._force_block_cache = None
        self._layer_cache = None
        self._release_compiled_inputs()

    def drop_chunk(self, env_indices: list[int] | None = None) -> None:
        """Start a fresh chunk at the next step (of ``env_indices`` only, if given); the weights' inference
        copies are kept (their key is checked at the chunk start)."""
        self._drain()
        self._chunk_conditions = self._chunk_modulations = None
        if self.state is None:
            return
        if env_indices is None:
            self.state = None
            return
        self.state.index[torch.as_tensor(env_indices, dtype=torch.long)] = -1

    def __getstate__(self) -> dict[str, Any]:
        # Packed weights are opaque oneDNN tensors (no storage to copy or pickle), and an executor holds
        # threads: a copied runtime remakes both on first use.
        self._drain()
        state = dict(self.__dict__)
        state.update(
            _force_block_cache=None,
            _layer_cache=None,
            _executor=None,
            _pending={},
            _compiled=None,
            _compiled_inputs=None,
        )
        return state

    def queued_actions(self) -> int:
        """Control steps left in the current chunk (fewest over the envs); 0 when the next starts a new one."""
        if self.state is None:
            return 0
        index = self.state.index
        horizon = self.config.n_action_steps
        left = torch.where((index >= 0) & (index < horizon), horizon - index, torch.zeros_like(index))
        return int(left.min())

    def close(self) -> None:
        self._drain()
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None

    def _drain(self) -> None:
        for future in self._pending.values():
            future.result()
        self._pending.clear()

    # ----- per control step ---------------------------------------------------------------------------
    @torch.no_grad()
    def step(self, batch: dict) -> Tensor:
        """The action (B, action_dim) for this control step, from the newest wrench in ``batch``."""
        force, valid, _ = force_inputs(batch, self.config, training=False)
        if force.shape[1] != 1:
            raise ForceInputError(
                f"'{self.config.force_key}' has shape {tuple(force.shape)} at a control step; "
                f"expected the newest frame, (B, {self.config.force_dim})"
            )
        bsz = force.shape[0]
        if self.state is None or self.state.index.shape[0] != bsz:
            self._drain()
            self.state = None
        horizon = self.config.n_action_steps
        starting = None if self.state is None else (self.state.index < 0) | (self.state.index >= horizon)
        if self.state is None or bool(starting.all()):
            self._start_chunk(batch, None, bsz)
        elif bool(starting.any()):
            self._start_chunk(batch, starting.nonzero()[:, 0], bsz)

        self._append_force(force[:, 0], valid)
        if self.config.execution == "async":
            actions = self._step_async()
        else:
            actions = self._step_sync()
        self.state.index += 1
        return self.policy.unpad(actions)

    def _step_sync(self) -> Tensor:
        chunk = self.state
        if self.config.refresh != "naive":  # one pass for every env, whatever its phase
            self.refreshes += 1
            return self._refresh_incremental(chunk.index, chunk.memory, chunk.valid)
        out = torch.empty_like(chunk.noise[:, 0])
        for i in torch.unique(chunk.index).tolist():
            group = (chunk.index == i).nonzero()[:, 0]
            idx = None if group.numel() == chunk.index.numel() else group
            action = self._refresh(idx, i)
            if idx is None:
                out = action
            else:
                out[group] = action
        return out

    def _step_async(self) -> Tensor:
        chunk = self.state
        phases = torch.unique(chunk.index)
        if phases.numel() != 1:
            raise RuntimeError(
                "execution='async' needs every env at the same step of its chunk; reset them together "
                "or use execution='sync'"
            )
        k = int(phases)
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lift-refresh")
        if k == 0:  # r_0..r_{L-1} read no force: launch them as the chunk starts
            for i in range(min(self.config.latency_offset, self.config.n_action_steps)):
                self._pending[i] = self._submit(i)
        ahead = k + self.config.latency_offset
        if ahead != k and ahead < self.config.n_action_steps:
            # The refresh reading force up to frame k, for the action executed at step k + L.
            self._pending[ahead] = self._submit(ahead)
        if k not in self._pending:  # L = 0: nothing could run ahead
            return self._refresh(None, k)
        return self._pending.pop(k).result()

    def _submit(self, i: int) -> Future:
        """Refresh r_i in the worker from the force known now: the main thread moves on to later frames
        (it writes the memory in place and replaces ``valid``) while the refresh runs."""
        chunk = self.state
        return self._executor.submit(self._refresh, None, i, chunk.memory.clone(), chunk.valid.clone())

    # ----- chunk start --------------------------------------------------------------------------------
    def _start_chunk(self, batch: dict, idx: Tensor | None, bsz: int) -> None:
        """Prefix KV, noise, empty force history and the full base stream, for envs ``idx`` (None: all)."""
        self._drain()
        # Recomputed lazily: the weights may have changed between chunks.
        self._chunk_conditions = self._chunk_modulations = None
        self._check_weight_copies()
        if self.config.refresh != "naive":  # made here, not inside the chunk's first refresh
            self._reactive_layers()
            self._force_blocks()
        sub = batch if idx is None else _batch_subset(batch, idx, bsz)
        prefix = self.model.encode_prefix(*self.policy.prefix_inputs(sub))
        n = prefix.pad.shape[0]
        noise, reactive_noise = self.policy.draw_noise(n, prefix.pad.device, None, None)
        base_k, base_v = [], []
        x_t = noise
        dt = -1.0 / self.config.num_inference_steps
        for time in euler_times(self.config.num_inference_steps):
            v_t, kvs = self.model.velocity_base(prefix, x_t, time, collect_kv=True)
            base_k.append(torch.stack([k for k, _ in kvs]))
            base_v.append(torch.stack([v for _, v in kvs]))
            x_t = x_t + dt * v_t
        prefix_k = torch.stack([k for k, _ in prefix.kvs])
        prefix_v = torch.stack([v for _, v in prefix.kvs])
        base_k, base_v = torch.stack(base_k), torch.stack(base_v)
        fresh = {
            "past_k": torch.cat([prefix_k, prefix_k.new_zeros(base_k.shape[1:])], dim=3),
            "past_v": torch.cat([prefix_v, prefix_v.new_zeros(base_v.shape[1:])], dim=3),
            "prefix_pad": prefix.pad,
            "noise": noise,
            "reactive_noise": reactive_noise,
            "suffix_k": torch.cat([base_k, torch.zeros_like(base_k)], dim=4),
            "suffix_v": torch.cat([base_v, torch.zeros_like(base_v)], dim=4),
        }
        if idx is None:
            self.state = self._empty_state(fresh, bsz)
            self.chunks_started += 1
            return
        chunk = self.state
        for name, value in fresh.items():
            dim = 2 if name in ("suffix_k", "suffix_v") else 1 if name in ("past_k", "past_v") else 0
            getattr(chunk, name).index_copy_(dim, idx, value)
        for name in ("force", "memory", "actions"):
            getattr(chunk, name)[idx] = 0
        chunk.hidden[:, idx] = 0
        chunk.index[idx] = 0
        self.chunks_started += 1

    def _empty_state(self, fresh: dict, bsz: int) -> ChunkState:
        noise = fresh["noise"]
        width = self.model.action_in_proj.out_features
        hidden = self.config.resolved_force_hidden_dim
        horizon = self.config.chunk_size
        return ChunkState(
            **fresh,
            force=noise.new_zeros(bsz, horizon, self.config.force_dim),
            memory=noise.new_zeros(bsz, horizon, width),
            hidden=noise.new_zeros(1, bsz, hidden),
            valid=torch.ones(bsz, dtype=torch.bool, device=noise.device),
            index=torch.zeros(bsz, dtype=torch.long, device=noise.device),
            actions=torch.zeros_like(noise),
        )

    # ----- force --------------------------------------------------------------------------------------
    def _append_force(self, frame: Tensor, valid: Tensor) -> None:
        """One incremental GRU step per env at its own chunk index (newest_frame: from a zero state)."""
        chunk = self.state
        rows = torch.arange(frame.shape[0], device=frame.device)
        chunk.valid = valid.to(chunk.valid.device)
        chunk.force[rows, chunk.index] = frame.to(chunk.force.dtype)
        if self.config.force_mode == "newest_frame":
            memory, _ = self.model.encode_force(frame[:, None], chunk.valid)  # chunk.hidden stays zero
        else:
            memory, chunk.hidden = self.model.encode_force(frame[:, None], chunk.valid, chunk.hidden)
        chunk.memory[rows, chunk.index] = memory[:, 0]

    def _memory_for_tokens(
        self, index: Tensor, memory: Tensor, valid: Tensor, padded: bool = False
    ) -> ForceMemory | None:
        """What token index[b] of env b may read: m_0..m_index known so far, admissible where j <= index - L
        (newest_frame: the one frame index - L, gathered).

        None when no env has an admissible frame (index < L): the cross attention's update would be
        exactly zero. An env with none among others gets an all-false row, also an exact zero update.
        ``padded``: never None, and all H memory slots with the unwritten ones masked (the same update;
        one shape per chunk, for the compiled step).
        """
        latest = int(index.max())
        latency = self.config.latency_offset
        if latest < latency and not padded:
            return None
        if self.config.force_mode == "newest_frame":
            # One admissible frame per env: gather it, so keys/values are projected for it alone.
            rows = torch.arange(index.shape[0], device=index.device)
            frame = (index - latency).clamp(min=0)
            allowed = ((index >= latency) & valid)[:, None, None]
            return ForceMemory(memory[rows, frame][:, None], allowed)
        known = memory.shape[1] if padded else latest + 1
        admissible = latency_mask(known, known, latency, memory.device)[index]  # row per env
        allowed = (admissible & valid[:, None])[:, None, :]
        return ForceMemory(memory[:, :known], allowed)

    # ----- refresh ------------------------------------------------------------------------------------
    def _prefix(self, idx: Tensor | None) -> PrefixCache:
        chunk = self.state
        k, v = _take(chunk.prefix_k, idx, 1), _take(chunk.prefix_v, idx, 1)
        return PrefixCache(list(zip(k.unbind(0), v.unbind(0), strict=True)), _take(chunk.prefix_pad, idx))

    @torch.no_grad()
    def _refresh(
        self, idx: Tensor | None, i: int, memory: Tensor | None = None, valid: Tensor | None = None
    ) -> Tensor:
        """Reactive action i (B_idx, D) for envs ``idx``, by the configured refresh; ``memory`` and
        ``valid`` (default: the chunk's now) are the force it may read."""
        self.refreshes += 1
        memory = self.state.memory if memory is None else memory
        valid = self.state.valid if valid is None else valid
        if self.config.refresh == "naive":
            return self._refresh_naive(idx, i, valid)
        if idx is not None:
            raise ValueError("the incremental refresh runs every env in one pass; give idx=None")
        return self._refresh_incremental(torch.full_like(self.state.index, i), memory, valid)

    def _refresh_naive(self, idx: Tensor | None, i: int, valid: Tensor) -> Tensor:
        chunk = self.state
        mem = self.model.force_memory(_take(chunk.force, idx)[:, : i + 1], _take(valid, idx))
        _, reactive = self.model.sample_joint(
            self._prefix(idx), _take(chunk.noise, idx), _take(chunk.reactive_noise, idx), mem
        )
        action = reactive[:, i]
        self._store_action(idx, i, action)
        return action

    def _weights_key(self, module: nn.Module) -> tuple:
        """A safety net within an episode: changes with a parameter's storage, its version counter
        (``load_state_dict``, a non-fused optimiser step) or the expert's dtype. Writes through ``.data``
        or a fused optimiser leave the version alone; ``reset()`` drops the copies whatever the key."""
        return (self.model.expert_dtype(), *((p.data_ptr(), p._version) for p in module.parameters()))

    def _force_blocks_key(self) -> tuple:
        return (self.pack_linears, *self._weights_key(self.model.force_cross_attn))

    def _layers_key(self) -> tuple:
        return (self.pack_linears, *self._weights_key(self.model.reactive_layers()))

    def _check_weight_copies(self) -> None:
        """Drop the inference copies if the weights changed since they were made (once per chunk start)."""
        if self._force_block_cache is not None and self._force_block_cache[0] != self._force_blocks_key():
            self._force_block_cache = None
            self._release_compiled_inputs()
        if self._layer_cache is not None and self._layer_cache[0] != self._layers_key():
            self._layer_cache = None
            self._release_compiled_inputs()  # its weight lists may hold replaced parameters

    def _release_compiled_inputs(self) -> None:
        """Let go of the copies the compiled step was given (their memory); the next use passes new ones."""
        if self._compiled is not None:
            self._compiled.release()
        self._compiled_inputs = None

    def _force_blocks(self, cast: bool | None = None) -> Mapping[str, nn.Module] | None:
        """The force cross attention in the expert's dtype (None: as they are), cast once per weights,
        its bf16 projections packed (``pack_linears``). ``cast``: instead of ``cast_force_blocks``."""
        if not (self.cast_force_blocks if cast is None else cast):
            return None
        if self._force_block_cache is None:
            key = self._force_blocks_key()
            blocks = self.model.force_blocks_in(self.model.expert_dtype())
            if self.pack_linears:
                blocks = {name: pack_linears(block)[0] for name, block in blocks.items()}
            self._force_block_cache = (key, blocks)
        return self._force_block_cache[1]

    def _reactive_layers(self) -> Sequence[nn.Module]:
        """The reactive decoder layers the refresh runs: packed copies sharing the weights
        (``pack_linears``, bf16 on CPU), else the layers themselves."""
        if self._layer_cache is None:
            layers: Sequence[nn.Module] = self.model.reactive_layers()
            if self.pack_linears:
                layers = pack_linears(layers)[0]
            self._layer_cache = (self._layers_key(), layers)
        return self._layer_cache[1]

    def _compiled_layers(self) -> CompiledLayers:
        """The compiled layer step, given the current inference copies (packed where they all are).

        The force blocks always run in the expert's dtype here (``cast_force_blocks`` is for the eager
        refresh): the compiled step has one dtype.
        """
        layers: Sequence[nn.Module] = self._reactive_layers()
        blocks = self._force_blocks(cast=True)
        if self._compiled is None:
            self._compiled = CompiledLayers()
        inputs = (layers, blocks)
        if self._compiled_inputs is None or any(
            a is not b for a, b in zip(self._compiled_inputs, inputs, strict=True)
        ):
            packed = all(isinstance(layer.mlp, FusedGatedMLP) for layer in layers) and all(
                isinstance(b.q_proj, PackedLinear) for b in blocks.values()
            )
            # Unpacked, the originals (packed copies keep no gate_proj); PackedLinear keeps .weight.
            self._compiled.update(layers if packed else self.model.reactive_layers(), blocks, packed)
            self._compiled_inputs = inputs
        return self._compiled

    def _modulations(self, device: torch.device) -> Tensor:
        """(N, depth, 6, W): the compiled refresh's adaRMS modulations, memoised for the chunk."""
        if self._chunk_modulations is None:
            self._chunk_modulations = modulations(self._conditions(device), self.model.reactive_layers())
        return self._chunk_modulations

    def _conditions(self, device: torch.device) -> list[TimeCondition]:
        """The reactive stream's adaRMS conditions per denoising step, memoised for the chunk."""
        if self._chunk_conditions is None:
            times = euler_times(self.config.num_inference_steps)
            self._chunk_conditions = [self.model.reactive_condition(t, device) for t in times]
        return self._chunk_conditions

    def _refresh_incremental(self, index: Tensor, memory: Tensor, valid: Tensor) -> Tensor:
        """Reactive action index[b] (B, D) of every env b in one pass: the weights are read once for all.

        Per denoising step, the H - 1 suffix tokens each env's token sees are gathered into the
        preallocated cache behind the prefix (the new token's key/value lands in its last slot), and
        the new key/value is then scattered into the reactive slots: no copy of the prefix.
        """
        chunk = self.state
        horizon = chunk.horizon
        p = chunk.prefix_pad.shape[1]
        inputs = self.model.reactive_token_inputs(chunk.prefix_pad, index, horizon)
        if self.config.refresh == "compiled":
            velocity = self._compiled_velocity(index, memory, valid, inputs)
        else:
            velocity = self._eager_velocity(index, memory, valid, inputs)
        rows = torch.arange(index.shape[0], device=index.device)
        x_tok = chunk.reactive_noise[rows, index][:, None]
        depth, bsz, kv, _, hd = chunk.past_k.shape
        seen = index[:, None] + 1 + torch.arange(horizon - 1, device=index.device)  # slots i+1..i+H-1
        seen = seen[None, :, None, :, None].expand(depth, bsz, kv, horizon - 1, hd)
        own = (index + horizon)[None, :, None, None, None].expand(depth, bsz, kv, 1, hd)
        dt = -1.0 / self.config.num_inference_steps
        for step, condition in enumerate(self._conditions(x_tok.device)):
            suffix_k, suffix_v = chunk.suffix_k[step], chunk.suffix_v[step]
            chunk.past_k[:, :, :, p : p + horizon - 1] = torch.gather(suffix_k, 3, seen)
            chunk.past_v[:, :, :, p : p + horizon - 1] = torch.gather(suffix_v, 3, seen)
            v_t = velocity(step, condition, x_tok)
            suffix_k.scatter_(3, own, chunk.past_k[:, :, :, -1:])
            suffix_v.scatter_(3, own, chunk.past_v[:, :, :, -1:])
            x_tok = x_tok + dt * v_t
        action = x_tok[:, 0]
        chunk.actions[rows, index] = action
        return action

    def _eager_velocity(
        self, index: Tensor, memory: Tensor, valid: Tensor, inputs: tuple[Tensor, ...]
    ) -> Callable[[int, TimeCondition, Tensor], Tensor]:
        """Velocity of the new tokens at a denoising step, layer by layer in eager mode."""
        chunk = self.state
        # Force keys/values once per refresh, shared by the N denoising steps.
        crosses = self.model.reactive_crosses(
            self._memory_for_tokens(index, memory, valid), self._force_blocks()
        )
        past = list(zip(chunk.past_k.unbind(0), chunk.past_v.unbind(0), strict=True))
        layers = self._reactive_layers()

        def velocity(step: int, condition: TimeCondition, x_tok: Tensor) -> Tensor:
            return self.model.velocity_reactive_token(past, inputs, x_tok, condition, crosses, layers)[0]

        return velocity

    def _compiled_velocity(
        self, index: Tensor, memory: Tensor, valid: Tensor, inputs: tuple[Tensor, ...]
    ) -> Callable[[int, TimeCondition, Tensor], Tensor]:
        """The same through the compiled layer step: the force memory padded to H (one shape per chunk),
        read with an all-false mask while no frame is admissible (an exact zero update: one graph)."""
        chunk = self.state
        compiled = self._compiled_layers()
        tokens = self._memory_for_tokens(index, memory, valid, padded=True)
        assert tokens is not None
        cross_kv = compiled.cross_keys_values(tokens.memory)
        mods = self._modulations(chunk.reactive_noise.device)

        def velocity(step: int, condition: TimeCondition, x_tok: Tensor) -> Tensor:
            def stack(hidden: Tensor) -> Tensor:
                return compiled.run(
                    hidden, mods[step], chunk.past_k, chunk.past_v, inputs, cross_kv, tokens.allowed
                )

            return self.model.velocity_reactive_stack(x_tok, condition, stack)

        return velocity

    def _store_action(self, idx: Tensor | None, i: int, action: Tensor) -> None:
        if idx is None:
            self.state.actions[:, i] = action
        else:
            self.state.actions[idx, i] = action
