"""``lift-train`` on 2 torchrun processes against 1 process at the same global batch (samples per second).

Both train the tiny LIFT (``configs/policy/lift_tiny.json``) on the same synthetic D_v + D_f with the 1:1 mix:
2 ranks x ``--batch`` against 1 process accumulating 2 micro-batches of ``--batch``, so every update sees the
same global batch. Printed: each run's training samples per second (LeRobot's own step rate, from its progress
bar, times the samples a step takes) and their ratio. On a 2-core machine the 2-process run shares the cores the
1-process run has alone: the ratio there is a correctness run of the distributed path, not a speed claim.

Run::

    python benchmarks/distributed_train.py                      # 20 updates of 2 x 8
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

from _common import device_name, print_table, save_results, setup_threads

from lerobot_lift.threads import child_env

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str], ranks: int, threads: int) -> float:
    """Loop steps per second of one run (its progress bar's final rate)."""
    launcher = (
        [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={ranks}"]
        if ranks > 1
        else [sys.executable]
    )
    env = child_env(threads, {**os.environ, "HF_HUB_OFFLINE": "1"})  # torchrun keeps it for each rank
    proc = subprocess.run(
        [*launcher, "-m", "lerobot_lift.scripts.lift_train", *args], env=env, capture_output=True, text=True
    )
    if proc.returncode != 0:
        raise SystemExit(proc.stderr[-4000:])
    rates = re.findall(r"Training: 100%.*?([0-9.]+)(s/step|step/s)\]", proc.stdout + proc.stderr)
    if not rates:
        raise SystemExit("no progress bar rate in the output:\n" + proc.stderr[-3000:])
    value, unit = rates[-1]
    return float(value) if unit == "step/s" else 1.0 / float(value)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--updates", type=int, default=20)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process")
    args = parser.parse_args()
    setup_threads(args.threads)
    from lerobot_lift.data.synthetic import make_force_dataset, make_vision_dataset

    root = Path(tempfile.mkdtemp(prefix="distributed_train_"))
    cams = {"wrist": (16, 16, 3)}
    make_vision_dataset(root / "dv", (40, 40), cameras=cams, state_dim=8, action_dim=7)
    make_force_dataset(root / "df", (40, 40), cameras=cams, state_dim=8, action_dim=7)
    common = [
        "--policy.type=lift",
        f"--config_path={ROOT / 'configs/policy/lift_tiny.json'}",
        "--dataset.repo_id=synthetic/d_v",
        f"--dataset.root={root / 'dv'}",
        "--dataset.video_backend=pyav",
        "--online.repo_id=synthetic/d_f",
        f"--online.root={root / 'df'}",
        f"--batch_size={args.batch}",
        "--num_workers=0",
        "--trackio.enable=false",
        "--save_checkpoint=false",
    ]
    one = _run(
        [
            *common,
            f"--steps={2 * args.updates}",
            "--accelerator.gradient_accumulation.steps=2",
            f"--output_dir={root / 'one'}",
        ],
        1,
        args.threads,
    )
    two = _run([*common, f"--steps={args.updates}", f"--output_dir={root / 'two'}"], 2, args.threads)
    one_sps, two_sps = one * args.batch, two * 2 * args.batch  # a 1-process step is one micro-batch
    print_table(
        f"lift-train, tiny LIFT, global batch 2 x {args.batch}, {args.updates} updates, {device_name()}",
        [
            ("1 process (2 micro-batches / update)", f"{one_sps:.1f} samples/s"),
            ("2 processes (torchrun, gloo)", f"{two_sps:.1f} samples/s"),
            ("2 processes / 1 process", f"{two_sps / one_sps:.2f}x"),
            (
                "cores",
                f"{os.cpu_count()} (both runs on the same cores: a correctness run, not a speed claim)",
            ),
        ],
    )
    path = save_results(
        "distributed_train",
        {
            "device": device_name(),
            "updates": args.updates,
            "global_batch": 2 * args.batch,
            "one_process_samples_per_s": one_sps,
            "two_process_samples_per_s": two_sps,
            "ratio": two_sps / one_sps,
            "threads_per_process": args.threads,
        },
    )
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
