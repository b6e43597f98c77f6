"""The positive control: offline behaviour cloning with and without force, where the sim makes force necessary.

    .venv/bin/python examples/positive_control.py --task book_insertion            # 4 modes x 3 seeds
    .venv/bin/python examples/positive_control.py --task hanoi_ring --seeds 0 1 2 --jobs 2
    .venv/bin/python examples/positive_control.py --quick                           # smoke run, minutes
    .venv/bin/python examples/positive_control.py --aggregate                       # the report only
    .venv/bin/python examples/positive_control.py --task hanoi_ring --episodes 300 --name hanoi_e300
    .venv/bin/python examples/positive_control.py --task hanoi_ring --compare hanoi_s5000:reactive reactive
    .venv/bin/python examples/positive_control.py --seeds 0 1 2 --per_seed_episodes --name book_v3

Per task: 100 robot demonstrations (with force) from the scripted expert, then per mode (reactive,
newest_frame, single_frame, none) and seed one tiny LIFT trained 2500 steps on them and scored on 20 evaluation episodes
(common random numbers: every run meets the same episodes and noise). One job takes about 10 minutes on a
2-core machine. A job's result is kept beside its checkpoint, so a rerun resumes; `--aggregate` writes
results/positive_control.{md,json,png}, with the scripted experts (force-using and force-blind) on the same
episodes for reference. The report keeps every run it pooled, so a study goes on from its committed report
on a machine without its work directory: new seeds are added to the report's runs. `--compare` pairs one
study's mode with another's (the same seeds and evaluation episodes) from their reports.

`--per_seed_episodes` scores seed s on its own 20 evaluation episodes (from 10000 + 1000 s) instead, every
mode of a seed on the same ones (the gaps stay paired), so an interval over seeds covers the draw of episodes
too; the scripted experts stay on the shared episodes (seed 0's), and the report says so. It is a study
setting (recorded as per_seed_episodes in the work directory's settings.json, each job's eval.json and the
report): it needs a --name, and a work directory or report of the other choice refuses the run.
"""

from __future__ import annotations

