"""The quick forms' wall times on a busy machine, against the times the docs state (issue goal: <= 2x).

Each quick form runs from nothing in a scratch directory while ``--load`` busy processes keep the machine's
load average near the target (spinners = target - 1, the form itself being about one); the 1-minute load
average is sampled during each run and reported beside its time. Printed per form: seconds, the stated
time, their ratio, the load it ran under. ``lift-dagger --tiny`` with ``evaluation.every`` is reported as a
ratio to the plain ``--tiny`` run measured in the same invocation. ``--idle_first`` also runs each form
on the idle machine first and prints loaded / idle side by side (the stated times were measured on other
machines).

    python benchmarks/quick_forms.py --load 4                   # all four forms, about 10 min on 2 cores
    python benchmarks/quick_forms.py --load 0 --forms positive_control
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
# The time each form's docs state (CONTRIBUTING.md, "Timings of the quick forms"), in seconds.
STATED = {"positive_control": 42.0, "reproduce_sim": 194.0, "lift_dagger_tiny": 126.0}
FORMS = {
    "positive_control": [
        str(BIN / "python"), str(REPO / "examples/positive_control.py"), "--quick", "--modes", "reactive",
        "none", "--seeds", "0", "--out", "pc", "--results", "pc_results",
    ],
    "reproduce_sim": [
        str(BIN / "python"), str(REPO / "examples/reproduce_sim.py"), "--quick", "--out", "rs", "--results",
        "rs_results",
    ],
    "lift_dagger_tiny": [str(BIN / "lift-dagger"), "--config", "configs/dagger/lift.json", "--tiny"],
    "lift_dagger_tiny_eval": [
        str(BIN / "lift-dagger"), "--config", "configs/dagger/lift.json", "--tiny", "--set",
        "evaluation.every=10", "--set", "workdir=outputs/eval_tiny",
    ],
}  # fmt: skip


def _spin() -> None:
    while True:
        pass


def run_form(name: str, scratch: Path) -> tuple[float, float]:
    """One form from nothing in ``scratch``: its wall seconds and the mean 1-minute load while it ran."""
    (scratch / "configs").symlink_to(REPO / "configs")
    loads: list[float] = []
    done = threading.Event()

    def sample() -> None:
        while not done.wait(5.0):
            loads.append(os.getloadavg()[0])

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    start = time.perf_counter()
    with open(scratch / "log.txt", "w") as log:
        proc = subprocess.run(FORMS[name], cwd=scratch, stdout=log, stderr=subprocess.STDOUT)
    seconds = time.perf_counter() - start
    done.set()
    if proc.returncode != 0:
        raise SystemExit(f"{name} exited {proc.returncode}: see {scratch / 'log.txt'}")
    return seconds, statistics.fmean(loads) if loads else os.getloadavg()[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--load", type=float, default=4.0, help="target load average (0: none added)")
    parser.add_argument("--forms", nargs="*", default=list(FORMS), choices=list(FORMS))
    parser.add_argument("--json", default=None, help="also write the results here")
    parser.add_argument(
        "--idle_first", action="store_true", help="run each form idle first, for a loaded / idle ratio"
    )
    args = parser.parse_args()
    idle: dict[str, float] = {}
    if args.idle_first:
        for name in args.forms:
            with tempfile.TemporaryDirectory(prefix=f"quick_{name}_") as tmp:
                print(f"{name}: running idle ...", flush=True)
                idle[name], load = run_form(name, Path(tmp))
            print(f"{name}: {idle[name]:.0f} s idle (load {load:.1f})", flush=True)
    spinners = [mp.Process(target=_spin, daemon=True) for _ in range(max(0, round(args.load) - 1))]
    for p in spinners:
        p.start()
    if spinners:
        print(f"{len(spinners)} busy processes; waiting 60 s for the load average to rise", flush=True)
        time.sleep(60)
    results = {}
    try:
        for name in args.forms:
            with tempfile.TemporaryDirectory(prefix=f"quick_{name}_") as tmp:
                print(f"{name}: running ...", flush=True)
                seconds, load = run_form(name, Path(tmp))
            results[name] = {"seconds": round(seconds, 1), "load": round(load, 2)}
            stated = STATED.get(name)
            if stated is None and "lift_dagger_tiny" in results:
                base = results["lift_dagger_tiny"]["seconds"]
                line = f"{seconds / base:.2f}x the plain --tiny run of this invocation ({base:.0f} s)"
            elif stated is not None:
                line = f"stated {stated:.0f} s, ratio {seconds / stated:.2f}x (goal <= 2x)"
                results[name]["ratio_to_stated"] = round(seconds / stated, 2)
            else:
                line = "no stated time"
            if name in idle:
                results[name]["idle_seconds"] = round(idle[name], 1)
                line += f"; loaded / idle {seconds / idle[name]:.2f}x (idle {idle[name]:.0f} s)"
            print(f"{name}: {seconds:.0f} s at load {load:.1f}; {line}", flush=True)
    finally:
        for p in spinners:
            p.terminate()
    if args.json:
        Path(args.json).write_text(json.dumps({"target_load": args.load, "cpus": os.cpu_count(), **results}))


if __name__ == "__main__":
    main()
