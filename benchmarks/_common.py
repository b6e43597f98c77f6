"""Shared by the benchmark scripts: timing, real-shape configs, result files. Timings are never tests."""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from lerobot_lift.data.fsutil import write_text_beside

RESULTS = Path(__file__).resolve().parent / "results"


def median_time(fn: Callable[[], Any], repeats: int = 5, warmup: int = 1) -> float:
    """Median wall time of ``fn`` in seconds (CUDA-synchronised when a GPU is in use)."""
    sync = torch.cuda.synchronize if torch.cuda.is_available() else (lambda: None)
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def interleaved_times(
    fns: dict[str, Callable[[], Any]], repeats: int = 5, warmup: int = 2
) -> dict[str, float]:
    """Median seconds of each function, run in alternation so that drift and load hit all of them alike."""
    sync = torch.cuda.synchronize if torch.cuda.is_available() else (lambda: None)
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            sync()
            start = time.perf_counter()
            fn()
            sync()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(ts) for name, ts in times.items()}


def depth_variants(layers: int | None) -> dict[str, Any]:
    """pi0.5's real widths; with ``layers``, both transformers cut to that depth (stated in the output)."""
    if layers is None:
        return {"paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m"}
    from lerobot_lift.compat import variants

    vlm = {
        "width": 2048,
        "depth": layers,
        "mlp_dim": 16384,
        "num_heads": 8,
        "num_kv_heads": 1,
        "head_dim": 256,
    }
    vision = {f"vision_{k}": v for k, v in vars(variants.STANDARD_VISION).items()}
    expert = {
        "width": 1024,
        "depth": layers,
        "mlp_dim": 4096,
        "num_heads": 8,
        "num_kv_heads": 1,
        "head_dim": 256,
    }
    names = (f"gemma_2b_depth{layers}", f"gemma_300m_depth{layers}")
    custom = {names[0]: {**vlm, **vision, "vocab_size": variants.STANDARD_VOCAB}, names[1]: expert}
    for name, spec in custom.items():
        variants.register_variant(name, variants.VariantSpec.from_dict(spec))
    return {"paligemma_variant": names[0], "action_expert_variant": names[1], "custom_variants": custom}


def setup_threads(threads: int | None) -> int:
    """Pin torch's CPU threads by the project's rule (:mod:`lerobot_lift.threads`: ``--threads`` if given,
    else ``$OMP_NUM_THREADS``, else the free cores), and warn when other processes already load the machine.

    OpenMP threads that find their cores busy slow small matmuls by 10x or more here (2 cores), which
    would make the ratios meaningless; run benchmarks on an otherwise idle machine.
    """
    import os

    from lerobot_lift.threads import pin_threads

    n = pin_threads(threads, explicit_name="--threads")
    load = os.getloadavg()[0]
    if load > 0.5:
        print(
            f"WARNING: load average {load:.2f} before starting: timings will be noisy, ratios less reliable"
        )
    return n


def save_results(name: str, payload: dict[str, Any]) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    write_text_beside(path, json.dumps(payload, indent=2))  # a kill keeps the committed results whole
    return path


def device_name() -> str:
    if torch.cuda.is_available():
        return torch.cuda.get_device_name(0)
    import os

    return (
        f"cpu {_cpu_model()} ({os.cpu_count()} cores, {torch.get_num_threads()} torch threads, "
        f"{torch.backends.cpu.get_cpu_capability()})"
    )


def _cpu_model() -> str:
    """The CPU's model name and family (Linux), so that figures from different machines stay apart."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "(model unknown)"
    pairs = (line.split(":", 1) for line in info.splitlines()[:30] if ":" in line)
    fields = {key.strip(): value.strip() for key, value in pairs}
    model = fields.get("model name") or "(model unknown)"
    family = fields.get("cpu family")
    return f"{model}, family {family}" if family else model


def print_table(title: str, rows: list[tuple[str, str]]) -> None:
    width = max(len(k) for k, _ in rows)
    print(f"\n== {title} ==")
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")
