"""Training cost of ``lift`` against ``pi05``: step time, added parameters, peak memory. Not a test.

    python benchmarks/train_step.py                 # tiny training step + real-shape forward-only figure
    python benchmarks/train_step.py --layers 4      # real widths with 4 layers each (stated as such)
    python benchmarks/train_step.py --skip-real

Same size, same batch, side by side in one run. The tiny size trains (forward + backward + AdamW step);
at pi0.5's real shapes (gemma_2b + gemma_300m, 224px, H = 10) this 2-core CPU gives a forward-only,
no-grad figure. Parameter counts at full size come from models built on the meta device (no memory).
Step memory: weights + gradients + AdamW state + the activations autograd saves for backward (counted
exactly with saved-tensor hooks), at the tiny size only: at the real shapes a training step does not fit
this 24 GB machine.
"""

from __future__ import annotations

import argparse
import gc
import sys
from pathlib import Path
from typing import Any
from unittest import mock

import torch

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
    pi05_kwargs["input_features"] = {
        k: v for k, v in kwargs["input_features"].items() if k != "observation.wrench"
    }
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


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--layers", type=int, default=None)
    parser.add_argument("--skip-real", action="store_true")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args()
    setup_threads(args.threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    tiny = _kwargs(False, None, device)
    res: dict[str, Any] = {"device": device_name(), "batch_size": args.batch_size}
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
