"""Reproduce the paper's comparison (performance curves, Q1/Q2/Q4; generalisation, Q3) in the sim.

    .venv/bin/python examples/reproduce_sim.py                         # book_insertion, 8 presets, one seed
    .venv/bin/python examples/reproduce_sim.py --task hanoi_ring
    .venv/bin/python examples/reproduce_sim.py --quick                 # smoke run: pi05_dagger and lift, minutes
    .venv/bin/python examples/reproduce_sim.py --seed 1                # another training seed
    .venv/bin/python examples/reproduce_sim.py --aggregate             # pool the seeds in results/
    .venv/bin/python examples/reproduce_sim.py --seed 3 --per_seed_episodes --out outputs/sim/v3_seed3 \
        --results results/book_v3                                      # seed 3 on its own episodes

Pipeline, all with the tiny model, 64 px wrist images and latency offset 0:
1. data: scripted-expert episodes -- D_v in the *handheld* embodiment (vision only, has_force = 0), extra
   handheld data and *robot* demos (with force), each of the online sample budget, for the offline baselines;
2. stage one: LIFT trained on D_v with force masked (its pi0.5 part is the vision-only model);
3. stage two, the five variants, LIFT and pi0.5 + online DAgger with the adaptive (SOP) sampler and LIFT
   refreshed from the newest force frame only (the other reading of the single-frame ablation), same
   budget and seeds (presets in configs/dagger/):
   pi0.5 + online DAgger, LIFT single-frame + online DAgger, LIFT offline, pi0.5 offline, LIFT, LIFT-SOP,
   LIFT newest-frame, pi0.5 + online DAgger SOP;
4. every published checkpoint scored with twenty rollouts (the paper: ten), against its online samples;
5. the final LIFT checkpoint under the shifted conditions.

Writes results/<task>_curves.png, results/<task>_summary.md and results/<task>.json (`<task>_seed<S>_*` for
seed S > 0). Resumable: finished steps are skipped when their outputs exist (delete --out to start over).

`--seed S` is a training seed: it shifts the seeds of stage one, the learners and the actors' rollouts. The
data (collected with fixed seeds, so identical for every S) and the evaluation episodes stay the same, so
seeds differ only in training. With `--per_seed_episodes`, seed S is scored on its own evaluation episodes
instead (from 10000 + 1000 S; seed 0's are the shared ones), every variant of the seed on the same ones, so
an interval over seeds covers the draw of episodes too. The choice is recorded in the work directory
(settings.json) and the seed's report (per_seed_episodes), and each refuses a run with the other: give
another --out and --results. `--aggregate` pools every seed found in results/ into
results/<task>_seeds_summary.md and results/<task>_seeds_curves.png (seeds of one choice only).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lerobot_lift.experiments.sim_comparison import QUICK_VARIANTS, SHIFTS, VARIANTS, aggregate, reproduce
from lerobot_lift.threads import pin_threads

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="book_insertion", choices=sorted(SHIFTS))
    parser.add_argument("--quick", action="store_true", help="smoke-test budget (minutes, not meaningful)")
    parser.add_argument("--out", default=None, help="work directory (default outputs/sim/<task>[_quick])")
    parser.add_argument(
        "--results",
        default=None,
        help="where the reports go (default results/; with --quick outputs/quick/results/, never the committed ones)",
    )
    parser.add_argument(
        "--variants",
        nargs="*",
        choices=list(VARIANTS),
        default=None,
        help=f"presets to run (default: all; with --quick: {' '.join(QUICK_VARIANTS)})",
    )
    parser.add_argument("--seed", type=int, default=0, help="training seed (0: the presets' seeds)")
    parser.add_argument("--aggregate", action="store_true", help="pool the seeds in --results, run nothing")
    parser.add_argument(
        "--per_seed_episodes",
        action="store_true",
        help="score seed S on its own evaluation episodes (from 10000 + 1000 S), not on those every seed "
        "shares (from 10000, the default); recorded, and a work directory or report of the other choice "
        "refuses the run",
    )
    args = parser.parse_args()
    if args.per_seed_episodes and not args.aggregate and not (args.results and args.out):
        # The committed results/ hold the shared-episode seeds: a per-seed one there would stop them pooling.
        parser.error("--per_seed_episodes makes another study: give it its own --out and --results")
    if args.results is None:
        args.results = str(REPO / ("outputs/quick/results" if args.quick else "results"))
        if args.quick:
            print(
                f"--quick: the reports go to {args.results} (a scratch directory, not results/)", flush=True
            )
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    # The rule of lerobot_lift.threads; each step's subprocess (lift-collect, lift-train, lift-dagger, which
    # divides it among its processes) is given the same count.
    # The same count on the same machine, whatever else runs: reproducible. --quick (numbers that mean
    # nothing) takes the free cores instead, which is what is fast on a busy machine.
    pin_threads(use_load=args.quick)
    budget_tag = args.task + ("_quick" if args.quick else "")
    if args.aggregate:
        if args.per_seed_episodes:
            parser.error(
                "--aggregate reads each report's own choice of evaluation episodes; drop --per_seed_episodes"
            )
        try:
            aggregate(budget_tag, Path(args.results))
        except ValueError as err:
            parser.error(str(err))
        return
    tag = budget_tag + (f"_seed{args.seed}" if args.seed else "")
    base = Path(args.out or REPO / "outputs" / "sim" / tag)
    variants = args.variants or list(QUICK_VARIANTS if args.quick else VARIANTS)
    reproduce(
        args.task,
        args.quick,
        args.seed,
        variants,
        base,
        Path(args.results),
        REPO / "configs",
        per_seed_episodes=args.per_seed_episodes,
    )


if __name__ == "__main__":
    main()
