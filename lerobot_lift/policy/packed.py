"""Inference copies of a module whose bf16 ``nn.Linear`` layers run on oneDNN's prepacked weights (CPU).

At batch 1 a refresh is a chain of matrix-vector products, and ``F.linear`` on a plain bf16 weight
streams it slower than oneDNN does from its own blocked layout (the layout inductor's CPU backend packs
weights into). The packed weight is a copy, made once per weights version, for inference only (no
autograd); the outputs are those of ``F.linear`` (tested). This module is the one place that touches
torch's private ``mkldnn`` ops: ``tests/test_packed.py`` checks that they still exist with the schemas
relied on."""

from __future__ import annotations

import copy
import itertools

import torch
from torch import Tensor, nn

# The private ops used, with the schemas relied on (checked by the tests).
REORDER_SCHEMA = "mkldnn::_reorder_linear_weight(Tensor self, int? batch_size=None) -> Tensor Y"
LINEAR_SCHEMA = (
    "mkldnn::_linear_pointwise(Tensor X, Tensor W, Tensor? B, str attr, Scalar?[] scalars, str? algorithm)"
    " -> Tensor Y"
)


def available() -> bool:
    """Whether this torch build and CPU run oneDNN's packed bf16 linear."""
    ops = torch.ops.mkldnn
    try:
        return (
            torch.backends.mkldnn.is_available()
            and torch.backends.mkldnn.enabled  # a user who turned oneDNN off keeps it off
            and hasattr(ops, "_reorder_linear_weight")
            and hasattr(ops, "_linear_pointwise")
            and bool(ops._is_mkldnn_bf16_supported())
        )
    except (AttributeError, RuntimeError):
        return False


def eligible(linear: nn.Module) -> bool:
    """A plain ``nn.Linear`` with a bf16 CPU weight (float32 layers stay exact and unpacked)."""
    weight = getattr(linear, "weight", None)
    return (
        type(linear) is nn.Linear
        and weight is not None
        and weight.dtype == torch.bfloat16
        and weight.device.type == "cpu"
    )


def _inference_only() -> None:
    # The packed op has no usable backward: a gradient through it would be silently wrong.
    if torch.is_grad_enabled():
        raise RuntimeError("packed Linear layers are for inference: call them under torch.no_grad()")


class PackedLinear(nn.Module):
    """``linear``'s forward on a oneDNN-packed copy of its weight; ``weight``/``bias`` are the originals."""

    def __init__(self, linear: nn.Linear, batch_hint: int = 1):
        super().__init__()
        self.in_features, self.out_features = linear.in_features, linear.out_features
        self.weight = linear.weight  # shared: dtype checks and state_dict see the trained weight
        self.bias = linear.bias
        self._packed = torch.ops.mkldnn._reorder_linear_weight(linear.weight.detach(), batch_hint)

    def forward(self, x: Tensor) -> Tensor:
        _inference_only()
        bias = None if self.bias is None else self.bias.detach()
        return torch.ops.mkldnn._linear_pointwise(x.contiguous(), self._packed, bias, "none", [], "")


class PackedConcat(nn.Module):
    """Several bias-free Linear layers reading the same input, as one packed GEMV: one pass over the
    input and one call instead of one per layer. ``forward`` returns their outputs side by side
    (split by ``sizes``)."""

    def __init__(self, linears: list[nn.Linear]):
        super().__init__()
        if any(lin.bias is not None for lin in linears):
            raise ValueError("PackedConcat packs bias-free Linear layers only")
        self.sizes = [lin.out_features for lin in linears]
        weight = torch.cat([lin.weight.detach() for lin in linears])
        self._packed = torch.ops.mkldnn._reorder_linear_weight(weight, 1)

    def forward(self, x: Tensor) -> Tensor:
        _inference_only()
        return torch.ops.mkldnn._linear_pointwise(x.contiguous(), self._packed, None, "none", [], "")


class FusedGatedMLP(nn.Module):
    """Gemma's MLP, ``down(act(gate(x)) * up(x))``, with gate and up as one packed GEMV."""

    def __init__(self, mlp: nn.Module):
        super().__init__()
        self.gate_up = PackedConcat([mlp.gate_proj, mlp.up_proj])
        self.up_proj = mlp.up_proj  # the original, shared: dtype checks read its weight
        self.down_proj = PackedLinear(mlp.down_proj)
        self.act_fn = mlp.act_fn

    def forward(self, x: Tensor) -> Tensor:
        gate, up = self.gate_up(x).split(self.gate_up.sizes, dim=-1)
        return self.down_proj(self.act_fn(gate) * up)


def _bias_free_eligible(module: nn.Module, parts: tuple[str, ...]) -> bool:
    return all(eligible(getattr(module, p)) and getattr(module, p).bias is None for p in parts)


def _gated_mlp(module: nn.Module) -> bool:
    """Gemma's MLP exactly (its forward is what :class:`FusedGatedMLP` reproduces), in bf16."""
    from transformers.models.gemma.modeling_gemma import GemmaMLP

    return type(module) is GemmaMLP and _bias_free_eligible(module, ("gate_proj", "up_proj", "down_proj"))


def _fusable_attention(module: nn.Module) -> bool:
    """Gemma's self-attention (q, k and v read the same input), its projections bf16 and bias-free."""
    from transformers.models.gemma.modeling_gemma import GemmaAttention

    return type(module) is GemmaAttention and _bias_free_eligible(module, _QKV)


_QKV = ("q_proj", "k_proj", "v_proj")


def _pack(parent: nn.Module, fuse: bool) -> int:
    """Replace, in place and depth first, ``parent``'s eligible layers; returns the Linear layers packed."""
    count = 0
    fused_qkv = fuse and _fusable_attention(parent)
    if fused_qkv:
        parent.qkv_proj = PackedConcat([getattr(parent, p) for p in _QKV])
        count += len(_QKV)
    for name, child in list(parent.named_children()):
        if isinstance(child, PackedConcat) or (fused_qkv and name in _QKV):
            continue  # q/k/v stay the originals beside their fused copy
        if fuse and _gated_mlp(child):
            setattr(parent, name, FusedGatedMLP(child))
            count += 3
        elif eligible(child):
            setattr(parent, name, PackedLinear(child))
            count += 1
        else:
            count += _pack(child, fuse)
    return count


def pack_linears(module: nn.Module, fuse: bool = True) -> tuple[nn.Module, int]:
    """A copy of ``module`` sharing its parameters, each eligible ``nn.Linear`` replaced by a
    :class:`PackedLinear`; returns the copy and how many Linear layers were packed (0: ``module`` itself).

    ``fuse``: also Gemma's gate/up projections as one GEMV (:class:`FusedGatedMLP`), and its
    self-attention's q/k/v projections as one, stored as the attention's ``qkv_proj`` (a
    :class:`PackedConcat` that :func:`~lerobot_lift.policy.streams.joint_layer` uses when present).
    """
    if not available() or not any(eligible(m) for m in module.modules()):
        return module, 0
    shared = {id(t): t for t in itertools.chain(module.parameters(), module.buffers())}
    clone = copy.deepcopy(module, memo=shared)
    if eligible(clone):
        return PackedLinear(clone), 1
    return clone, _pack(clone, fuse)
