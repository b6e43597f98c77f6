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
import dataclasses
import gc
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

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
from lerobot_lift.keys import OBS_WRENCH, WRENCH_DIM
from lerobot_lift.policy import packed
from lerobot_lift.policy.packed import pack_linears
from lerobot_lift.policy.runtime import ChunkState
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


def gemv_kernels(device: str, mib: int = 512) -> tuple[dict[str, Callable[[], Any]], int]:
    """A bf16 GEMV at batch 1 over one ``mib`` MiB weight, by kernel, and the weight's bytes: ``plain``
    (``F.linear``) and, where this torch build and CPU run it, ``packed`` (oneDNN's blocked layout, what
    the refresh uses on such CPUs: on some it streams twice as fast as ``F.linear``). Returned as
    functions so that a caller can time them in alternation with what they bound: this VM's memory
    bandwidth drifts by up to 2x within minutes, so a floor timed apart is a floor of another moment."""
    side = int((mib * 2**20 / 2) ** 0.5)
    weight = torch.randn(side, side, device=device).to(torch.bfloat16)
    x = torch.randn(1, side, device=device).to(torch.bfloat16)
    nbytes = weight.numel() * weight.element_size()

    def run_plain() -> Tensor:
        with torch.no_grad():
            return torch.nn.functional.linear(x, weight)

    kernels: dict[str, Callable[[], Any]] = {"plain": run_plain}
    if device == "cpu" and packed.available():
        layer = torch.nn.Linear(side, side, bias=False, device="meta")  # no second 512 MiB weight
        layer.weight = torch.nn.Parameter(weight, requires_grad=False)
        fast = packed.PackedLinear(layer)

        def run_packed() -> Tensor:
            with torch.no_grad():
                return fast(x)

        kernels["packed"] = run_packed
    return kernels, nbytes


def parameter_bytes_read(fn: Callable[[], Any]) -> dict[str, int]:
    """Bytes of parameters ``fn`` reads, in their stored dtypes, by module call (each call reads its own).

    Counted by a global forward pre-hook on every module, so a module that runs N times counts N times
    and one that a cache skips (the memoised adaRMS denses) counts zero. Keyed by the parameters' dtype.
    """
    by_dtype: dict[str, int] = {}

    def hook(module: torch.nn.Module, _args: Any) -> None:
        for p in module.parameters(recurse=False):
            key = str(p.dtype).removeprefix("torch.")
            by_dtype[key] = by_dtype.get(key, 0) + p.numel() * p.element_size()

    handle = torch.nn.modules.module.register_module_forward_pre_hook(hook)
    try:
        fn()
    finally:
        handle.remove()
    return by_dtype


def gemv_replay(fn: Callable[[], Any]) -> tuple[Callable[[], None], int]:
    """The matrix-vector products of ``fn`` alone, to time beside it: a function calling each Linear
    layer (plain or packed) that ``fn`` called, in the same order, on its recorded input, with nothing
    between them; and how many calls that is. What a refresh would cost if it did nothing but read its
    weights through the kernels it uses: its floor on a machine where these shapes stream faster than
    the 512 MiB GEMV of :func:`gemv_kernels`."""
    gemvs = (torch.nn.Linear, packed.PackedLinear, packed.PackedConcat)
    calls: list[tuple[torch.nn.Module, Tensor]] = []

    def hook(module: torch.nn.Module, args: Any) -> None:
        if isinstance(module, gemvs):
            calls.append((module, args[0].detach().clone()))

    handle = torch.nn.modules.module.register_module_forward_pre_hook(hook)
    try:
        fn()
    finally:
        handle.remove()

    def replay() -> None:
        with torch.no_grad():
            for module, x in calls:
                module(x)

    return replay, len(calls)


