"""Reading and checking LIFT's extra batch inputs: the wrench, ``has_force``, padding and source.

Every problem is a :class:`ForceInputError` that names the key and the expected shape, raised before
any tensor reaches the model, so bad input never crashes deep inside torch or is silently guessed.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor

from lerobot_lift.keys import SOURCE, SOURCE_OFFLINE, SOURCE_ONLINE

# A reading beyond this (N, N m) is no sensor's: 1e36 is finite even in float32, yet squared inside the
# normaliser and the GRU it turns the loss into NaN. Real wrist F/T sensors read at most a few 10^3 N.
MAX_WRENCH = 1e6


class ForceInputError(ValueError):
    """A wrench / has_force input that LIFT cannot use."""


def _as_tensor(key: str, value: Any) -> Tensor:
    if isinstance(value, Tensor):
        return value
    try:
        return torch.as_tensor(value)
    except (TypeError, ValueError) as e:
        raise ForceInputError(f"'{key}' must be a tensor, got {type(value).__name__}") from e


def check_wrench(
    key: str, wrench: Any, force_dim: int, horizon: int, training: bool, per_step: bool
) -> Tensor:
    """Shape-check a wrench and return it as float (B, T, force_dim).

    per_step: the policy reads a frame per control step (``config.refreshes_within_chunk``), so training
    needs the chunk's H frames; otherwise it reads the chunk's first frame only.
    """
    wrench = _as_tensor(key, wrench)
    if wrench.dtype == torch.bool or wrench.is_complex():
        raise ForceInputError(f"'{key}' has dtype {wrench.dtype}; expected real numbers (float) in N and N m")
    if per_step and training:
        expected = f"(B, {horizon}, {force_dim}) (the chunk's frames t..t+H-1)"
    elif per_step:
        expected = f"(B, {force_dim}) per control step or (B, T<={horizon}, {force_dim}) for a chunk"
    else:
        expected = f"(B, {force_dim}) (the chunk's first frame)"
    if wrench.ndim not in (2, 3) or wrench.shape[-1] != force_dim:
        raise ForceInputError(f"'{key}' has shape {tuple(wrench.shape)}; expected {expected}")
    if wrench.ndim == 2:
        if per_step and training:
            raise ForceInputError(f"'{key}' has shape {tuple(wrench.shape)}; expected {expected}")
        wrench = wrench[:, None, :]
    if per_step and (wrench.shape[1] > horizon or (training and wrench.shape[1] != horizon)):
        raise ForceInputError(f"'{key}' has shape {tuple(wrench.shape)}; expected {expected}")
    if wrench.shape[1] == 0:
        # The force encoder is an RNN: zero frames would fail inside torch with no key named.
        raise ForceInputError(
            f"'{key}' has shape {tuple(wrench.shape)}: no force frames (T = 0); expected {expected}"
        )
    if not torch.is_floating_point(wrench):
        wrench = wrench.float()
    return wrench


def has_force_mask(batch: Mapping[str, Any], key: str, bsz: int, device) -> Tensor:
    """``has_force`` as bool (B,); absent means every sample carries force. Values must be 0 or 1."""
    if key not in batch:
        return torch.ones(bsz, dtype=torch.bool, device=device)
    value = _as_tensor(key, batch[key]).to(device)
    if value.ndim == 2 and value.shape[1] == 1:
        value = value[:, 0]
    if value.ndim != 1 or value.shape[0] != bsz:
        raise ForceInputError(f"'{key}' has shape {tuple(value.shape)}; expected ({bsz},) or ({bsz}, 1)")
    if value.dtype == torch.bool:
        return value
    # Not thresholded: 0.7 is no flag, and NaN would silently count as "no force".
    bad = ~((value == 0) | (value == 1))
    if bad.any():
        first = int(bad.nonzero()[0, 0])
        raise ForceInputError(
            f"'{key}' must be 0 or 1, found {value[first].item():g} in {int(bad.sum())} sample(s) "
            f"(first at sample {first})"
        )
    return value == 1


def reference_batch_size(batch: Mapping[str, Any]) -> tuple[str, int] | None:
    """The batch size the action (or, at inference, the state) gives, with the key it comes from."""
    for key in (ACTION, OBS_STATE):
        value = batch.get(key)
        if isinstance(value, Tensor) and value.ndim >= 2:
            return key, int(value.shape[0])
    return None


def force_inputs(batch: Mapping[str, Any], config, training: bool) -> tuple[Tensor, Tensor, Tensor | None]:
    """(wrench (B, T, 6), has_force (B,), is_pad (B, T) or None) from a batch, all checked."""
    key = config.force_key
    if key not in batch:
        raise ForceInputError(
            f"LIFT with force_mode={config.force_mode!r} needs '{key}' in the batch, a wrench of shape "
            f"(B, {config.chunk_size}, {config.force_dim}) for training or (B, {config.force_dim}) per "
            f"control step; the batch has keys {sorted(batch)}. Set force_mode='none' for a vision-only policy."
        )
    wrench = check_wrench(
        key, batch[key], config.force_dim, config.chunk_size, training, config.refreshes_within_chunk
    )
    bsz = wrench.shape[0]
    reference = reference_batch_size(batch)
    if reference is not None and reference[1] != bsz:
        # Checked before has_force, so that a short wrench batch is blamed, not has_force; and never
        # broadcast: one sample's force would be read by every sample.
        raise ForceInputError(
            f"'{key}' has batch size {bsz} (shape {tuple(wrench.shape)}) but '{reference[0]}' has "
            f"batch size {reference[1]}; every sample needs its own wrench"
        )
    valid = has_force_mask(batch, config.has_force_key, bsz, wrench.device)
    bad = ~torch.isfinite(wrench).all(dim=-1) & valid[:, None]
    if bad.any():
        raise ForceInputError(
            f"'{key}' has NaN or Inf in {int(bad.sum())} frame(s) of {int(valid.sum())} sample(s) with "
            f"{config.has_force_key}=1 (first at sample {int(bad.nonzero()[0, 0])}); "
            "force must be finite where it is claimed"
        )
    huge = (wrench.abs() > MAX_WRENCH).any(dim=-1) & valid[:, None]
    if huge.any():
        raise ForceInputError(
            f"'{key}' has values beyond any sensor's range (|x| > {MAX_WRENCH:g} N or N m) in "
            f"{int(huge.sum())} frame(s) (first at sample {int(huge.nonzero()[0, 0])}); they would overflow the model"
        )
    pad = batch.get(f"{key}_is_pad")
    if pad is not None and config.refreshes_within_chunk:
        pad = _as_tensor(f"{key}_is_pad", pad).to(wrench.device)
        if pad.dtype != torch.bool:
            bad = ~((pad == 0) | (pad == 1))
            if bad.any():
                raise ForceInputError(
                    f"'{key}_is_pad' must be boolean (0 or 1), found {pad[bad][0].item():g} in {int(bad.sum())} frame(s)"
                )
            pad = pad == 1
        if pad.shape != wrench.shape[:2]:
            raise ForceInputError(
                f"'{key}_is_pad' has shape {tuple(pad.shape)}; expected {tuple(wrench.shape[:2])} like '{key}'"
            )
    else:
        pad = None
    return wrench, valid, pad


def source_ids(batch: Mapping[str, Any], bsz: int) -> Tensor | None:
    """The mixed dataset's per-sample source (0 offline D_v, 1 online D_f), if the batch has it."""
    if SOURCE not in batch:
        return None
    source = _as_tensor(SOURCE, batch[SOURCE]).reshape(-1)
    if source.shape[0] != bsz:
        raise ForceInputError(f"'{SOURCE}' has shape {tuple(source.shape)}; expected ({bsz},)")
    known = (source == SOURCE_OFFLINE) | (source == SOURCE_ONLINE)
    if not known.all():  # it would be counted in neither per-source loss
        raise ForceInputError(
            f"'{SOURCE}' must be {SOURCE_OFFLINE} (D_v) or {SOURCE_ONLINE} (D_f), found "
            f"{source[~known][0].item()!r} in {int((~known).sum())} sample(s)"
        )
    return source.long()
