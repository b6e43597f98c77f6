"""Reproduce the paper's comparison (performance curves, Q1/Q2/Q4; generalisation, Q3) in the sim.

    .venv/bin/python examples/reproduce_sim.py                         # book_insertion, ~1 hour on 2 CPU cores
    .venv/bin/python examples/reproduce_sim.py --task hanoi_ring
    .venv/bin/python examples/reproduce_sim.py --quick                 # smoke-test budget, a few minutes
    .venv/bin/python examples/reproduce_sim.py --seed 1                # another training seed
    .venv/bin/python examples/reproduce_sim.py --aggregate             # pool the seeds in results/

Pipeline, all with the tiny model and 32 px wrist images:
1. data: scripted-expert episodes -- D_v in the *handheld* embodiment (vision only, has_force = 0), extra
   handheld data and *robot* demos (with force), each of the online sample budget, for the offline baselines;
2. stage one: LIFT trained on D_v with force masked (its pi0.5 part is the vision-only model);
3. stage two, the five variants with the same budget and seeds (presets in configs/dagger/):
   pi0.5 + online DAgger, LIFT single-frame + online DAgger, LIFT offline, pi0.5 offline, LIFT;
4. every published checkpoint scored with twenty rollouts (the paper: ten), against its online samples;
5. the final LIFT checkpoint under the shifted conditions.

Writes results/<task>_curves.png, results/<task>_summary.md and results/<task>.json (`<task>_seed<S>_*` for
seed S > 0). Resumable: finished steps are skipped when their outputs exist (delete --out to start over).

`--seed S` is a training seed: it shifts the seeds of stage one, the learners and the actors' rollouts. The
data (collected with fixed seeds, so identical for every S) and the evaluation episodes stay the same, so
seeds differ only in training. `--aggregate` pools every seed found in results/ into
results/<task>_seeds_summary.md and results/<task>_seeds_curves.png.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
VARIANTS = {  # preset -> (label, online?)
    "pi05_dagger": ("pi0.5 w/ online DAgger", True),
    "lift_single_frame": ("LIFT w/o reactive force injection", True),
    "lift_offline": ("LIFT w/o online DAgger", False),
    "pi05_offline": ("pi0.5 w/ offline handheld data", False),
    "lift": ("LIFT", True),
}
SHIFTS = {
    "towel_fold": ("blue_towel", "alt_tablecloth", "purple_light"),
    "book_insertion": ("grey_book", "alt_tablecloth", "purple_light"),
    "hanoi_ring": ("alt_tablecloth", "purple_light"),
}


def budget(quick: bool) -> dict[str, int]:
    if quick:
        return dict(dv_episodes=6, stage1_steps=60, online=120, per_ckpt=40, push_every=20, steps=80, evals=2)
    return dict(
        dv_episodes=40, stage1_steps=1500, online=1200, per_ckpt=150, push_every=100, steps=1400, evals=20
    )


def bin_(name: str) -> str:
    return str(Path(sys.executable).parent / name)


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def run(cmd: list[str], logfile: Path) -> None:
    log(" ".join(cmd[:3]) + " ... (log: " + str(logfile) + ")")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "PYTHONUNBUFFERED": "1"}
    with open(logfile, "a") as f:
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env).returncode
    if rc != 0:
        tail = "\n".join(logfile.read_text(errors="replace").splitlines()[-30:])
        raise SystemExit(f"{cmd[0]} failed ({rc}); last lines of {logfile}:\n{tail}")


def collect(
    task: str, embodiment: str, root: Path, repo_id: str, episodes: int, seed: int, logs: Path
) -> None:
    if (root / "meta" / "info.json").exists():
        return
    run(
        [
            bin_("lift-collect"),
            f"--task={task}",
            f"--embodiment={embodiment}",
            f"--num_episodes={episodes}",
            f"--root={root}",
            f"--repo_id={repo_id}",
            f"--seed={seed}",
            "--image_size=32",
            "--use_videos=false",
        ],
        logs / f"collect_{root.name}.log",
    )


def frames_of(root: Path) -> int:
    return int(json.loads((root / "meta" / "info.json").read_text())["total_frames"])


def stage_one(task: str, data: Path, out: Path, steps: int, logs: Path, seed: int) -> Path:
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    if ckpt.exists():
        return ckpt
    run(
        [
            bin_("lift-train"),
            "--policy.type=lift",
            f"--config_path={REPO / 'configs/policy/lift_tiny.json'}",
            f"--dataset.repo_id=local/{task}_handheld",
            f"--dataset.root={data / 'handheld'}",
            "--dataset.video_backend=pyav",
            f"--steps={steps}",
            f"--seed={1000 + seed}",  # lerobot-train's default is 1000
            f"--save_freq={steps}",
            "--batch_size=16",
            "--policy.optimizer_lr=1e-3",
            "--policy.force_scale=10.0",
            f"--output_dir={out}",
            "--log_freq=100",
            "--trackio.enable=false",
            "--num_workers=0",
        ],
        logs / "stage1.log",
    )
    return ckpt


def run_variant(
    name: str, task: str, base: Path, b: dict[str, int], stage1: Path, logs: Path, seed: int
) -> Path:
    workdir = base / "runs" / name
    data = base / "data"
    sets = {
        "task": task,
        "workdir": str(workdir),
        "offline": {"repo_id": f"local/{task}_handheld", "root": str(data / "handheld")},
        "initial_policy": str(stage1),
        "online_repo_id": f"local/{task}_online_{name}",
        "learner.steps": b["steps"],
        "learner.push_every": b["push_every"],
        "learner.keep_checkpoints": 0,
        "actor.max_online_samples": b["online"],
        "actor.samples_per_checkpoint": b["per_ckpt"],
        "actor.max_steps": 300,
    }
    preset = json.loads((REPO / "configs" / "dagger" / f"{name}.json").read_text())
    if seed:  # seed 0 keeps the presets' seeds; rollout seeds stay clear of collection and evaluation ones
        sets["learner.seed"] = preset["learner"]["seed"] + seed
        sets["actor.seed"] = preset["actor"]["seed"] + 20_000 * seed
    if preset.get("offline_force_data"):
        kind = "robot_demos" if name == "lift_offline" else "handheld_extra"
        sets["offline_force_data"] = {"repo_id": f"local/{task}_{kind}", "root": str(data / kind)}
    if not _finished(workdir, VARIANTS[name][1], b):
        args = [
            bin_("lift-dagger"),
            f"--config={REPO / 'configs' / 'dagger' / f'{name}.json'}",
            "--interval=30",
        ]
        args += [f"--set={k}={json.dumps(v)}" for k, v in sets.items()]
        run(args, logs / f"{name}.log")
    return workdir


def _finished(workdir: Path, online: bool, b: dict[str, int]) -> bool:
    """Online: the actor spent the budget; offline: the learner reached its steps."""
    if online:
        summary = workdir / "actor" / "actor_summary.json"
        return summary.exists() and json.loads(summary.read_text())["online_samples"] >= b["online"]
    last = workdir / "learner" / "checkpoints" / "last"
    return last.exists() and int(last.resolve().name) >= b["steps"]


def checkpoints_with_samples(workdir: Path) -> list[tuple[int, int, Path]]:
    """(learner step, online samples it had trained on, checkpoint path) for every published checkpoint."""
    from lerobot_lift.online.status import read_jsonl

    trace = {
        int(r["step"]): int(r.get("online_frames", 0)) for r in read_jsonl(workdir / "learner_trace.jsonl")
    }
    out = []
    for ckpt in sorted((workdir / "checkpoints").glob("step_*")):
        step = int(ckpt.name.split("_")[1])
        out.append((step, trace.get(step, max(trace.values(), default=0)), ckpt / "pretrained_model"))
    return out


def score(path: Path, task: str, overrides: dict[str, Any], n: int, cache: dict, key: str, **env) -> dict:
    from lerobot_lift.online.evaluate import evaluate_checkpoint

    if key not in cache:
        res = evaluate_checkpoint(
            path, task, {"image_size": 32, **env}, n_rollouts=n, overrides=overrides, max_steps=300
        )
        cache[key] = res.to_dict()
        log(f"  {key}: score {res.mean_score:.2f}, success {res.success_rate:.0%} ({res.seconds:.0f} s)")
    return cache[key]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save_plot(fig, ax, title: str, ylabel: str, path: Path, legend_size: int) -> None:
    """The axes and file settings every score-vs-samples plot shares."""
    ax.set_xlabel("online samples (#)")
    ax.set_ylabel(ylabel)
    ax.set_ylim(-0.05, 1.05)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=legend_size, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    _pyplot().close(fig)


def plot(task: str, curves: dict, markers: dict, path: Path, evals: int) -> None:
    fig, ax = _pyplot().subplots(figsize=(7, 4.2))
    for name, pts in curves.items():
        xs, ys = zip(*pts, strict=True)
        ax.plot(xs, ys, marker="o", label=VARIANTS[name][0])
    for name, (x, y) in markers.items():
        ax.scatter([x], [y], marker="*", s=160, zorder=5, label=VARIANTS[name][0] + " (offline)")
    title = f"{task}: score vs online samples (sim, tiny model)"
    _save_plot(fig, ax, title, f"graded score (mean of {evals} rollouts)", path, legend_size=8)


def _curve_stats(pts: list) -> tuple[float, float, float]:
    """(mean over the online checkpoints, peak, final) of one curve; its first point is stage one."""
    mean = statistics.mean(y for _, y in pts[1:]) if len(pts) > 1 else pts[0][1]
    return mean, max(y for _, y in pts), pts[-1][1]


def summary_table(curves: dict, markers: dict) -> str:
    rows = [
        "| variant | peak score | samples to reach the peak | final score | mean over the online checkpoints |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, pts in curves.items():
        mean, peak, final = _curve_stats(pts)
        first = min(x for x, y in pts if y == peak)
        rows.append(f"| {VARIANTS[name][0]} | {peak:.2f} | {first} | {final:.2f} | {mean:.2f} |")
    for name, (x, y) in markers.items():
        rows.append(f"| {VARIANTS[name][0]} | {y:.2f} | {x} (offline, same budget) | {y:.2f} | - |")
    return "\n".join(rows)


def _add_wall_time(base: Path, seconds: float) -> float:
    """Wall time summed over the invocations that built `base` (a resumed run skips finished steps)."""
    path = base / "wall_time.json"
    total = (json.loads(path.read_text())["seconds"] if path.exists() else 0.0) + seconds
    path.write_text(json.dumps({"seconds": total}))
    return total


def _seed_results(tag: str, results: Path) -> dict[int, dict]:
    found = {}
    for path in [results / f"{tag}.json", *sorted(results.glob(f"{tag}_seed*.json"))]:
        if path.exists():
            data = json.loads(path.read_text())
            found[int(data.get("seed", 0))] = data
    return found


def _on_grid(pts: list, grid: list[int]) -> list[float]:
    """A curve (samples, score) with repeated sample counts averaged, interpolated linearly onto `grid`."""
    import numpy as np

    by_x: dict[int, list[float]] = {}
    for x, y in pts:
        by_x.setdefault(int(x), []).append(float(y))
    xs = sorted(by_x)
    return [float(v) for v in np.interp(grid, xs, [statistics.mean(by_x[x]) for x in xs])]


def _mean_sd(values: list[float]) -> str:
    if len(values) < 2:
        return f"{values[0]:.2f}"
    return f"{statistics.mean(values):.2f} ± {statistics.stdev(values):.2f}"


def _outcomes_table(runs: dict[int, dict], early: int = 5) -> str:
    """How rollouts ended, per variant, pooled over seeds: online checkpoints (step > 0), or offline finals."""
    counts: dict[str, dict[str, int]] = {}
    early_sides: dict[str, int] = {}
    for run in runs.values():
        for key, res in run["scores"].items():
            name, _, at = key.partition("@")
            if name not in VARIANTS or not (at == "final" or (at.isdigit() and int(at) > 0)):
                continue
            c = counts.setdefault(name, {})
            for reason, steps in zip(res.get("reasons", []), res.get("steps", []), strict=True):
                c[reason] = c.get(reason, 0) + 1
                if reason == "side_collision" and steps <= early:
                    early_sides[name] = early_sides.get(name, 0) + 1
    if not counts:
        return ""
    reasons = sorted({r for c in counts.values() for r in c}, key=lambda r: (r != "success", r))
    rows = [
        "| variant | rollouts | " + " | ".join(reasons) + f" | side collisions by step {early} |",
        "| --- | --- |" + " --- |" * (len(reasons) + 1),
    ]
    for name in (n for n in VARIANTS if n in counts):
        c = counts[name]
        n = sum(c.values())
        cells = " | ".join(f"{c.get(r, 0) / n:.0%}" for r in reasons)
        rows.append(f"| {VARIANTS[name][0]} | {n} | {cells} | {early_sides.get(name, 0) / n:.0%} |")
    return (
        "\n## How the rollouts ended (all seeds, online checkpoints or offline finals)\n\n"
        + "\n".join(rows)
        + "\n"
    )


def aggregate(tag: str, results: Path) -> None:
    """Pool every training seed of one task: per-seed and across-seed statistics, and a plot."""
    plt = _pyplot()
    runs = _seed_results(tag, results)
    if not runs:
        raise SystemExit(
            f"no results/{tag}.json or results/{tag}_seed*.json in {results}: run the seeds first"
        )
    seeds = sorted(runs)
    online = max(r["budget"]["online"] for r in runs.values())
    grid = list(range(0, online + 1, max(1, online // 8)))
    rows = [
        "| variant | mean over online checkpoints | peak | final | per seed (mean over online checkpoints) |",
        "| --- | --- | --- | --- | --- |",
    ]
    fig, ax = plt.subplots(figsize=(7, 4.2))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    per_seed_mean: dict[str, dict[int, float]] = {}
    for k, name in enumerate(VARIANTS):
        label, is_online = VARIANTS[name]
        colour = colours[k % len(colours)]
        if is_online:
            have = [s for s in seeds if name in runs[s]["curves"]]
            if not have:
                continue
            stats = {s: _curve_stats(runs[s]["curves"][name]) for s in have}
            per_seed_mean[name] = {s: v[0] for s, v in stats.items()}
            cells = [_mean_sd([stats[s][i] for s in have]) for i in range(3)]
            each = ", ".join(f"seed {s}: {stats[s][0]:.2f}" for s in have)
            rows.append(f"| {label} | {cells[0]} | {cells[1]} | {cells[2]} | {each} |")
            curves = [_on_grid(runs[s]["curves"][name], grid) for s in have]
            for c in curves:
                ax.plot(grid, c, color=colour, alpha=0.3, linewidth=1)
            ax.plot(
                grid,
                [statistics.mean(v) for v in zip(*curves, strict=True)],
                color=colour,
                marker="o",
                label=f"{label} (mean of {len(have)})",
            )
        else:
            have = [s for s in seeds if name in runs[s]["markers"]]
            if not have:
                continue
            vals = [runs[s]["markers"][name][1] for s in have]
            each = ", ".join(f"seed {s}: {v:.2f}" for s, v in zip(have, vals, strict=True))
            rows.append(f"| {label} (offline, same budget) | - | - | {_mean_sd(vals)} | {each} |")
            ax.scatter([online] * len(vals), vals, color=colour, marker="*", s=90, alpha=0.5)
            ax.scatter(
                [online],
                [statistics.mean(vals)],
                color=colour,
                marker="*",
                s=200,
                zorder=5,
                label=f"{label} (offline, mean)",
            )
    title = f"{tag}: {len(seeds)} training seeds (faint: each seed, bold: their mean)"
    _save_plot(fig, ax, title, "graded score", results / f"{tag}_seeds_curves.png", legend_size=7)

    paired = []
    if "lift" in per_seed_mean:
        for other in ("pi05_dagger", "lift_single_frame"):
            common = sorted(set(per_seed_mean["lift"]) & set(per_seed_mean.get(other, {})))
            if common:
                diffs = [per_seed_mean["lift"][s] - per_seed_mean[other][s] for s in common]
                paired.append(
                    f"- LIFT minus {VARIANTS[other][0]}, mean over online checkpoints, per seed: "
                    + ", ".join(f"{d:+.2f}" for d in diffs)
                    + f" (mean {statistics.mean(diffs):+.2f}; LIFT ahead in {sum(d > 0 for d in diffs)} of {len(diffs)})"
                )
    evals = sorted({r["budget"]["evals"] for r in runs.values()})
    md = (
        f"# {tag}: the five variants over {len(seeds)} training seeds ({', '.join(map(str, seeds))})\n\n"
        f"Per-seed runs: {', '.join(f'[seed {s}]({tag}{f"_seed{s}" if s else ""}_summary.md)' for s in seeds)}. "
        f"Every seed shares the data and the evaluation episodes ({'/'.join(map(str, evals))} rollouts per "
        "checkpoint); seeds differ in stage one, the learners and the actors' rollouts. Cells are mean ± "
        "standard deviation across seeds.\n\n"
        f"![curves]({tag}_seeds_curves.png)\n\n"
        + "\n".join(rows)
        + "\n\n"
        + "\n".join(paired)
        + "\n"
        + _outcomes_table(runs)
    )
    (results / f"{tag}_seeds_summary.md").write_text(md)
    log(f"done: {results / (tag + '_seeds_summary.md')}")
    print(md)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="book_insertion", choices=sorted(SHIFTS))
    parser.add_argument("--quick", action="store_true", help="smoke-test budget (minutes, not meaningful)")
    parser.add_argument("--out", default=None, help="work directory (default outputs/sim/<task>[_quick])")
    parser.add_argument("--results", default=str(REPO / "results"))
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS))
    parser.add_argument("--seed", type=int, default=0, help="training seed (0: the presets' seeds)")
    parser.add_argument("--aggregate", action="store_true", help="pool the seeds in --results, run nothing")
    args = parser.parse_args()
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    budget_tag = args.task + ("_quick" if args.quick else "")
    if args.aggregate:
        aggregate(budget_tag, Path(args.results))
        return
    b = budget(args.quick)
    task = args.task
    tag = budget_tag + (f"_seed{args.seed}" if args.seed else "")
    base = Path(args.out or REPO / "outputs" / "sim" / tag)
    logs = base / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    start = time.time()

    data = base / "data"
    log(f"1/5 data for {task}")
    collect(task, "handheld", data / "handheld", f"local/{task}_handheld", b["dv_episodes"], 0, logs)
    per_episode = max(1, frames_of(data / "handheld") // b["dv_episodes"])
    extra = max(1, -(-b["online"] // per_episode))  # episodes for the online budget in frames
    collect(task, "robot", data / "robot_demos", f"local/{task}_robot_demos", extra, 50_000, logs)
    collect(task, "handheld", data / "handheld_extra", f"local/{task}_handheld_extra", extra, 60_000, logs)

    log("2/5 stage one (LIFT on D_v, force masked)")
    stage1 = stage_one(task, data, base / "stage1", b["stage1_steps"], logs, args.seed)

    cache_path = base / "scores.json"
    cache = json.loads(cache_path.read_text()) if cache_path.exists() else {}
    curves: dict[str, list[tuple[int, float]]] = {}
    markers: dict[str, tuple[int, float]] = {}
    for name in args.variants:
        label, online = VARIANTS[name]
        log(f"3/5 {label}")
        workdir = run_variant(name, task, base, b, stage1, logs, args.seed)
        overrides = json.loads((REPO / "configs" / "dagger" / f"{name}.json").read_text())["policy_overrides"]
        log(f"4/5 scoring {label}")
        s0 = score(stage1, task, overrides, b["evals"], cache, f"{name}@0")
        if online:
            pts = [(0, s0["mean_score"])]
            for step, samples, path in checkpoints_with_samples(workdir):
                pts.append(
                    (samples, score(path, task, overrides, b["evals"], cache, f"{name}@{step}")["mean_score"])
                )
            curves[name] = pts
        else:
            final = checkpoints_with_samples(workdir)[-1]
            markers[name] = (
                b["online"],
                score(final[2], task, overrides, b["evals"], cache, f"{name}@final")["mean_score"],
            )
        cache_path.write_text(json.dumps(cache, indent=1))

    generalisation = {}
    if "lift" in args.variants:
        log("5/5 generalisation of the final LIFT checkpoint")
        final = checkpoints_with_samples(base / "runs" / "lift")[-1][2]
        generalisation["in-distribution"] = score(final, task, {}, b["evals"], cache, "lift@final_id")[
            "mean_score"
        ]
        for flag in SHIFTS[task]:
            generalisation[flag] = score(
                final, task, {}, b["evals"], cache, f"lift@final_{flag}", **{flag: True}
            )["mean_score"]
        cache_path.write_text(json.dumps(cache, indent=1))

    wall = _add_wall_time(base, time.time() - start)
    plot(task, curves, markers, results / f"{tag}_curves.png", b["evals"])
    table = summary_table(curves, markers)
    gen = "\n".join(f"| {k} | {v:.2f} |" for k, v in generalisation.items())
    errors = [
        statistics.stdev(r["scores"]) / math.sqrt(len(r["scores"]))
        for r in cache.values()
        if len(r["scores"]) > 1
    ]
    noise = (
        f"Standard error of one checkpoint's score: {statistics.mean(errors):.2f} on average.\n\n"
        if errors
        else ""
    )
    md = (
        f"# {task}: the five variants in sim ({'quick smoke budget' if args.quick else 'full budget'}, "
        f"training seed {args.seed})\n\n"
        f"Budget: {b['online']} online samples, {b['per_ckpt']} per checkpoint, learner push every "
        f"{b['push_every']} steps, {b['evals']} evaluation rollouts per checkpoint; D_v {frames_of(data / 'handheld')} "
        f"handheld frames; stage one {b['stage1_steps']} steps. Tiny model (dummy variant), 32 px wrist camera.\n\n"
        f"![curves]({tag}_curves.png)\n\n"
        "Points stacked at an online variant's last sample count are the learner's later checkpoints on the "
        "same data, published before the run ended.\n\n"
        f"{table}\n\n{noise}"
        + (
            f"## Generalisation of the final LIFT checkpoint\n\n| condition | score |\n| --- | --- |\n{gen}\n\n"
            if gen
            else ""
        )
        + f"Wall time: {wall / 60:.0f} min on this machine, summed over the invocations that built "
        f"{base.name}.\n"
    )
    (results / f"{tag}_summary.md").write_text(md)
    (results / f"{tag}.json").write_text(
        json.dumps(
            {
                "budget": b,
                "seed": args.seed,
                "wall_minutes": round(wall / 60, 1),
                "curves": curves,
                "markers": markers,
                "generalisation": generalisation,
                "scores": cache,
            },
            indent=1,
        )
    )
    log(f"done: {results / (tag + '_summary.md')}")
    print(md)


if __name__ == "__main__":
    main()
