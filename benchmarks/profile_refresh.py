"""Profile one incremental refresh at real shapes (torch.profiler): per-op time, copies, dtype casts.

    python benchmarks/profile_refresh.py                 # 18 layers, bf16, batch 1
    python benchmarks/profile_refresh.py --layers 4      # real widths, 4 layers (stated as such)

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
from _common import setup_threads
from reactive_latency import _real_config_kwargs, _to_device, build_low_memory

from lerobot_lift import LIFTConfig, LIFTPolicy
from lerobot_lift.keys import OBS_WRENCH, WRENCH_DIM
from lerobot_lift.policy.tiny import random_batch

# Ops that only move or convert data: their share is what a refresh spends not reading weights.
COPIES = ("aten::copy_", "aten::cat", "aten::to", "aten::_to_copy", "aten::contiguous", "aten::clone")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--layers", type=int, default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--rows", type=int, default=25)
    args = parser.parse_args()
    setup_threads(args.threads)
    print(f"torch threads {torch.get_num_threads()}, layers {args.layers or 18}, batch {args.batch}")
    kwargs = _real_config_kwargs(args.layers, "bfloat16", "cpu")
    policy = build_low_memory(lambda: LIFTPolicy(LIFTConfig(**kwargs))).eval()
    batch = random_batch(
        policy.config, batch_size=args.batch, prompt_len=policy.config.tokenizer_max_length // 2
    )
    batch = _to_device(batch, "cpu")
    batch[OBS_WRENCH] = torch.randn(args.batch, WRENCH_DIM)
    runtime = policy.runtime
    i = policy.config.chunk_size // 2
    with torch.no_grad():
        runtime.step(batch)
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


if __name__ == "__main__":
    main()
