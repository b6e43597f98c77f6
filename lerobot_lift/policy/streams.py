"""Joint attention over any number of token streams, each with its own transformer weights.

LeRobot's ``compute_layer_complete`` (pi0.5) joins exactly two experts, hard-codes 8 heads and keeps no
KV cache. This is the same per-layer computation generalised in one place: N streams (prefix, base
expert, reactive expert), optional cached keys/values in front of the new tokens, the new tokens'
keys/values returned for caching, and an optional residual hook per stream after self-attention (the
force cross attention). With two streams and no cache it matches ``compute_layer_complete`` (tested).

It also holds what the model and its reactive runtime exchange (:class:`PrefixCache`,
:class:`ForceMemory`, :func:`euler_times`), so that the runtime needs nothing of the model's module.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from lerobot.policies.pi_gemma import _gated_residual, layernorm_forward
from torch import Tensor, nn
from transformers.models.gemma import modeling_gemma

KV = tuple[Tensor, Tensor]


def euler_times(num_steps: int) -> list[float]:
    """Flow times visited by pi0.5's Euler sampler (``euler_integrate``): 1, 1 + dt, ..., dt = -1/N."""
    dt = -1.0 / num_steps
    return [1.0 + step * dt for step in range(num_steps)]


@dataclass
class PrefixCache:
    """The vision-language prefix, computed once per chunk: per-layer keys/values and its pad mask."""

    kvs: list[KV]
    pad: Tensor  # (B, P) bool

    def select(self, index: Tensor) -> PrefixCache:
        return PrefixCache([(k[index], v[index]) for k, v in self.kvs], self.pad[index])


@dataclass
class ForceMemory:
    """Encoded force tokens (B, M, W) and which of them each reactive token may read (B, H, M)."""

    memory: Tensor
    allowed: Tensor


class TimeCondition:
    """A stream's adaRMS condition for one denoising time, with each norm's modulation memoised.

    Every token of a stream shares the time, so ``norm.dense(cond)`` is the same for all the reactive
    refreshes of a chunk at a given denoising step; the incremental refresh computes it once per chunk
    instead of once per refresh (the adaRMS denses are about a quarter of gemma_300m's weights). The
    batch rows of ``cond`` must be equal (one time for the batch). Same math as
    ``PiGemmaRMSNorm.forward`` with the modulation given.
    """

    def __init__(self, cond: Tensor):
        self.cond = cond[:1]
        self._modulation: dict[tuple[nn.Module, torch.dtype], tuple[Tensor, Tensor, Tensor]] = {}

    def __call__(self, norm: nn.Module, x: Tensor) -> tuple[Tensor, Tensor | None]:
        if getattr(norm, "dense", None) is None:
            return layernorm_forward(norm, x)
        memo = self._modulation.get((norm, x.dtype))
        if memo is None:
            # (1, W) rows, broadcast over batch and tokens; kept in the dtypes the norm uses them in.
            scale, shift, gate = norm.dense(self.cond).chunk(3, dim=-1)
            memo = self._modulation[(norm, x.dtype)] = (1 + scale.float(), shift.float(), gate.to(x.dtype))
        scale, shift, gate = memo
        normed = norm._norm(x) * scale + shift
        return normed.to(x.dtype), gate


def ada_norm(norm: nn.Module, x: Tensor, cond: Tensor | TimeCondition | None) -> tuple[Tensor, Tensor | None]:
    """pi0.5's ``layernorm_forward``, or the memoised modulation of a ``TimeCondition``."""
    if isinstance(cond, TimeCondition):
        return cond(norm, x)
    return layernorm_forward(norm, x, cond)


@dataclass
class Stream:
    """One stream's tokens in a layer: hidden (B, T, W), its decoder layer and adaRMS condition."""

    hidden: Tensor
    layer: nn.Module
    cond: Tensor | TimeCondition | None = None
    # Residual applied after the self-attention residual, e.g. the force cross attention.
    cross: Callable[[Tensor], Tensor] | None = None