def build_low_memory(make: Callable[[], torch.nn.Module]) -> Any:
    """A pi0.5 or LIFT policy built with bf16 parameters from the start, then given pi0.5's dtypes.

    Built as usual, the real shapes pass through float32 (4.6 B parameters, 18.6 GB) before the cast
    to bf16; this peaks at about half. The dtypes end as a normal build leaves them: bf16 backbone with
    float32 norms and vision tower, float32 modules outside the backbone (checked at tiny size).
    """
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.bfloat16)
    try:
        policy = make()
    finally:
        torch.set_default_dtype(previous)
    model = policy.model
    for name, module in model.named_children():
        if name != "paligemma_with_expert":
            module.float()
    model.paligemma_with_expert.to_bfloat16_for_selected_params(policy.config.dtype)
    return policy


def _to_device(batch: dict, device: str) -> dict:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def _measure_pi05(pi05_kwargs: dict[str, Any], batch: dict, repeats: int) -> dict[str, float]:
    from lerobot.policies.pi05 import PI05Config, PI05Policy

    from lerobot_lift.compat.pi05 import variant_sizes

    with variant_sizes():  # pi0.5 at a cut-depth size
        pi05 = build_low_memory(lambda: PI05Policy(PI05Config(**pi05_kwargs))).eval()
    with torch.no_grad():
        return {"pi05_full_chunk_s": median_time(lambda: pi05.predict_action_chunk(batch), repeats)}


BATCHES = (1, 4, 8)


def _tiled_state(state: ChunkState, bsz: int) -> ChunkState:
    """The batch-1 chunk state repeated for ``bsz`` envs (a refresh's cost does not depend on values)."""
    batch_dim = {"past_k": 1, "past_v": 1, "suffix_k": 2, "suffix_v": 2, "hidden": 1}
    tiled = {}
    for f in dataclasses.fields(state):
        value = getattr(state, f.name)
        dim = batch_dim.get(f.name, 0)
        tiled[f.name] = value.repeat_interleave(bsz, dim=dim).contiguous()
    return ChunkState(**tiled)


def _agreement(policy: LIFTPolicy, batch: dict) -> dict[str, float]:
    """Max |difference| of the actions of one chunk: incremental against naive and the offline chunk.

    Same noise for all three; the state left behind is the incremental rollout's (its reactive keys
    and values are real, so the refreshes timed afterwards read what a rollout would).
    """
    runtime = policy.runtime
    horizon = policy.config.chunk_size
    noise, rnoise = policy.draw_noise(1, batch[OBS_WRENCH].device, None, None)
    policy.draw_noise = lambda bsz, device, n, r: (noise.clone(), rnoise.clone())
    actions = {}
    for refresh, cast in (
        ("naive", True),
        ("float32_force", False),
        ("compiled", True),
        ("incremental", True),
    ):
        policy.config.refresh = refresh if refresh in ("naive", "compiled") else "incremental"
        runtime.cast_force_blocks = cast
        policy.reset()
        steps = [runtime.step(dict(batch, **{OBS_WRENCH: batch[OBS_WRENCH][:, t]})) for t in range(horizon)]
        actions[refresh] = torch.stack(steps, 1).float()
    offline = policy.predict_action_chunk(batch, noise=noise, reactive_noise=rnoise).float()
    del policy.draw_noise
    return {
        "incremental_vs_naive_max_abs": (actions["incremental"] - actions["naive"]).abs().max().item(),
        "float32_force_vs_naive_max_abs": (actions["float32_force"] - actions["naive"]).abs().max().item(),
        "compiled_vs_naive_max_abs": (actions["compiled"] - actions["naive"]).abs().max().item(),
        "compiled_vs_incremental_max_abs": (actions["compiled"] - actions["incremental"]).abs().max().item(),
        "incremental_vs_full_chunk_max_abs": (actions["incremental"] - offline).abs().max().item(),
        "action_max_abs": offline.abs().max().item(),
    }


