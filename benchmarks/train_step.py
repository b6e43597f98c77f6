"""Training cost of ``lift`` against ``pi05``: step time, added parameters, peak memory. Not a test.

    python benchmarks/train_step.py                 # tiny training step + real-shape forward-only figure
    python benchmarks/train_step.py --layers 4      # real widths with 4 layers each (stated as such)
    python benchmarks/train_step.py --skip-real

Same size, same batch, side by side in one run. The tiny size trains (forward + backward + AdamW step);
at pi0.5's real shapes (gemma_2b + gemma_300m, 224px, H = 10) this 2-core CPU gives a forward-only,
no-grad figure. Parameter counts at full size come from models built on the meta device (no memory).
Step memory: weights + gradients + AdamW state + the activations autograd saves for backward (counted
exactly with saved-tensor hooks), measured at the tiny size: at the real shapes a training step does not
fit this 24 GB machine. At full size the same sum is an estimate for full fine-tuning and for LeRobot's
PEFT with LIFT's defaults (``--peft.*``): parameters, their dtypes and which ones train come from the
models built (and wrapped) on the meta device; the activations are the tensors autograd saves during one
forward pass with meta tensors (shapes only), which at the tiny size gives exactly the measured count.
"""

from __future__ import annotations

import argparse
import gc
import sys
from pathlib import Path
from typing import Any
from unittest import mock

import torch
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (
    depth_variants,
    device_name,
    interleaved_times,
    median_time,
    print_table,
    save_results,
    setup_threads,
)

from lerobot_lift import LIFTConfig, LIFTPolicy
from lerobot_lift.keys import OBS_WRENCH
from lerobot_lift.policy.tiny import TINY_SETTINGS, random_batch, tiny_features


def _kwargs(real: bool, layers: int | None, device: str) -> dict[str, Any]:
    if not real:
        inputs, outputs = tiny_features()
        return {
            **TINY_SETTINGS,
            "chunk_size": 10,
            "n_action_steps": 10,
            "device": device,
            "input_features": inputs,
            "output_features": outputs,
        }
    inputs, outputs = tiny_features(image_size=224)
    return {
        **depth_variants(layers),
        "dtype": torch.bfloat16,
        "device": device,
        "image_resolution": (224, 224),
        "chunk_size": 10,
        "n_action_steps": 10,
        "tokenizer_max_length": 200,
        "input_features": inputs,
        "output_features": outputs,
    }


def _build(kind: str, kwargs: dict[str, Any]):
    from lerobot.policies.pi05 import PI05Config, PI05Policy

    if kind == "lift":
        return LIFTPolicy(LIFTConfig(**kwargs))
    pi05_kwargs = {k: v for k, v in kwargs.items() if k != "custom_variants"}
    pi05_kwargs["input_features"] = {k: v for k, v in kwargs["input_features"].items() if k != OBS_WRENCH}
    from lerobot_lift.compat.pi05 import variant_sizes

    with variant_sizes():  # pi0.5 at the dummy (or a cut-depth) size
        return PI05Policy(PI05Config(**pi05_kwargs))


def _batch(policy, bsz: int, device: str) -> dict:
    b = random_batch(policy.config, batch_size=bsz, prompt_len=policy.config.tokenizer_max_length // 2)
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in b.items()}


def _train_step_fn(kind: str, kwargs: dict[str, Any], bsz: int):
    torch.manual_seed(0)
    policy = _build(kind, kwargs).train()
    batch = _batch(policy, bsz, kwargs["device"])
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)

    def step():
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def _forward_fn(kind: str, kwargs: dict[str, Any], bsz: int):
    torch.manual_seed(0)
    policy = _build(kind, kwargs).eval()
    batch = _batch(policy, bsz, kwargs["device"])

    def forward():
        with torch.no_grad():
            policy.forward(batch)

    return forward


