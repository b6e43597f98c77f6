"""The incremental refresh's reactive decoder layer as one compiled, static-shape graph (``refresh="compiled"``).

Eager, a refresh of one reactive token per env spends most of its time outside the matrix-vector
products: each layer and denoising step runs a few hundred small ops (norms, RoPE, the attention over the
cache, the force cross attention, gated residuals) whose dispatch costs more than their arithmetic at
batch 1 (``benchmarks/profile_refresh.py``). Here torch.compile traces one layer's work once and fuses it;
the same graph serves every layer and denoising step of every refresh:

- the weights are graph inputs, never constants: a checkpoint swap is read, not baked in (no freezing);
- the force memory is padded to the horizon with a mask, so its growth within a chunk changes no shape;
- the oneDNN-packed bf16 GEMVs (:mod:`~lerobot_lift.policy.packed`) are called through one custom op by
  (bank, kind, layer index tensor): the opaque packed tensors never enter the graph, and a repack after a
  weight change fills the same bank;
- the adaRMS modulations of every layer and denoising step are computed once per chunk, as tensors.

Same math as :func:`~lerobot_lift.policy.streams.joint_layer` for one stream and one new token (tested
against the eager refresh in float32).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import warnings
import weakref
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn.functional import gelu, linear
from transformers.models.gemma import modeling_gemma

from lerobot_lift.policy.streams import TimeCondition


class Kind(IntEnum):
    """The GEMVs of one reactive layer, as the custom op names them."""

    QKV = 0
    OUT = 1
    GATE_UP = 2
    DOWN = 3
    CROSS_Q = 4
    CROSS_O = 5


# Per bank (one per runtime), per kind, per layer: the packed module that runs that GEMV (None: the
# layer has no such block).
_BANKS: dict[int, dict[Kind, list[nn.Module | None]]] = {}
_bank_ids = itertools.count()


@torch.library.custom_op("lerobot_lift::packed_gemv", mutates_args=())
def packed_gemv(x: Tensor, bank: Tensor, kind: int, layer: Tensor, out_features: int) -> Tensor:
    """``x`` through the packed GEMV ``kind`` of layer ``layer`` in bank ``bank`` (0-dim int64 tensors:
    graph inputs, so that every layer and every runtime share one graph)."""
    return _BANKS[int(bank)][Kind(kind)][int(layer)](x)


@packed_gemv.register_fake
def _(x: Tensor, bank: Tensor, kind: int, layer: Tensor, out_features: int) -> Tensor:
    return x.new_empty(*x.shape[:-1], out_features)


@dataclass(frozen=True)
class LayerSpec:
    """What the traced layer takes as constants: sizes, eps, whether it runs packed GEMVs."""

    heads: int
    kv_heads: int
    head_dim: int
    scaling: float
    eps: float
    cross_heads: int
    cross_head_dim: int
    cross_eps: float
    # Output widths of the packed GEMVs by kind; None: plain linear on the weights given as inputs.
    packed_out: tuple[int, ...] | None


def _rms(x: Tensor, eps: float) -> Tensor:
    """``PiGemmaRMSNorm._norm``: float32 variance, result promoted to float32."""
    var = torch.mean(torch.square(x.float()), dim=-1, keepdim=True)
    return x * torch.rsqrt(var + eps)


def _token_attention(q: Tensor, k: Tensor, v: Tensor, mask: Tensor, scaling: float) -> Tensor:
    """:func:`~lerobot_lift.policy.streams.grouped_attention` for one query token, as reductions.

    q (B, heads, 1, hd); k, v (B, kv, S, hd); mask additive (B, 1, 1, S). Written as multiply-and-sum
    rather than matmul, so that inductor fuses it into one pass over the cache (a bf16 matmul of this
    shape takes a slow path on CPUs without bf16 instructions). Accumulated in float32 and rounded where
    the matmuls round (scores and probabilities in q's dtype), as the eager path.
    """
    bsz, heads, _, hd = q.shape
    kv_heads = k.shape[1]
    grouped = q.reshape(bsz, kv_heads, heads // kv_heads, 1, hd).float()
    scores = (grouped * k[:, :, None].float()).sum(-1).to(q.dtype) * scaling  # (B, kv, rep, S)
    probs = torch.softmax(scores + mask[:, :, None, 0], dim=-1, dtype=torch.float32).to(q.dtype)
    out = (probs[..., None].float() * v[:, :, None].float()).sum(-2)  # (B, kv, rep, hd)
    return out.to(q.dtype).reshape(bsz, heads, hd)[:, None]


def _gemv(
    spec: LayerSpec, x: Tensor, kind: Kind, ids: tuple[Tensor, Tensor], weight: Tensor | None
) -> Tensor:
    if spec.packed_out is not None:
        return packed_gemv(x, ids[0], int(kind), ids[1], spec.packed_out[kind])
    return linear(x, weight)


def layer_step(
    spec: LayerSpec,
    hidden: Tensor,
    mods: Tensor,
    past_k: Tensor,
    past_v: Tensor,
    cos: Tensor,
    sin: Tensor,
    mask: Tensor,
    ids: tuple[Tensor, Tensor],
    weights: Sequence[Tensor | None],
    cross: tuple[Tensor, Tensor, Tensor, Tensor] | None,
) -> Tensor:
    """One reactive decoder layer for one new token per env; writes its key/value into the cache's last slot.

    hidden (B, 1, W); mods (6, W) float32: 1 + scale, shift, gate of the input norm, then of the post
    norm; past_k/v (B, kv, P + H, hd), the layer's preallocated cache; cos/sin/mask from
    ``reactive_token_inputs``; ids: (bank, layer) as 0-dim tensors, for the packed GEMVs;
    weights (q, k, v, o, gate, up, down, cross q, cross o), None where packed;
    cross: (keys, values, allowed (B, 1, M), norm weight) of the force cross attention, or None.
    """
    dtype = hidden.dtype
    bsz = hidden.shape[0]
    q_w, k_w, v_w, o_w, gate_w, up_w, down_w, cq_w, co_w = weights
    normed = (_rms(hidden, spec.eps) * mods[0] + mods[1]).to(dtype)
    if spec.packed_out is not None:
        qkv = _gemv(spec, normed, Kind.QKV, ids, None)
        sizes = [spec.heads * spec.head_dim, spec.kv_heads * spec.head_dim, spec.kv_heads * spec.head_dim]
        q, k, v = qkv.split(sizes, dim=-1)
    else:
        q, k, v = linear(normed, q_w), linear(normed, k_w), linear(normed, v_w)
    q = q.view(bsz, 1, spec.heads, spec.head_dim).transpose(1, 2)
    k = k.view(bsz, 1, spec.kv_heads, spec.head_dim).transpose(1, 2)
    v = v.view(bsz, 1, spec.kv_heads, spec.head_dim).transpose(1, 2)
    q, k = modeling_gemma.apply_rotary_pos_emb(q, k, cos, sin, unsqueeze_dim=1)
    past_k[:, :, -1:] = k
    past_v[:, :, -1:] = v
    att = _token_attention(q, past_k, past_v, mask, spec.scaling).reshape(bsz, 1, -1)
    out = hidden + _gemv(spec, att.to(dtype), Kind.OUT, ids, o_w) * mods[2].to(dtype)
    if cross is not None:  # ForceCrossAttention.attend
        ck, cv, allowed, norm_w = cross
        x = (_rms(out, spec.cross_eps) * (1.0 + norm_w.float())).to(dtype)
        cq = _gemv(spec, x, Kind.CROSS_Q, ids, cq_w)
        cq = cq.view(bsz, 1, spec.cross_heads, spec.cross_head_dim).transpose(1, 2)
        scores = torch.matmul(cq, ck.transpose(-1, -2)) * spec.cross_head_dim**-0.5
        allowed4 = allowed[:, None, :, :]
        scores = scores.masked_fill(~allowed4, torch.finfo(scores.dtype).min)
        probs = torch.softmax(scores.float(), dim=-1).to(cv.dtype) * allowed4.to(cv.dtype)
        read = torch.matmul(probs, cv).transpose(1, 2).reshape(bsz, 1, -1)
        out = out + _gemv(spec, read, Kind.CROSS_O, ids, co_w).to(dtype)
    normed = (_rms(out, spec.eps) * mods[3] + mods[4]).to(dtype)
    if spec.packed_out is not None:
        gate, up = _gemv(spec, normed, Kind.GATE_UP, ids, None).chunk(2, dim=-1)
    else:
        gate, up = linear(normed, gate_w), linear(normed, up_w)
    mlp = _gemv(spec, gelu(gate, approximate="tanh") * up, Kind.DOWN, ids, down_w)
    return out + mlp * mods[5].to(dtype)


def modulations(conditions: Sequence[TimeCondition], layers: Sequence[nn.Module]) -> Tensor:
    """(N, depth, 6, W) float32: per denoising step and layer, the input and post norms' adaRMS
    (1 + scale, shift, gate), as :class:`TimeCondition` computes them."""
    steps = []
    for condition in conditions:
        per_layer = []
        for layer in layers:
            rows = []
            for norm in (layer.input_layernorm, layer.post_attention_layernorm):
                scale, shift, gate = norm.dense(condition.cond).chunk(3, dim=-1)
                rows += [1 + scale.float(), shift.float(), gate.float()]
            per_layer.append(torch.cat(rows))
        steps.append(torch.stack(per_layer))
    return torch.stack(steps)


def _check_layer(layer: nn.Module) -> None:
    """Refuse a layer whose forward is not what :func:`layer_step` reproduces."""
    from transformers.activations import GELUTanh

    act = getattr(layer.mlp, "act_fn", None)
    if type(act) is not GELUTanh:
        raise ValueError(
            f"refresh='compiled' reproduces Gemma's gelu-tanh MLP; this layer's activation is "
            f"{type(act).__name__}: use refresh='incremental'"
        )
    for norm in (layer.input_layernorm, layer.post_attention_layernorm):
        if getattr(norm, "dense", None) is None:
            raise ValueError("refresh='compiled' needs adaRMS norms (pi0.5's action expert) in every layer")
    projections = [getattr(layer.self_attn, n, None) for n in ("q_proj", "k_proj", "v_proj", "o_proj")]
    projections += [getattr(layer.mlp, n, None) for n in ("gate_proj", "up_proj", "down_proj")]
    if any(getattr(m, "bias", None) is not None for m in projections):
        raise ValueError(
            "refresh='compiled' reproduces Gemma's bias-free projections; use refresh='incremental'"
        )


class CompiledLayers:
    """The reactive layers run by one compiled :func:`layer_step`, for one runtime.

    ``update(layers, blocks)`` takes the inference copies the runtime made (packed or not) whenever the
    weights change; the compiled graph is kept (its weights are inputs, its packed GEMVs this bank's).
    """

    def __init__(self) -> None:
        self._bank = next(_bank_ids)
        weakref.finalize(self, _BANKS.pop, self._bank, None)  # safe at interpreter exit, unlike __del__
        self._compiled: Callable[..., Tensor] | None = None
        self._eager: Callable[..., Tensor] | None = None
        self._spec: LayerSpec | None = None
        self._weights: list[list[Tensor | None]] = []
        self._cross_norm: list[Tensor | None] = []
        self._cross_blocks: list[nn.Module | None] = []
        self._ids: list[tuple[Tensor, Tensor]] = []

    def release(self) -> None:
        """Drop the references to the inference copies (their memory); the compiled graph is kept."""
        _BANKS.pop(self._bank, None)
        self._weights, self._cross_norm, self._cross_blocks = [], [], []

    def update(self, layers: Sequence[nn.Module], blocks: Mapping[str, nn.Module], packed: bool) -> None:
        """Run ``layers`` with the force cross attention ``blocks`` (by layer index): their packed GEMVs
        through this bank (``packed``) or their weights as graph inputs. A new graph only for new sizes."""
        depth = len(layers)
        for layer in layers:
            _check_layer(layer)
        cross: list[nn.Module | None] = [None] * depth
        for key, block in blocks.items():
            cross[int(key)] = block
        attn = layers[0].self_attn
        any_block = next((b for b in cross if b is not None), None)
        spec = LayerSpec(
            heads=attn.config.num_attention_heads,
            kv_heads=attn.config.num_key_value_heads,
            head_dim=attn.head_dim,
            scaling=float(attn.scaling),
            eps=float(layers[0].input_layernorm.eps),
            cross_heads=any_block.num_heads if any_block is not None else 0,
            cross_head_dim=any_block.head_dim if any_block is not None else 0,
            cross_eps=float(any_block.norm.eps) if any_block is not None else 0.0,
            packed_out=None,
        )
        if packed:
            modules: dict[Kind, list[nn.Module | None]] = {
                Kind.QKV: [layer.self_attn.qkv_proj for layer in layers],
                Kind.OUT: [layer.self_attn.o_proj for layer in layers],
                Kind.GATE_UP: [layer.mlp.gate_up for layer in layers],
                Kind.DOWN: [layer.mlp.down_proj for layer in layers],
                Kind.CROSS_Q: [None if b is None else b.q_proj for b in cross],
                Kind.CROSS_O: [None if b is None else b.o_proj for b in cross],
            }
            out = (
                sum(modules[Kind.QKV][0].sizes),
                attn.o_proj.out_features,
                sum(modules[Kind.GATE_UP][0].sizes),
                layers[0].mlp.down_proj.out_features,
                any_block.q_proj.out_features if any_block is not None else 0,
                any_block.o_proj.out_features if any_block is not None else 0,
            )
            spec = dataclasses.replace(spec, packed_out=out)
            _BANKS[self._bank] = modules
            self._weights = [[None] * 9 for _ in layers]
        else:
            self._weights = [
                [
                    layer.self_attn.q_proj.weight,
                    layer.self_attn.k_proj.weight,
                    layer.self_attn.v_proj.weight,
                    layer.self_attn.o_proj.weight,
                    layer.mlp.gate_proj.weight,
                    layer.mlp.up_proj.weight,
                    layer.mlp.down_proj.weight,
                    None if b is None else b.q_proj.weight,
                    None if b is None else b.o_proj.weight,
                ]
                for layer, b in zip(layers, cross, strict=True)
            ]
        self._cross_norm = [None if b is None else b.norm.weight for b in cross]
        self._cross_blocks = cross
        if spec != self._spec:  # sizes or packing changed: a new graph (weights alone never need one)
            self._spec = spec
            # Static first; a second batch size makes the batch dimension symbolic (automatic dynamic),
            # so the graphs of all runtimes stay few, well under dynamo's recompile limit.
            self._compiled = torch.compile(functools.partial(layer_step, spec), fullgraph=True)
            self._eager = functools.partial(layer_step, spec)
        device = layers[0].self_attn.o_proj.weight.device
        self._ids = [
            (torch.tensor(self._bank, device=device), torch.tensor(li, device=device)) for li in range(depth)
        ]

    def cross_keys_values(self, memory: Tensor) -> list[tuple[Tensor, Tensor] | None]:
        """Per layer, its force cross attention's keys/values of ``memory`` (B, M, D), once per refresh."""
        return [None if b is None else b.memory_kv(memory) for b in self._cross_blocks]

    def run(
        self,
        hidden: Tensor,
        mods: Tensor,
        past_k: Tensor,
        past_v: Tensor,
        inputs: tuple[Tensor, ...],
        cross_kv: Sequence[tuple[Tensor, Tensor] | None],
        allowed: Tensor,
    ) -> Tensor:
        """All layers for one denoising step: hidden (B, 1, W), mods (depth, 6, W), past_k/v (depth, B, kv,
        P + H, hd); returns the last layer's hidden (before the final norm)."""
        cos, sin, mask = inputs
        for li, weights in enumerate(self._weights):
            kv = cross_kv[li]
            cross = None if kv is None else (kv[0], kv[1], allowed, self._cross_norm[li])
            hidden = self._step(
                hidden, mods[li], past_k[li], past_v[li], cos, sin, mask,
                self._ids[li], weights, cross,
            )  # fmt: skip
        return hidden

    def _step(self, *args: Any) -> Tensor:
        try:
            return self._compiled(*args)
        except torch._dynamo.exc.FailOnRecompileLimitHit:
            # Too many graphs in this process (dynamo's per-function limit): the same math, eager.
            warnings.warn(
                "refresh='compiled': torch.compile's recompile limit was reached; running the layer step "
                "eagerly (same results, slower)",
                RuntimeWarning,
                stacklevel=2,
            )
            self._compiled = self._eager
            return self._compiled(*args)