def _measure_lift(config_kwargs: dict[str, Any], batch: dict, repeats: int) -> dict[str, Any]:
    policy = build_low_memory(lambda: LIFTPolicy(LIFTConfig(**config_kwargs))).eval()
    # Random weights: the zero-initialised output projections would make the force path a no-op.
    with torch.no_grad():
        for block in policy.model.force_cross_attn.values():
            block.o_proj.weight.normal_(std=0.02)
    runtime = policy.runtime
    model = policy.model
    device = batch[OBS_WRENCH].device
    step = dict(batch, **{OBS_WRENCH: batch[OBS_WRENCH][:, 0]})
    out: dict[str, Any] = {}

    def chunk_start():  # a new chunk; the weights' inference copies are kept, as between chunks
        policy.drop_queued_actions()
        runtime.step(step)

    def inference_copies_made():  # what a new episode's first chunk start adds (cast, deepcopy, repack)
        runtime.drop_weight_copies()
        runtime._reactive_layers(), runtime._force_blocks()

    with torch.no_grad():
        # The compiled refresh's first use traces and builds its layer step: timed once, apart.
        policy.config.refresh = "compiled"
        started = time.perf_counter()
        chunk_start()
        runtime._refresh(None, policy.config.chunk_size // 2)
        out["compiled_first_use_s"] = time.perf_counter() - started
        policy.config.refresh = "incremental"
        out["lift_full_chunk_s"] = median_time(lambda: policy.predict_action_chunk(batch), repeats)
        out["lift_chunk_start_s"] = median_time(chunk_start, repeats)
        out["inference_copies_s"] = median_time(inference_copies_made, repeats)
        out.update(_agreement(policy, batch))
        i = policy.config.chunk_size // 2  # a refresh mid-chunk, reading earlier reactive tokens
        state = runtime.state
        for refresh in ("naive", "incremental"):
            policy.config.refresh = refresh
            out[f"{refresh}_refresh_s"] = median_time(lambda: runtime._refresh(None, i), repeats)

        def first_refresh():  # the chunk's first refresh also computes its adaRMS modulations
            runtime._chunk_conditions = None
            runtime._refresh(None, i)

        out["incremental_first_refresh_s"] = median_time(first_refresh, repeats)

        # Side by side, alternating: the force cross attention in float32 (as trained) against cast to
        # the expert's dtype (the default), and one torch thread against the benchmark's setting.
        # Also the bf16 Linear layers on oneDNN-packed copies (the default) against plain F.linear.
        threads = torch.get_num_threads()

        def inference_copies(pack: bool) -> tuple[Any, Any]:  # made once each, swapped in per call
            runtime.pack_linears = pack
            inference_copies_made()
            return runtime._layer_cache, runtime._force_block_cache

        copies: dict[Any, tuple[Any, Any]] = {pack: inference_copies(pack) for pack in (False, True)}
        layers_key, _ = copies[True][0]
        unfused = pack_linears(model.reactive_layers(), fuse=False)[0]  # packed, one GEMV per Linear
        copies["unfused"] = ((layers_key, unfused), copies[True][1])

        def variant(
            cast: bool, n_threads: int, pack: bool | str = True, refresh: str = "incremental"
        ) -> Callable[[], Any]:
            def run() -> None:
                policy.config.refresh = refresh
                runtime.cast_force_blocks = cast
                runtime.pack_linears = bool(pack)
                runtime._layer_cache, runtime._force_block_cache = copies[pack]
                torch.set_num_threads(n_threads)
                runtime._refresh(None, i)

            return run

        variants = {"incremental_float32_force_refresh_s": variant(False, threads)}
        variants["incremental_unpacked_refresh_s"] = variant(True, threads, pack=False)
        variants["incremental_packed_unfused_refresh_s"] = variant(True, threads, pack="unfused")
        other = 2 if threads == 1 else 1
        variants["incremental_other_threads_refresh_s"] = variant(True, other)
        variants["incremental_refresh_interleaved_s"] = variant(True, threads)
        variants["compiled_refresh_s"] = variant(True, threads, refresh="compiled")
        # The same refresh's GEMVs alone (default: packed, fused), alternating with the refreshes.
        # Recorded after a warm-up refresh of this variant: recorded cold at real shapes, it held 1496 GEMVs
        # against the 1136 of each refresh timed.
        recorded = variant(True, threads)
        recorded()
        replay, out["gemv_replay_calls"] = gemv_replay(recorded)
        variants["gemv_replay_s"] = lambda: (torch.set_num_threads(threads), replay())
        # The 512 MiB GEMV that sets the floor's bandwidth, alternating with the refreshes it bounds.
        kernels, gemv_nbytes = gemv_kernels(device.type)
        for name, kernel in kernels.items():
            for n_threads, suffix in ((threads, ""), (other, "_other_threads")):  # floors of both
                variants[f"gemv_512mib_{name}{suffix}_s"] = lambda k=kernel, n=n_threads: (
                    torch.set_num_threads(n),
                    k(),
                )
        out.update(interleaved_times(variants, repeats))
        policy.config.refresh = "incremental"
        torch.set_num_threads(threads)
        runtime.cast_force_blocks = runtime.pack_linears = True
        runtime._layer_cache, runtime._force_block_cache = copies[True]

        # The floor: the parameter bytes one refresh reads, at the GEMV bandwidth measured now. Counted on
        # the unpacked layers (the hooks see a module's parameters; packed copies hide theirs).
        runtime._layer_cache, runtime._force_block_cache = copies[False]
        runtime.pack_linears = False
        read = parameter_bytes_read(lambda: runtime._refresh(None, i))
        runtime.pack_linears = True
        runtime._layer_cache, runtime._force_block_cache = copies[True]
        frame = batch[OBS_WRENCH][:, :1]
        gru = parameter_bytes_read(lambda: model.encode_force(frame, state.valid, state.hidden))
        out["refresh_param_bytes"] = read
        out["force_step_param_bytes"] = gru  # the GRU step of each control step, outside the refresh
        by_kernel = {name: gemv_nbytes / out.pop(f"gemv_512mib_{name}_s") for name in kernels}
        other_by_kernel = {
            name: gemv_nbytes / out.pop(f"gemv_512mib_{name}_other_threads_s") for name in kernels
        }
        del variants, kernels  # the 512 MiB weight and its packed copy
        out["gemv_bytes_per_s_by_kernel"] = by_kernel
        out["gemv_bytes_per_s"] = max(out["gemv_bytes_per_s_by_kernel"].values())
        # The floor: the weights read at the best bandwidth measured, by the 512 MiB GEMV or by the
        # refresh's own GEMVs replayed (its shapes may stream faster than one large weight).
        out["refresh_floor_bandwidth_s"] = sum(read.values()) / out["gemv_bytes_per_s"]
        out["refresh_floor_s"] = min(out["refresh_floor_bandwidth_s"], out["gemv_replay_s"])
        # Both ratios from refreshes timed in alternation with the floor's GEMVs.
        out["refresh_over_floor"] = out["incremental_refresh_interleaved_s"] / out["refresh_floor_s"]
        out["compiled_over_floor"] = out["compiled_refresh_s"] / out["refresh_floor_s"]
        out["other_threads"] = other
        out["gemv_bytes_per_s_other_threads"] = max(other_by_kernel.values())  # the best kernel there too
        torch.set_num_threads(threads)

        # Batched refresh: B envs in one pass, at one phase and at B different phases.
        horizon = policy.config.chunk_size
        for bsz in BATCHES:
            runtime.state = _tiled_state(state, bsz)
            memory, valid = runtime.state.memory, runtime.state.valid
            for label, index in (
                ("same", torch.full((bsz,), i, device=device)),
                ("mixed", torch.arange(bsz, device=device) % horizon),
            ):
                if label == "mixed" and bsz == 1:
                    continue
                seconds = median_time(
                    lambda index=index, memory=memory, valid=valid: runtime._refresh_incremental(
                        index, memory, valid
                    ),
                    repeats,
                )
                out[f"batch{bsz}_{label}_phase_refresh_s"] = seconds
                out[f"batch{bsz}_{label}_phase_refreshes_per_s"] = bsz / seconds
        runtime.state = state
        out["batch8_over_batch1"] = out["batch8_same_phase_refresh_s"] / out["batch1_same_phase_refresh_s"]
    return out


def measure(config_kwargs: dict[str, Any], repeats: int, label: str) -> dict[str, Any]:
    """Seconds per: pi0.5 chunk, LIFT full chunk, LIFT chunk start (prefix + cached base), refreshes.

    One model at a time (the real shapes need ~8 GB each), same inputs for both.
    """
    from lerobot.policies.pi05 import PI05Config

    device = config_kwargs["device"]
    pi05_kwargs = {k: v for k, v in config_kwargs.items() if k != "custom_variants"}
    pi05_kwargs["input_features"] = {
        k: v for k, v in config_kwargs["input_features"].items() if k != OBS_WRENCH
    }
    from lerobot_lift.compat.pi05 import variant_sizes

    with variant_sizes():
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
    out["full_over_compiled"] = out["pi05_full_chunk_s"] / out["compiled_refresh_s"]
    out["naive_over_incremental"] = out["naive_refresh_s"] / out["incremental_refresh_s"]
    out["lift_full_over_pi05_full"] = out["lift_full_chunk_s"] / out["pi05_full_chunk_s"]
    out["full_over_floor"] = out["pi05_full_chunk_s"] / out["refresh_floor_s"]
    return out


def report(label: str, r: dict[str, Any]) -> None:
    ms = lambda s: f"{s * 1e3:9.1f} ms"  # noqa: E731
    read = r["refresh_param_bytes"]
    rows = [
        ("pi0.5 predict_action_chunk (anchor)", ms(r["pi05_full_chunk_s"])),
        ("LIFT full chunk (prefix + 2 streams)", ms(r["lift_full_chunk_s"])),
        ("LIFT chunk start (prefix + cached base)", ms(r["lift_chunk_start_s"])),
        (
            "  + an episode's first: the weights' inference copies",
            ms(r.get("inference_copies_s", float("nan"))),
        ),
        ("naive refresh (2H tokens x N steps)", ms(r["naive_refresh_s"])),
        ("incremental refresh (1 token x N steps)", ms(r["incremental_refresh_s"])),
        ("  the chunk's first (+ adaRMS modulations)", ms(r["incremental_first_refresh_s"])),
        (
            "parameter bytes one refresh reads",
            f"{sum(read.values()) / 1e9:9.3f} GB ("
            + ", ".join(f"{k} {v / 1e9:.3f}" for k, v in sorted(read.items()))
            + ")",
        ),
        (
            "  + the GRU step of the control step",
            f"{sum(r['force_step_param_bytes'].values()) / 1e6:9.2f} MB",
        ),
        (
            "bf16 GEMV bandwidth, batch 1, 512 MiB weight (the best kernel)",
            f"{r['gemv_bytes_per_s'] / 1e9:9.2f} GB/s ("
            + ", ".join(f"{k} {v / 1e9:.2f}" for k, v in r.get("gemv_bytes_per_s_by_kernel", {}).items())
            + ")",
        ),
        ("bytes / that bandwidth", ms(r.get("refresh_floor_bandwidth_s", r["refresh_floor_s"]))),
        (
            "the refresh's GEMVs alone, replayed (alternating)",
            f"{ms(r['gemv_replay_s'])}  ({r['gemv_replay_calls']} calls)" if "gemv_replay_s" in r else "-",
        ),
        ("refresh floor (the lower of the two)", ms(r["refresh_floor_s"])),
        (
            "ratio incremental refresh (alternating) / floor",
            f"{r['refresh_over_floor']:9.2f} x   (goal <= 1.3x)",
        ),
        ("ratio pi0.5 full / incremental", f"{r['full_over_incremental']:9.2f} x   (goal >= 10x)"),
        ("compiled refresh (alternating; refresh='compiled')", ms(r["compiled_refresh_s"])),
        ("  first use: chunk start + refresh, building its graphs", ms(r["compiled_first_use_s"])),
        ("ratio compiled refresh / floor", f"{r['compiled_over_floor']:9.2f} x   (goal <= 1.3x)"),
        ("ratio pi0.5 full / compiled refresh", f"{r['full_over_compiled']:9.2f} x   (goal >= 10x)"),
        ("ratio pi0.5 full / floor", f"{r['full_over_floor']:9.2f} x"),
        ("ratio pi0.5 full / naive", f"{r['full_over_naive']:9.2f} x"),
        ("ratio naive / incremental", f"{r['naive_over_incremental']:9.2f} x"),
        ("LIFT full / pi0.5 full", f"{r['lift_full_over_pi05_full']:9.2f} x"),
    ]
    for bsz in BATCHES:
        for phase in ("same", "mixed"):
            key = f"batch{bsz}_{phase}_phase"
            if f"{key}_refresh_s" in r:
                rows.append(
                    (
                        f"B = {bsz}, {phase} phase: one refresh call",
                        f"{ms(r[key + '_refresh_s'])}  {r[key + '_refreshes_per_s']:8.2f} refreshes/s",
                    )
                )
    rows += [
        ("ratio B = 8 / B = 1 per call", f"{r['batch8_over_batch1']:9.2f} x   (goal <= 2x)"),
        ("alternating: incremental refresh (default)", ms(r["incremental_refresh_interleaved_s"])),
        ("  with the force cross attention in float32", ms(r["incremental_float32_force_refresh_s"])),
    ]
    if "incremental_unpacked_refresh_s" in r:
        unpacked = r["incremental_unpacked_refresh_s"]
        rows += [
            ("  with plain bf16 weights (F.linear, unpacked)", ms(unpacked)),
            ("  ratio unpacked / packed", f"{unpacked / r['incremental_refresh_interleaved_s']:9.2f} x"),
            ("  packed, q/k/v and gate/up not fused", ms(r["incremental_packed_unfused_refresh_s"])),
        ]
    other = r["other_threads"]
    floor_other = sum(read.values()) / r["gemv_bytes_per_s_other_threads"]
    rows += [
        (f"  with {other} torch threads", ms(r["incremental_other_threads_refresh_s"])),
        (
            f"  {other} threads: GEMV bandwidth, floor",
            f"{r['gemv_bytes_per_s_other_threads'] / 1e9:9.2f} GB/s, {ms(floor_other)}",
        ),
        (
            f"  {other} threads: refresh / its floor",
            f"{r['incremental_other_threads_refresh_s'] / floor_other:9.2f} x",
        ),
    ]
    rows += [
        ("max |incremental - naive| (actions, 1 chunk)", f"{r['incremental_vs_naive_max_abs']:9.2e}"),
        ("  with the force cross attention in float32", f"{r['float32_force_vs_naive_max_abs']:9.2e}"),
        ("max |compiled - naive|", f"{r['compiled_vs_naive_max_abs']:9.2e}"),
        ("max |compiled - incremental|", f"{r['compiled_vs_incremental_max_abs']:9.2e}"),
        ("max |incremental - full chunk|", f"{r['incremental_vs_full_chunk_max_abs']:9.2e}"),
        ("  (max |action|)", f"{r['action_max_abs']:9.2e}"),
    ]
    print_table(label, rows)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--real-repeats", type=int, default=3)
    parser.add_argument("--skip-real", action="store_true")
    parser.add_argument("--layers", type=int, default=None, help="cut both transformers to this depth")
    parser.add_argument("--dtype", default=None, help="real-shape dtype (default bfloat16)")
    parser.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: lerobot_lift.threads' rule)"
    )
    args = parser.parse_args()
    setup_threads(args.threads)
    print(f"torch threads {torch.get_num_threads()}; load average {os.getloadavg()}", flush=True)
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