def param_counts(kwargs: dict[str, Any]) -> dict[str, int]:
    # Meta tensors have no data to move: the policies' .to(device / dtype) calls become no-ops here.
    with torch.device("meta"), mock.patch.object(torch.nn.Module, "to", lambda self, *a, **k: self):
        pi05 = _build("pi05", {**kwargs, "device": "cpu"})
        lift = _build("lift", {**kwargs, "device": "cpu"})
    n_pi05 = sum(p.numel() for p in pi05.parameters())
    return {
        "pi05": n_pi05,
        "lift": sum(p.numel() for p in lift.parameters()),
        "lift_added": lift.num_lift_parameters(),
    }


def step_memory(kind: str, kwargs: dict[str, Any], bsz: int) -> dict[str, int]:
    """Bytes a training step holds at its peak: weights, gradients, AdamW state, activations saved for backward.

    Activations are counted exactly with autograd's saved-tensor hooks (unique storages other than the
    parameters', which autograd saves for the weight gradients but which are already counted), which on a CPU
    is more telling than process RSS (dominated by the libraries at this size).
    """
    torch.manual_seed(0)
    policy = _build(kind, kwargs).train()
    batch = _batch(policy, bsz, kwargs["device"])
    seen: dict[int, int] = {}
    weights_at = {p.untyped_storage().data_ptr() for p in policy.parameters()}  # counted as weights

    def pack(t: torch.Tensor):
        storage = t.untyped_storage()
        if storage.data_ptr() not in weights_at:
            seen.setdefault(storage.data_ptr(), storage.nbytes())
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        policy.forward(batch)  # what backward needs is saved here; gradients are sized from the parameters
    trainable = [p for p in policy.parameters() if p.requires_grad]
    weights = sum(p.numel() * p.element_size() for p in policy.parameters())
    grads = sum(p.numel() * p.element_size() for p in trainable)
    return {
        "weights": weights,
        "grads": grads,
        "adamw_state": 2 * grads,
        "activations": sum(seen.values()),
        "total": weights + 3 * grads + sum(seen.values()),
    }


_ORIGINAL_TO = torch.nn.Module.to


def _dtype_only_to(self: torch.nn.Module, *args, **kwargs) -> torch.nn.Module:
    """``Module.to`` keeping only the dtype: meta tensors cannot move devices, but pi0.5's mixed precision
    (bf16 weights, some float32) must still apply for the byte counts to be right."""
    _, dtype, _, _ = torch._C._nn._parse_to(*args, **kwargs)
    return _ORIGINAL_TO(self, dtype) if dtype is not None else self


def _meta_policy(kind: str, kwargs: dict[str, Any], peft: bool):
    with torch.device("meta"), mock.patch.object(torch.nn.Module, "to", _dtype_only_to):
        policy = _build(kind, {**kwargs, "device": "cpu"})
        if peft:
            policy.config.pretrained_path = "lerobot/pi05_base"  # PEFT wants a base; nothing is loaded
            policy = policy.wrap_with_peft(peft_cli_overrides={})  # LeRobot's --peft defaults (r = 16)
    return policy


def saved_activation_bytes(policy, bsz: int) -> int:
    """Bytes of the tensors autograd saves for backward in one training forward pass (parameters excluded).

    Calls the model's loss pass directly (``policy.forward`` reads scalars with ``.item()``, which meta
    tensors do not have); works alike on real and on meta tensors (storages told apart by their handle).
    """
    inner = policy.get_base_model() if hasattr(policy, "get_base_model") else policy
    inner.train()
    device = next(inner.parameters()).device
    batch = _batch(inner, bsz, "cpu")
    batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
    weights = {p.untyped_storage()._cdata for p in inner.parameters()}
    seen: dict[int, int] = {}
    alive = []  # a freed storage's handle could be reused by a later one and be counted once

    def pack(t: torch.Tensor):
        storage = t.untyped_storage()
        if storage._cdata not in weights and storage._cdata not in seen:
            seen[storage._cdata] = storage.nbytes()
            alive.append(storage)
        return t

    with torch.device(device), torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        images, img_masks = inner._preprocess_images(batch)
        tokens, masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        actions = inner.prepare_action(batch)
        noise, time = torch.randn_like(actions), torch.rand(bsz)
        if isinstance(inner, LIFTPolicy):
            force = batch[inner.config.force_key]
            memory = inner.model.force_memory(force, torch.ones(bsz, dtype=torch.bool), None)
            inner.model.forward_lift(
                images, img_masks, tokens, masks, actions, noise, torch.randn_like(actions), time, memory
            )
        else:
            inner.model.forward(images, img_masks, tokens, masks, actions, noise, time)
    return sum(seen.values())