import argparse
import re
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from lerobot_lift import threads
from lerobot_lift.experiments import positive_control as pc

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", nargs="*", default=["book_insertion"], choices=pc.TASKS)
    parser.add_argument("--modes", nargs="*", default=list(pc.MODES), choices=pc.MODES)
    parser.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2])
    parser.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="jobs at once (each gets its share of $OMP_NUM_THREADS, else of the free cores: "
        "lerobot_lift.threads)",
    )
    parser.add_argument("--latency_offset", type=int, default=0)
    parser.add_argument(
        "--force_lr_scale",
        type=float,
        default=1.0,
        help="learning rate of the force path (GRU, cross attention) as a multiple of the rest's",
    )
    parser.add_argument(
        "--force_hidden_dim",
        type=int,
        default=None,
        help="width of the GRU force memory (default: half the action expert's width, 32 for lift_tiny)",
    )
    parser.add_argument(
        "--per_seed_episodes",
        action="store_true",
        help="score seed s on its own evaluation episodes (from 10000 + 1000 s), not every seed on the same "
        "ones (from 10000, the default); a study setting, recorded",
    )
    parser.add_argument("--episodes", type=int, default=None, help="robot demonstrations (default 100)")
    parser.add_argument("--steps", type=int, default=None, help="training steps per job (default 2500)")
    parser.add_argument(
        "--name",
        default=None,
        help="a study with other settings: work directory outputs/positive_control_NAME and reports "
        "results/positive_control_NAME.* (a work directory refuses settings it was not run with)",
    )
    parser.add_argument("--quick", action="store_true", help="smoke-test budget (minutes, not meaningful)")
    parser.add_argument(
        "--out", default=None, help="work directory (default outputs/positive_control[_NAME][_quick])"
    )
    parser.add_argument(
        "--results",
        default=None,
        help="where the reports go (default results/; with --quick outputs/quick/results/, never the committed ones)",
    )
    parser.add_argument("--aggregate", action="store_true", help="write the report from finished jobs only")
    parser.add_argument(
        "--compare",
        nargs=2,
        metavar="[NAME:]MODE",
        default=None,
        help="print the paired gap of one study's mode against another's from their reports, over the "
        "seeds both ran, on each --task (NAME: the study's --name; MODE alone: the default study), e.g. "
        "hanoi_s5000:reactive reactive",
    )
    args = parser.parse_args()
    if args.results is None:
        args.results = str(REPO / ("outputs/quick/results" if args.quick else "results"))
        if args.quick:
            print(
                f"--quick: the reports go to {args.results} (a scratch directory, not results/)", flush=True
            )
    if args.compare:
        given = [
            f
            for f, on in (
                ("--name", args.name),
                ("--aggregate", args.aggregate),
                ("--quick", args.quick),
                ("--per_seed_episodes", args.per_seed_episodes),
            )
            if on
        ]
        if given:
            parser.error(
                f"--compare reads two committed reports named in its arguments; drop {', '.join(given)}"
            )
        if not args.task:
            parser.error("--compare needs at least one --task")
        sides = [(side.rpartition(":")[0] or None, side.rpartition(":")[2]) for side in args.compare]
        try:
            for task in args.task:
                print(pc.compare(Path(args.results), task, *sides))
        except ValueError as err:
            parser.error(str(err))
        return
    if any(s < 0 for s in args.seeds):
        parser.error(f"--seeds must be >= 0, got {args.seeds}")
    if args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    if args.name is not None and not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_-]*", args.name):
        parser.error(f"--name must be letters, digits, '_' or '-', got {args.name!r}")
    try:
        policy = pc.PolicySettings(
            args.latency_offset, args.force_lr_scale, args.force_hidden_dim, args.per_seed_episodes
        )
    except ValueError as err:
        parser.error(f"--{err}")
    base = Path(args.out or REPO / "outputs" / pc.report_tag(args.name, args.quick))
    given = {"--episodes": args.episodes, "--steps": args.steps}
    if args.latency_offset:
        given["--latency_offset"] = args.latency_offset
    if args.force_lr_scale != 1:
        given["--force_lr_scale"] = args.force_lr_scale
    given["--force_hidden_dim"] = args.force_hidden_dim
    if args.per_seed_episodes:
        given["--per_seed_episodes"] = True
    given = {k: v for k, v in given.items() if v is not None}
    if args.aggregate and given:
        parser.error(f"--aggregate reports the settings the study was run with; drop {', '.join(given)}")
    if given and not args.name:
        # The default report (results/positive_control.*) is the default study's.
        parser.error(f"{', '.join(given)} make another study: give it a --name")
    if not args.aggregate:
        # A job's torch threads: this run's count divided among the jobs at once (a busy machine's OpenMP
        # threads spin at their barriers while their core runs something else, several times slower than
        # one). Decided before this process pins its own (the data, the expert references).
        # The same count on the same machine whatever else runs (the numbers depend on it), except for
        # --quick: a smoke run's numbers mean nothing, and on a busy machine the free cores are what is fast.
        per_job = threads.decide(share=args.jobs, use_load=args.quick)
        threads.pin_threads(use_load=args.quick)
        try:
            b = pc.budget(args.quick, args.episodes, args.steps)
            # Refused now, not hours later at the report (and before the work directory is claimed):
            # new seeds extend the report's runs.
            pc.published(Path(args.results), pc.report_tag(args.name, args.quick), b, policy)
            pc.claim_settings(base, b, policy, args.quick)
        except ValueError as err:
            parser.error(str(err))
        for task in args.task:  # data and expert references first: every job of a task shares them
            pc.collect_data(task, base, b)
            pc.expert_reference(task, base, args.quick)
        jobs = [(t, m, s) for t in args.task for s in args.seeds for m in args.modes]
        # Each job process pins its share; its lift-train subprocesses get the same (steps.run_logged).
        with ProcessPoolExecutor(args.jobs, initializer=threads.apply_threads, initargs=(per_job,)) as pool:
            futures = [
                pool.submit(pc.run_job, t, m, s, base, args.quick, REPO / "configs", policy, b)
                for t, m, s in jobs
            ]
            for f in futures:
                f.result()
    try:
        pc.aggregate(base, Path(args.results), args.quick, name=args.name)
    except ValueError as err:
        parser.error(str(err))


if __name__ == "__main__":
    main()
