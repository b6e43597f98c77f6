"""The force path: a causal GRU memory over the wrench and a zero-initialised cross attention.

Paper, appendix "Latency-aligned causal mask": m = Linear_{d_m}(GRU_{d_h}(F)), and reactive token r_i
reads m_j only where j <= i - L. The cross attention is a residual whose output projection starts at
zero, so at initialisation force cannot change the pretrained action.
"""

from __future__ import annotations

import torch
from lerobot.policies.pi_gemma import PiGemmaRMSNorm
from torch import Tensor, nn


class ForceEncoder(nn.Module):
    """Single-layer causal GRU over wrench frames, then a Linear to the expert width."""

    def __init__(self, force_dim: int, hidden_dim: int, out_dim: int):
        super().__init__()
        self.gru = nn.GRU(force_dim, hidden_dim, num_layers=1, batch_first=True)
        self.proj = nn.Linear(hidden_dim, out_dim)

    def forward(self, force: Tensor, hidden: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """force (B, T, force_dim) -> memory (B, T, out_dim) and the GRU state (1, B, hidden_dim).

        Passing the returned state back continues the sequence: one frame at a time gives the same
        memory as the whole chunk at once (the GRU is causal), which the reactive runtime relies on.
        """
        out, hidden = self.gru(force.to(self.proj.weight.dtype), hidden)
        return self.proj(out), hidden


def latency_mask(num_queries: int, num_memory: int, latency: int, device=None) -> Tensor:
    """Bool (num_queries, num_memory): query i may read memory j iff j <= i - latency."""
    i = torch.arange(num_queries, device=device)[:, None]
    j = torch.arange(num_memory, device=device)[None, :]
    return j <= i - latency


def newest_frame_mask(num_queries: int, num_memory: int, latency: int, device=None) -> Tensor:
    """Bool (num_queries, num_memory): query i may read memory j iff j == i - latency (no history)."""
    i = torch.arange(num_queries, device=device)[:, None]
    j = torch.arange(num_memory, device=device)[None, :]
    return j == i - latency


class ForceCrossAttention(nn.Module):
    """Residual cross attention from reactive tokens to force memory.

    ``allowed`` (B, T, M) says which memory tokens each query may read. A row with no allowed token
    (i < L, a vision-only sample, a padded frame) gets an exact zero update and zero gradient: the
    masked probabilities are multiplied by zero rather than by a -inf softmax, which would give NaN.
    """

    def __init__(self, width: int, memory_dim: int, num_heads: int, eps: float = 1e-6):
        super().__init__()
        if width % num_heads != 0:
            raise ValueError(f"width {width} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = width // num_heads
        self.norm = PiGemmaRMSNorm(width, eps=eps)
        self.q_proj = nn.Linear(width, width, bias=False)
        self.k_proj = nn.Linear(memory_dim, width, bias=False)
        self.v_proj = nn.Linear(memory_dim, width, bias=False)
        self.o_proj = nn.Linear(width, width, bias=False)
        nn.init.zeros_(self.o_proj.weight)

    def memory_kv(self, memory: Tensor) -> tuple[Tensor, Tensor]:
        """Keys and values of memory (B, M, D), (B, heads, M, head_dim): reusable while the memory is."""
        bsz, m = memory.shape[:2]
        mem = memory.to(self.k_proj.weight.dtype)
        k = self.k_proj(mem).view(bsz, m, self.num_heads, self.head_dim).transpose(1, 2)
        v = self.v_proj(mem).view(bsz, m, self.num_heads, self.head_dim).transpose(1, 2)
        return k, v

    def attend(self, hidden: Tensor, kv: tuple[Tensor, Tensor], allowed: Tensor) -> Tensor:
        """hidden (B, T, W), ``memory_kv`` output, allowed (B, T, M) bool -> hidden + update."""
        dtype = hidden.dtype
        bsz, t, _ = hidden.shape
        k, v = kv
        x, _ = self.norm(hidden.to(self.q_proj.weight.dtype))
        q = self.q_proj(x).view(bsz, t, self.num_heads, self.head_dim).transpose(1, 2)
        scores = torch.matmul(q, k.transpose(-1, -2)) * self.head_dim**-0.5
        allowed4 = allowed[:, None, :, :]
        scores = scores.masked_fill(~allowed4, torch.finfo(scores.dtype).min)
        probs = torch.softmax(scores.float(), dim=-1).to(v.dtype) * allowed4.to(v.dtype)
        out = torch.matmul(probs, v).transpose(1, 2).reshape(bsz, t, -1)
        return hidden + self.o_proj(out).to(dtype)

    def forward(self, hidden: Tensor, memory: Tensor, allowed: Tensor) -> Tensor:
        """hidden (B, T, W), memory (B, M, D), allowed (B, T, M) bool -> hidden + update."""
        return self.attend(hidden, self.memory_kv(memory), allowed)
