"""The refresh's bf16 GEMV shapes at batch 1, per kernel: plain ``F.linear``, the oneDNN-packed layer the
refresh runs (``policy/packed.py``), inductor's frozen graph, with and without max-autotune's C++ GEMM
template, and with the template alone, and a hand-written AVX512-BF16 GEMV (``gemv_avx512bf16.cpp``,
built here where the CPU has the instructions), also prefetching the next weight. Prints each kernel's
weight bandwidth and its ratio to the packed layer, measured side by side, and the packed chain's
bandwidth against one 512 MiB weight's (the floor's), also side by side.

    .venv/bin/python benchmarks/gemv_kernels.py               # two threads, 256 MiB of weights a shape
    .venv/bin/python benchmarks/gemv_kernels.py --threads 1 --mib 64

Each shape is a chain of distinct weights (``--mib`` in all, more than the last-level cache) read one after
the other, as a refresh reads its layers; the kernels run in alternation. A timing, never a test.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch._inductor.config as inductor_config
from _common import interleaved_times, setup_threads
from reactive_latency import gemv_kernels as floor_gemvs
from torch import Tensor, nn

from lerobot_lift.policy import packed

HAND = "hand-written AVX512-BF16"
HAND_PREFETCH = "hand-written, prefetching the next weight"
AHEAD = 64 << 10  # bytes of the next weight each thread prefetches
PACKED = "oneDNN packed (the refresh's)"
# gemma_300m's fused q/k/v, fused gate/up and down projections (out x in).
SHAPES = {"qkv": (2560, 1024), "gate_up": (8192, 1024), "down": (1024, 4096)}
INDUCTOR = {
    "inductor": {"freezing": True},
    "inductor, max-autotune (C++ template or ATen)": {
        "freezing": True,
        "max_autotune": True,
        "max_autotune_gemm_backends": "CPP,ATEN",
    },
    "inductor, max-autotune, C++ template only": {
        "freezing": True,
        "max_autotune": True,
        "max_autotune_gemm_backends": "CPP",
    },
}


class Chain(nn.Module):
    """``count`` bias-free Linear layers of one shape, each applied to the same input."""

    def __init__(self, layers: list[nn.Module]):
        super().__init__()
        self.layers = nn.ModuleList(layers)

    def forward(self, x: Tensor) -> list[Tensor]:
        return [layer(x) for layer in self.layers]


def build_hand_kernel(build_directory: str | None = None) -> tuple[Any, str]:
    """The hand-written GEMV's extension, or None and why not (no AVX512-BF16, or no compiler). Built in
    ``build_directory`` (default: torch's extension cache, where a killed build leaves its lock behind)."""
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return None, "no /proc/cpuinfo to check for AVX512-BF16"
    if "avx512_bf16" not in flags:
        return None, "this CPU has no AVX512-BF16"
    from torch.utils.cpp_extension import load

    source = Path(__file__).resolve().parent / "gemv_avx512bf16.cpp"
    isa = ["-mavx512f", "-mavx512bw", "-mavx512vl", "-mavx512bf16"]
    try:
        return load(
            "lift_gemv_avx512bf16",
            [str(source)],
            extra_cflags=["-O3", "-fopenmp", *isa],
            extra_ldflags=["-fopenmp"],
            build_directory=build_directory,
        ), ""
    except Exception as err:  # a missing compiler or ninja: report, and compare the rest
        return None, f"building {source.name} failed: {err}"


def measure(
    n: int, k: int, count: int, repeats: int, floor: tuple[Callable[[], Any], int], hand: Any = None
) -> tuple[dict[str, float], dict[str, float], dict[str, float], float]:
    """Seconds per chain of ``count`` GEMVs of one shape, per kernel, each run in alternation with the
    packed layer (its ratio to packed is measured side by side); each kernel's largest difference from the
    packed layer's outputs; and the packed chain's bandwidth over the ``floor`` GEMV's (a function and
    its weight's bytes), run in alternation too."""
    plain = Chain([nn.Linear(k, n, bias=False) for _ in range(count)]).bfloat16().eval()
    x = torch.randn(1, k, dtype=torch.bfloat16)
    with torch.no_grad():
        packed_chain = Chain([packed.PackedLinear(layer) for layer in plain.layers])
        ref = packed_chain(x)
        times = interleaved_times(
            {PACKED: lambda: packed_chain(x), "F.linear": lambda: plain(x), "floor": floor[0]}, repeats
        )
        over_floor = count * n * k * 2 / times[PACKED] / (floor[1] / times.pop("floor"))
        ratios = {label: t / times[PACKED] for label, t in times.items()}
        errors = {}

        def against_packed(label: str, fn: Callable[[], list[Tensor]]) -> None:
            """``fn``'s largest difference from the packed chain, and its time beside it."""
            errors[label] = max((a.float() - b.float()).abs().max().item() for a, b in zip(fn(), ref))
            pair = interleaved_times({PACKED: lambda: packed_chain(x), label: fn}, repeats)
            times[label], ratios[label] = pair[label], pair[label] / pair[PACKED]

        if hand is not None:
            weights = [layer.weight.contiguous() for layer in plain.layers]
            against_packed(HAND, lambda: [hand.gemv(w, x, w, 0) for w in weights])
            against_packed(
                HAND_PREFETCH,
                lambda: [hand.gemv(w, x, weights[(j + 1) % count], AHEAD) for j, w in enumerate(weights)],
            )
        for label, conf in INDUCTOR.items():
            # Built and timed under its configuration: a graph rebuilt outside it would be another kernel.
            torch._dynamo.reset()
            with inductor_config.patch(conf):
                compiled = torch.compile(Chain(list(plain.layers)))
                against_packed(label, lambda c=compiled: c(x))  # its first call builds the graph
        return times, ratios, errors, over_floor


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--mib", type=float, default=256, help="weights per shape, MiB")
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    if not packed.available():
        raise SystemExit("this CPU or torch build has no oneDNN packed bf16 linear: nothing to compare")
    setup_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {args.threads} threads, {args.mib:g} MiB of weights a shape")
    hand, why = build_hand_kernel()
    if hand is None:
        print(f"{HAND}: skipped ({why})")
    floor_kernels, floor_bytes = floor_gemvs("cpu")
    floor = (floor_kernels["packed"], floor_bytes)
    for name, (n, k) in SHAPES.items():
        count = max(4, int(args.mib * 2**20 // (n * k * 2)))
        times, ratios, errors, over_floor = measure(n, k, count, args.repeats, floor, hand)
        nbytes = count * n * k * 2
        print(
            f"\n{name}: {n} x {k} ({n * k * 2 / 2**20:.1f} MiB), {count} weights; packed streams at "
            f"{over_floor:.2f}x the bandwidth of one 512 MiB weight (the floor's GEMV), alternating"
        )
        for label, t in times.items():
            err = f", max |diff| from packed {errors[label]:.1e}" if label in errors else ""
            print(
                f"  {label:44s} {t / count * 1e6:7.0f} us a GEMV  {nbytes / t / 1e9:5.1f} GB/s  "
                f"{ratios[label]:5.2f}x packed{err}"
            )


if __name__ == "__main__":
    main()