def training_memory(policy, activations: int) -> dict[str, int]:
    """Weights (all), gradients and AdamW's two moments (trainable ones, in their dtype) and activations."""
    params = list(policy.parameters())
    trainable = [p for p in params if p.requires_grad]
    grads = sum(p.numel() * p.element_size() for p in trainable)
    weights = sum(p.numel() * p.element_size() for p in params)
    return {
        "trainable_params": sum(p.numel() for p in trainable),
        "total_params": sum(p.numel() for p in params),
        "weights": weights,
        "grads": grads,
        "adamw_state": 2 * grads,
        "activations": activations,
        "total": weights + 3 * grads + activations,
    }


def full_size_memory(kwargs: dict[str, Any], bsz: int) -> dict[str, dict[str, int]]:
    """The estimate for lift, full fine-tuning and default PEFT, at pi0.5's real shapes and depth."""
    out = {}
    for name, peft in (("full", False), ("peft", True)):
        policy = _meta_policy("lift", kwargs, peft)
        out[name] = training_memory(policy, saved_activation_bytes(policy, bsz))
        out[name]["activations_per_extra_sample"] = (
            saved_activation_bytes(policy, bsz + 1) - out[name]["activations"]
        )
    return out


def _return_freed_memory() -> None:
    """Have glibc give freed blocks of 64 KiB and more back to the OS from here on.

    The full-size models are built in float32 and cast to bf16 (PI05Policy's own path), one after the
    other; with glibc's default thresholds the first model's freed heap can stay mapped, and a run here was
    killed for memory. Set only before the real shapes, so that the tiny timings are unaffected.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if name is None or sys.platform != "linux":
        return
    libc = ctypes.CDLL(name)
    m_trim_threshold, m_mmap_threshold = -1, -3
    libc.mallopt(m_mmap_threshold, 64 * 1024)
    libc.mallopt(m_trim_threshold, 0)


def memory_section(bsz: int) -> dict[str, Any]:
    """Full-size estimate for full fine-tuning vs default PEFT, after checking the activation count's method
    at the tiny size, where the meta-device count must match the count on real tensors (within 1%: two
    small storages differ in size between the two, 128 B real vs 2 KiB meta)."""
    tiny = _kwargs(False, None, "cpu")
    torch.manual_seed(0)
    measured = saved_activation_bytes(_build("lift", tiny), bsz)
    on_meta = saved_activation_bytes(_meta_policy("lift", tiny, peft=False), bsz)
    if abs(on_meta - measured) > 0.01 * measured:
        raise RuntimeError(f"meta-device activation count {on_meta} B differs from the measured {measured} B")
    est = full_size_memory(_kwargs(True, None, "cpu"), bsz)
    gib = 2**30

    def rows(m: dict[str, int]) -> list[str]:
        return [
            f"{m['trainable_params'] / 1e6:,.1f} M of {m['total_params'] / 1e9:.3f} B",
            f"{m['weights'] / gib:.2f} GiB",
            f"{m['grads'] / gib:.2f} GiB",
            f"{m['adamw_state'] / gib:.2f} GiB",
            f"{m['activations'] / gib:.2f} GiB (+{m['activations_per_extra_sample'] / gib:.2f} per sample)",
            f"{m['total'] / gib:.2f} GiB",
        ]

    labels = [
        "trainable parameters",
        "weights",
        "gradients",
        "AdamW state (2 moments)",
        "activations",
        "total",
    ]
    full, peft = rows(est["full"]), rows(est["peft"])
    print_table(
        f"lift at full size (gemma_2b + gemma_300m, 224 px, H = 10, bf16 as LeRobot's pi0.5), training memory "
        f"estimate, batch {bsz}, no gradient checkpointing",
        [
            (label, f"full fine-tuning {f:>28}  |  PEFT defaults {p}")
            for label, f, p in zip(labels, full, peft)
        ],
    )
    print(
        "  activations: tensors autograd saves in one forward pass at these shapes, counted on meta tensors "
        f"(at the tiny size {on_meta:,} B against {measured:,} B on real ones); CUDA workspace, temporaries "
        "and the allocator's fragmentation come on top"
    )
    return {"batch_size": bsz, "tiny_activations_measured": measured, "tiny_activations_meta": on_meta, **est}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--layers", type=int, default=None)
    parser.add_argument("--skip-real", action="store_true")
    parser.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: lerobot_lift.threads' rule)"
    )
    parser.add_argument(
        "--memory-only",
        action="store_true",
        help="only the full-size training memory estimate (meta device, seconds; train_step_memory.json)",
    )
    parser.add_argument("--memory-batch-size", type=int, default=1)
    args = parser.parse_args()
    setup_threads(args.threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    memory = memory_section(args.memory_batch_size)
    if args.memory_only:
        print(f"\nsaved {save_results('train_step_memory', memory)}")
        return
    tiny = _kwargs(False, None, device)
    res: dict[str, Any] = {"device": device_name(), "batch_size": args.batch_size, "full_size_memory": memory}
    steps = {kind: _train_step_fn(kind, tiny, args.batch_size) for kind in ("pi05", "lift")}
    times = interleaved_times(steps, args.repeats)
    t_pi05, t_lift = times["pi05"], times["lift"]
    params = param_counts(tiny)
    mem = {kind: step_memory(kind, tiny, args.batch_size) for kind in ("pi05", "lift")}
    res["tiny"] = {
        "pi05_step_s": t_pi05,
        "lift_step_s": t_lift,
        "ratio": t_lift / t_pi05,
        "params": params,
        "step_bytes": mem,
    }
    print_table(
        f"tiny (dummy) training step, batch {args.batch_size}, {res['device']}",
        [
            ("pi05 step", f"{t_pi05 * 1e3:.1f} ms"),
            ("lift step", f"{t_lift * 1e3:.1f} ms"),
            ("ratio lift / pi05 (goal <= 1.5)", f"{t_lift / t_pi05:.2f} x"),
            (
                "params pi05 / lift / added",
                f"{params['pi05']:,} / {params['lift']:,} / {params['lift_added']:,}",
            ),
            (
                "step memory pi05 / lift",
                f"{mem['pi05']['total'] / 2**20:.1f} MiB / {mem['lift']['total'] / 2**20:.1f} MiB",
            ),
            (
                "  of which activations",
                f"{mem['pi05']['activations'] / 2**20:.1f} MiB / {mem['lift']['activations'] / 2**20:.1f} MiB",
            ),
        ],
    )
    if not args.skip_real:
        _return_freed_memory()
        real = _kwargs(True, args.layers, device)
        params = param_counts(_kwargs(True, None, device))  # full depth, on the meta device
        label = f"real shapes, forward only, batch 1, bf16, {args.layers or 18} layers"
        # One model at a time at this size (about 8 GB each in bf16).
        f_pi05 = median_time(_forward_fn("pi05", real, 1), 3)
        gc.collect()
        f_lift = median_time(_forward_fn("lift", real, 1), 3)
        res["real"] = {
            "label": label,
            "pi05_forward_s": f_pi05,
            "lift_forward_s": f_lift,
            "ratio": f_lift / f_pi05,
            "params_full_depth": params,
        }
        print_table(
            label + f", {res['device']}",
            [
                ("pi05 forward (loss)", f"{f_pi05:.2f} s"),
                ("lift forward (both losses)", f"{f_lift:.2f} s"),
                ("ratio lift / pi05 (goal <= 1.5)", f"{f_lift / f_pi05:.2f} x"),
                (
                    "params at full depth pi05 / lift",
                    f"{params['pi05'] / 1e9:.3f} B / {params['lift'] / 1e9:.3f} B",
                ),
                (
                    "added by LIFT",
                    f"{params['lift_added'] / 1e6:.1f} M ({params['lift_added'] / params['pi05']:.1%})",
                ),
            ],
        )
    print(f"\nsaved {save_results('train_step', res)}")


if __name__ == "__main__":
    main()
