"""Profile one incremental refresh at real shapes (torch.profiler): per-op time, copies, dtype casts.

    python benchmarks/profile_refresh.py                 # 18 layers, bf16, batch 1
    python benchmarks/profile_refresh.py --layers 4      # real widths, 4 layers (stated as such)
    python benchmarks/profile_refresh.py --light-prefix --vs-compiled   # eager vs compiled vs the floor
    python benchmarks/profile_refresh.py --light-prefix --refresh compiled   # the compiled refresh's ops

Random weights. Prints the refresh's wall time, the ops by self CPU time, and how much of the wall time
the profiled ops do not account for (Python and dispatch between ops). A profile, not a benchmark.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import interleaved_times, setup_threads
from reactive_latency import (
    _real_config_kwargs,
    _to_device,
    build_low_memory,
    gemv_kernels,
    gemv_replay,
    parameter_bytes_read,
)

from lerobot_lift import LIFTConfig, LIFTPolicy
from lerobot_lift.keys import OBS_WRENCH, WRENCH_DIM
from lerobot_lift.policy.tiny import random_batch

# Ops that only move or convert data: their share is what a refresh spends not reading weights.
COPIES = ("aten::copy_", "aten::cat", "aten::to", "aten::_to_copy", "aten::contiguous", "aten::clone")


def _light_prefix(depth: int) -> dict:
    from lerobot_lift.compat import variants

    vlm = {"width": 256, "depth": depth, "mlp_dim": 512, "num_heads": 8, "num_kv_heads": 1, "head_dim": 256}
    tower = {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2}
    spec = {**vlm, **{f"vision_{k}": v for k, v in tower.items()}, "vision_patch_size": 14}
    expert = {
        "width": 1024,
        "depth": depth,
        "mlp_dim": 4096,
        "num_heads": 8,
        "num_kv_heads": 1,
        "head_dim": 256,
    }
    custom = {f"light_vlm_depth{depth}": {**spec, "vocab_size": 1024}, f"gemma_300m_depth{depth}": expert}
    for name, entry in custom.items():
        variants.register_variant(name, variants.VariantSpec.from_dict(entry))
    names = list(custom)
    return {"paligemma_variant": names[0], "action_expert_variant": names[1], "custom_variants": custom}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--layers", type=int, default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--rows", type=int, default=25)
    parser.add_argument(
        "--light-prefix",
        action="store_true",
        help="a narrow vision-language model making the same prefix cache (456 tokens, 1 x 256 KV head); "
        "the reactive expert stays gemma_300m: the refresh is unchanged, the model fits beside other jobs",
    )
    parser.add_argument(
        "--vs-compiled",
        action="store_true",
        help="instead of a profile: the eager and the compiled refresh (refresh='compiled') alternating, "
        "and their floor (parameter bytes / bf16 GEMV bandwidth), measured in the same run",
    )
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument(
        "--unpacked",
        action="store_true",
        help="plain F.linear weights, as on a CPU without oneDNN's packed bf16 GEMVs",
    )
    parser.add_argument(
        "--refresh",
        choices=("incremental", "compiled"),
        default="incremental",
        help="the refresh to profile (compiled: its graphs are built before the profile)",
    )
    args = parser.parse_args()
    setup_threads(args.threads)
    print(
        f"torch threads {torch.get_num_threads()}, layers {args.layers or 18}, batch {args.batch}, "
        f"light prefix {args.light_prefix}, unpacked {args.unpacked}"
    )
    kwargs = _real_config_kwargs(args.layers, "bfloat16", "cpu")
    if args.light_prefix:
        kwargs.update(_light_prefix(args.layers or 18))
    policy = build_low_memory(lambda: LIFTPolicy(LIFTConfig(**kwargs))).eval()
    batch = random_batch(
        policy.config, batch_size=args.batch, prompt_len=policy.config.tokenizer_max_length // 2
    )
    batch = _to_device(batch, "cpu")
    batch[OBS_WRENCH] = torch.randn(args.batch, WRENCH_DIM)
    runtime = policy.runtime
    if args.unpacked:
        runtime.pack_linears = False
    i = policy.config.chunk_size // 2
    with torch.no_grad():
        runtime.step(batch)
        if args.vs_compiled:
            _vs_compiled(policy, i, args.repeats)
            return
        policy.config.refresh = args.refresh
        for _ in range(2):
            runtime._refresh(None, i)
        start = time.perf_counter()
        runtime._refresh(None, i)
        wall = time.perf_counter() - start
        with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            runtime._refresh(None, i)
    events = prof.key_averages()
    total_self = sum(e.self_cpu_time_total for e in events) / 1e6
    copies = sum(e.self_cpu_time_total for e in events if e.key in COPIES) / 1e6
    calls = sum(e.count for e in events)
    print(f"refresh wall {wall * 1e3:.1f} ms (unprofiled); profiled ops' self time {total_self * 1e3:.1f} ms")
    print(f"copies/casts/cat self time {copies * 1e3:.1f} ms; {calls} op calls")
    print(events.table(sort_by="self_cpu_time_total", row_limit=args.rows))
    print(
        prof.key_averages(group_by_input_shape=True).table(sort_by="self_cpu_time_total", row_limit=args.rows)
    )


def _vs_compiled(policy: LIFTPolicy, i: int, repeats: int) -> None:
    """Eager and compiled refresh of token i alternating, their floor and actions, one run."""
    runtime = policy.runtime

    def refresh(mode: str):
        def run():
            policy.config.refresh = mode
            return runtime._refresh(None, i)

        return run

    started = time.perf_counter()
    refresh("compiled")()  # traces and builds the layer step
    build = time.perf_counter() - started
    actions = {mode: refresh(mode)().float() for mode in ("incremental", "compiled")}
    replay, calls = gemv_replay(refresh("incremental"))
    fns = {mode: refresh(mode) for mode in ("incremental", "compiled")}
    kernels, gemv_nbytes = gemv_kernels("cpu")  # the floor's 512 MiB GEMV, alternating with the refreshes
    times = interleaved_times({**fns, "GEMVs alone": replay, **kernels}, repeats)
    kernels = {name: gemv_nbytes / times.pop(name) for name in list(kernels)}
    policy.config.refresh = "incremental"
    # Counted on unpacked layers: the hooks see a module's parameters, fused packed copies hide theirs.
    packing, runtime.pack_linears = runtime.pack_linears, False
    runtime.drop_weight_copies()
    runtime._refresh(None, i)  # the new copies' first refresh also computes the chunk's adaRMS: not counted
    read = sum(parameter_bytes_read(lambda: runtime._refresh(None, i)).values())
    runtime.pack_linears = packing
    runtime.drop_weight_copies()
    bandwidth = max(kernels.values())
    # The lower of: the bytes at the best 512 MiB GEMV, and the refresh's own GEMVs replayed alone.
    floor = min(read / bandwidth, times["GEMVs alone"])
    diff = (actions["compiled"] - actions["incremental"]).abs().max().item()
    print(f"compiled refresh: first use (building its graphs) {build:.1f} s")
    by_kernel = ", ".join(f"{k} {v / 1e9:.2f}" for k, v in kernels.items())
    print(
        f"parameter bytes one refresh reads {read / 1e9:.3f} GB; bf16 GEMV {bandwidth / 1e9:.2f} GB/s "
        f"(the best of: {by_kernel})"
    )
    print(
        f"bytes / bandwidth {read / bandwidth * 1e3:.1f} ms; the eager refresh's {calls} GEMVs alone, replayed "
        f"(alternating) {times['GEMVs alone'] * 1e3:.1f} ms; floor (the lower) {floor * 1e3:.1f} ms"
    )
    for mode in ("incremental", "compiled"):
        print(f"{mode:12s} {times[mode] * 1e3:8.1f} ms   {times[mode] / floor:5.2f}x the floor")
    print(f"eager / compiled {times['incremental'] / times['compiled']:.2f}x (alternating, {repeats} each)")
    print(f"max |compiled - incremental| action (bf16) {diff:.2e}")


if __name__ == "__main__":
    main()
