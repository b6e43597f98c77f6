"""Attention masks and position ids for the three streams: prefix, base actions a_i, reactive r_i.

- base tokens see the prefix and every base token, never a reactive token (pi0.5 unchanged);
- r_i sees the prefix, base tokens a_{i+1..H-1} and reactive tokens r_0..r_i (shifted causal);
- r_i takes a_i's position id.
"""

from __future__ import annotations

import torch
from lerobot.policies.common.vla_utils import make_att_2d_masks
from torch import Tensor


def reactive_rows(prefix_pad: Tensor, horizon: int) -> Tensor:
    """Bool (B, H, P + 2H): what each reactive token r_i may attend to, over [prefix | base | reactive]."""
    bsz, _ = prefix_pad.shape
    i = torch.arange(horizon, device=prefix_pad.device)
    later_base = i[None, :] > i[:, None]  # a_j with j > i
    causal = i[None, :] <= i[:, None]  # r_j with j <= i
    return torch.cat(
        [
            prefix_pad[:, None, :].expand(bsz, horizon, -1),
            later_base[None].expand(bsz, -1, -1),
            causal[None].expand(bsz, -1, -1),
        ],
        dim=2,
    )


def training_mask(
    prefix_pad: Tensor, prefix_att: Tensor, base_pad: Tensor, base_att: Tensor, horizon: int
) -> tuple[Tensor, Tensor]:
    """Bool mask (B, N, N) and position ids (B, N) for the joint pass over N = P + 2H tokens.

    The prefix and base block is built exactly as pi0.5 builds it; the reactive rows and columns are added.
    """
    pad = torch.cat([prefix_pad, base_pad], dim=1)
    att = torch.cat([prefix_att, base_att], dim=1)
    pi05_block = make_att_2d_masks(pad, att)
    position_ids = torch.cumsum(pad, dim=1) - 1
    bsz, n = pi05_block.shape[:2]
    top = torch.cat([pi05_block, pi05_block.new_zeros(bsz, n, horizon)], dim=2)
    mask = torch.cat([top, reactive_rows(prefix_pad, horizon)], dim=1)
    return mask, torch.cat([position_ids, position_ids[:, -horizon:]], dim=1)


def suffix_mask(prefix_pad: Tensor, horizon: int, with_reactive: bool = True) -> Tensor:
    """Bool mask for suffix tokens against a cached prefix: (B, T, P + T), T = H (base) or 2H (both)."""
    bsz, _ = prefix_pad.shape
    base_rows = torch.cat(
        [
            prefix_pad[:, None, :].expand(bsz, horizon, -1),
            prefix_pad.new_ones(bsz, horizon, horizon),
        ],
        dim=2,
    )
    if not with_reactive:
        return base_rows
    base_rows = torch.cat([base_rows, prefix_pad.new_zeros(bsz, horizon, horizon)], dim=2)
    return torch.cat([base_rows, reactive_rows(prefix_pad, horizon)], dim=1)


def suffix_positions(prefix_pad: Tensor, horizon: int, with_reactive: bool = True) -> Tensor:
    """Position ids of the suffix tokens after a cached prefix, as pi0.5's ``denoise_step``."""
    offsets = torch.sum(prefix_pad, dim=-1)[:, None]
    base = offsets + torch.arange(horizon, device=prefix_pad.device)[None, :]
    return torch.cat([base, base], dim=1) if with_reactive else base
