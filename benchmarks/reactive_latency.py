"""Reactive inference cost: full chunk vs naive refresh vs incremental refresh, with pi0.5 as the anchor.

    python benchmarks/reactive_latency.py                      # tiny size, then pi0.5's real shapes
    python benchmarks/reactive_latency.py --skip-real          # tiny only
    python benchmarks/reactive_latency.py --layers 6           # real widths, 6 layers (stated as such)

Random weights. Real shapes: gemma_2b + gemma_300m, one 224x224 image, a 200-token prompt, H = 10,
10 denoising steps, bf16 where supported. Everything is measured in one run, one model at a time, and
the ratios full/naive, full/incremental and naive/incremental are printed and saved as JSON.
"""

from __future__ import annotations

import argparse
import gc
import sys
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import depth_variants, device_name, median_time, print_table, save_results, setup_threads

from lerobot_lift import LIFTConfig, LIFTPolicy
from lerobot_lift.keys import OBS_WRENCH, WRENCH_DIM
from lerobot_lift.policy.tiny import TINY_SETTINGS, random_batch, tiny_features


def _real_config_kwargs(layers: int | None, dtype: str, device: str) -> dict[str, Any]:
    inputs, outputs = tiny_features(state_dim=8, action_dim=7, image_size=224)
    return {
        **depth_variants(layers),
        "dtype": getattr(torch, dtype),  # PI05Config.dtype is a torch.dtype since LeRobot 0.7
        "device": device,
        "image_resolution": (224, 224),
        "chunk_size": 10,
        "n_action_steps": 10,
        "num_inference_steps": 10,
        "tokenizer_max_length": 200,
        "input_features": inputs,
        "output_features": outputs,
    }


def _to_device(batch: dict, device: str) -> dict:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def _measure_pi05(pi05_kwargs: dict[str, Any], batch: dict, repeats: int) -> dict[str, float]:
    from lerobot.policies.pi05 import PI05Config, PI05Policy

    pi05 = PI05Policy(PI05Config(**pi05_kwargs)).eval()
    with torch.no_grad():
        return {"pi05_full_chunk_s": median_time(lambda: pi05.predict_action_chunk(batch), repeats)}


def _measure_lift(config_kwargs: dict[str, Any], batch: dict, repeats: int) -> dict[str, float]:
    policy = LIFTPolicy(LIFTConfig(**config_kwargs)).eval()
    runtime = policy.runtime
    step = dict(batch, **{OBS_WRENCH: batch[OBS_WRENCH][:, 0]})
    out: dict[str, float] = {}

    def chunk_start():
        policy.reset()
        runtime.step(step)

    with torch.no_grad():
        out["lift_full_chunk_s"] = median_time(lambda: policy.predict_action_chunk(batch), repeats)
        out["lift_chunk_start_s"] = median_time(chunk_start, repeats)
        i = policy.config.chunk_size // 2  # a refresh mid-chunk, reading earlier reactive tokens
        for refresh in ("naive", "incremental"):
            policy.config.refresh = refresh
            out[f"{refresh}_refresh_s"] = median_time(lambda: runtime._refresh(None, i), repeats)

        def first_refresh():  # the chunk's first refresh also computes its adaRMS modulations
            runtime._chunk_conditions = None
            runtime._refresh(None, i)

        out["incremental_first_refresh_s"] = median_time(first_refresh, repeats)
    return out