def rotary(rotary_emb: nn.Module, position_ids: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """cos/sin for ``position_ids`` (B, T), in ``dtype``."""
    dummy = torch.zeros(1, dtype=dtype, device=position_ids.device)
    return rotary_emb(dummy, position_ids)


def grouped_attention(q: Tensor, k: Tensor, v: Tensor, attention_mask: Tensor, scaling: float) -> Tensor:
    """Gemma's eager attention (float32 softmax, no dropout) without materialising repeated keys/values.

    q (B, H, T, hd); k, v (B, H_kv, S, hd); attention_mask additive (B, 1, T, S). Returns (B, T, H, hd).
    ``eager_attention_forward`` copies k and v ``H / H_kv`` times (``repeat_kv``); with pi0.5's single KV
    head and a few query tokens against a long cached prefix, those copies cost more than the attention
    itself. Grouping the query heads that share a KV head is the same arithmetic (tested against it).
    """
    bsz, heads, t, hd = q.shape
    kv_heads = k.shape[1]
    rep = heads // kv_heads
    grouped = q.reshape(bsz, kv_heads, rep * t, hd)
    if rep * t < k.shape[2]:
        # Few queries against a long cache (a refresh): (k q^T)^T leaves the keys in place, where q k^T
        # makes the matmul copy the transposed keys (the whole cache) at every layer and step.
        scores = torch.matmul(k, grouped.transpose(2, 3)).transpose(2, 3) * scaling
    else:
        scores = torch.matmul(grouped, k.transpose(2, 3)) * scaling
    scores = scores.view(bsz, kv_heads, rep, t, -1) + attention_mask[:, :, None]
    probs = torch.softmax(scores, dim=-1, dtype=torch.float32).to(q.dtype)
    out = torch.matmul(probs.view(bsz, kv_heads, rep * t, -1), v)
    return out.view(bsz, heads, t, hd).transpose(1, 2).contiguous()


def joint_layer(
    streams: Sequence[Stream],
    cos: Tensor,
    sin: Tensor,
    attention_mask: Tensor,
    past_kv: KV | None = None,
    fill_past: bool = False,
) -> tuple[list[Tensor], KV]:
    """One decoder layer over the concatenated streams.

    attention_mask is additive, (B, 1, T_new, T_past + T_new). Returns each stream's output and the
    new tokens' (keys, values), post-RoPE, shaped (B, kv_heads, T_new, head_dim). With ``fill_past``,
    past_kv is a preallocated cache whose last T_new slots receive the new keys/values in place (then
    returned as views of it), instead of a concatenation that copies the whole cache per layer.
    """
    queries, keys, values, gates = [], [], [], []
    for s in streams:
        hidden, gate = ada_norm(s.layer.input_layernorm, s.hidden, s.cond)
        gates.append(gate)
        attn = s.layer.self_attn
        shape = (*hidden.shape[:-1], -1, attn.head_dim)
        fused = getattr(attn, "qkv_proj", None)  # inference copies: q/k/v as one GEMV (policy/packed.py)
        if fused is not None:
            q_s, k_s, v_s = fused(hidden).split(fused.sizes, dim=-1)
        else:
            q_s, k_s, v_s = attn.q_proj(hidden), attn.k_proj(hidden), attn.v_proj(hidden)
        queries.append(q_s.view(shape).transpose(1, 2))
        keys.append(k_s.view(shape).transpose(1, 2))
        values.append(v_s.view(shape).transpose(1, 2))
    # One stream (a cached decode) needs no concatenation: cat would copy each tensor once more.
    q = queries[0] if len(queries) == 1 else torch.cat(queries, dim=2)
    k = keys[0] if len(keys) == 1 else torch.cat(keys, dim=2)
    v = values[0] if len(values) == 1 else torch.cat(values, dim=2)
    q, k = modeling_gemma.apply_rotary_pos_emb(q, k, cos, sin, unsqueeze_dim=1)
    new_kv = (k, v)
    if past_kv is not None and fill_past:
        t = k.shape[2]
        past_kv[0][:, :, -t:] = k
        past_kv[1][:, :, -t:] = v
        new_kv = (past_kv[0][:, :, -t:], past_kv[1][:, :, -t:])
        k, v = past_kv
    elif past_kv is not None:
        k = torch.cat([past_kv[0].to(k.dtype), k], dim=2)
        v = torch.cat([past_kv[1].to(v.dtype), v], dim=2)

    att = grouped_attention(q, k, v, attention_mask, streams[0].layer.self_attn.scaling)
    att = att.reshape(att.shape[0], att.shape[1], -1)

    outputs = []
    start = 0
    for s, gate in zip(streams, gates, strict=True):
        end = start + s.hidden.shape[1]
        layer = s.layer
        out = att[:, start:end]
        if out.dtype != layer.self_attn.o_proj.weight.dtype:
            out = out.to(layer.self_attn.o_proj.weight.dtype)
        out = _gated_residual(s.hidden, layer.self_attn.o_proj(out), gate)
        if s.cross is not None:
            out = s.cross(out)
        normed, gate2 = ada_norm(layer.post_attention_layernorm, out, s.cond)
        if layer.mlp.up_proj.weight.dtype == torch.bfloat16:
            normed = normed.to(torch.bfloat16)
        outputs.append(_gated_residual(out, layer.mlp(normed), gate2))
        start = end
    return outputs, new_kv


def joint_forward(
    layer_stacks: Sequence[Sequence[nn.Module]],
    final_norms: Sequence[nn.Module | None],
    hiddens: Sequence[Tensor],
    conds: Sequence[Tensor | TimeCondition | None],
    cos: Tensor,
    sin: Tensor,
    attention_mask: Tensor,
    past_kvs: Sequence[KV] | None = None,
    crosses: Sequence[Sequence[Callable[[Tensor], Tensor] | None]] | None = None,
    collect_kv: bool = False,
    checkpoint: bool = False,
    fill_past: bool = False,
) -> tuple[list[Tensor | None], list[KV]]:
    """All layers over the streams, then each stream's final norm (``None`` skips a stream's norm).

    ``crosses[s][l]`` is stream s's residual hook at layer l. Returns the normed outputs and, when
    ``collect_kv``, the new tokens' (keys, values) per layer. ``fill_past``: see :func:`joint_layer`.
    """
    hiddens = list(hiddens)
    kvs: list[KV] = []
    for li, layers in enumerate(zip(*layer_stacks, strict=True)):

        def run(*hs, li=li, layers=layers):
            streams = [
                Stream(h, layer, cond, crosses[si][li] if crosses is not None else None)
                for si, (h, layer, cond) in enumerate(zip(hs, layers, conds, strict=True))
            ]
            past = past_kvs[li] if past_kvs is not None else None
            outs, kv = joint_layer(streams, cos, sin, attention_mask, past, fill_past)
            return (*outs, *kv)

        if checkpoint and torch.is_grad_enabled():
            result = torch.utils.checkpoint.checkpoint(run, *hiddens, use_reentrant=False)
        else:
            result = run(*hiddens)
        hiddens = list(result[: len(hiddens)])
        if collect_kv:
            kvs.append((result[-2], result[-1]))
    outputs: list[Tensor | None] = []
    for h, norm, cond in zip(hiddens, final_norms, conds, strict=True):
        outputs.append(None if norm is None else ada_norm(norm, h, cond)[0])
    return outputs, kvs