def measure(config_kwargs: dict[str, Any], repeats: int, label: str) -> dict[str, float]:
    """Seconds per: pi0.5 chunk, LIFT full chunk, LIFT chunk start (prefix + cached base), refreshes.

    One model at a time (the real shapes need ~8 GB each), same inputs for both.
    """
    from lerobot.policies.pi05 import PI05Config

    device = config_kwargs["device"]
    pi05_kwargs = {k: v for k, v in config_kwargs.items() if k != "custom_variants"}
    pi05_kwargs["input_features"] = {
        k: v for k, v in config_kwargs["input_features"].items() if k != OBS_WRENCH
    }
    probe = PI05Config(**pi05_kwargs)
    batch = _to_device(random_batch(probe, batch_size=1, prompt_len=probe.tokenizer_max_length // 2), device)
    batch[OBS_WRENCH] = torch.randn(1, probe.chunk_size, WRENCH_DIM, device=device)
    torch.manual_seed(0)
    print(f"[{label}] pi0.5 ...", flush=True)
    out = _measure_pi05(pi05_kwargs, batch, repeats)
    gc.collect()
    print(f"[{label}] LIFT ...", flush=True)
    out.update(_measure_lift(config_kwargs, batch, repeats))
    gc.collect()
    out["full_over_naive"] = out["pi05_full_chunk_s"] / out["naive_refresh_s"]
    out["full_over_incremental"] = out["pi05_full_chunk_s"] / out["incremental_refresh_s"]
    out["naive_over_incremental"] = out["naive_refresh_s"] / out["incremental_refresh_s"]
    out["lift_full_over_pi05_full"] = out["lift_full_chunk_s"] / out["pi05_full_chunk_s"]
    return out


def report(label: str, r: dict[str, float]) -> None:
    ms = lambda s: f"{s * 1e3:9.1f} ms"  # noqa: E731
    print_table(
        label,
        [
            ("pi0.5 predict_action_chunk (anchor)", ms(r["pi05_full_chunk_s"])),
            ("LIFT full chunk (prefix + 2 streams)", ms(r["lift_full_chunk_s"])),
            ("LIFT chunk start (prefix + cached base)", ms(r["lift_chunk_start_s"])),
            ("naive refresh (2H tokens x N steps)", ms(r["naive_refresh_s"])),
            ("incremental refresh (1 token x N steps)", ms(r["incremental_refresh_s"])),
            ("  the chunk's first (+ adaRMS modulations)", ms(r["incremental_first_refresh_s"])),
            ("ratio full / naive", f"{r['full_over_naive']:9.2f} x"),
            ("ratio full / incremental", f"{r['full_over_incremental']:9.2f} x"),
            ("ratio naive / incremental", f"{r['naive_over_incremental']:9.2f} x"),
            ("LIFT full / pi0.5 full", f"{r['lift_full_over_pi05_full']:9.2f} x"),
        ],
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--real-repeats", type=int, default=3)
    parser.add_argument("--skip-real", action="store_true")
    parser.add_argument("--layers", type=int, default=None, help="cut both transformers to this depth")
    parser.add_argument("--dtype", default=None, help="real-shape dtype (default bfloat16)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args()
    setup_threads(args.threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    results: dict[str, Any] = {"device": device_name()}

    tiny = measure({**_tiny_kwargs(), "device": device}, args.repeats, "tiny (dummy variant)")
    results["tiny"] = tiny
    report(f"tiny (dummy variant, fp32, {results['device']})", tiny)

    if not args.skip_real:
        dtype = args.dtype or "bfloat16"
        label = "real shapes (gemma_2b + gemma_300m, 224px, H=10, N=10, " + dtype
        label += (
            f", {args.layers} layers each: forward-only figure with fewer layers)"
            if args.layers
            else ", 18 layers)"
        )
        real = measure(_real_config_kwargs(args.layers, dtype, device), args.real_repeats, "real")
        results["real"] = {"label": label, "layers": args.layers or 18, "dtype": dtype, **real}
        report(label + f" on {results['device']}", real)
        if device == "cuda":
            print(f"  per-refresh at full size: incremental {real['incremental_refresh_s'] * 1e3:.1f} ms")
    path = save_results("reactive_latency", results)
    print(f"\nsaved {path}")


def _tiny_kwargs() -> dict[str, Any]:
    inputs, outputs = tiny_features()
    return {
        **TINY_SETTINGS,
        "chunk_size": 10,
        "n_action_steps": 10,
        "num_inference_steps": 10,
        "input_features": inputs,
        "output_features": outputs,
    }


if __name__ == "__main__":
    main()
