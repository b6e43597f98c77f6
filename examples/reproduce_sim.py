"""Reproduce the paper's comparison (performance curves, Q1/Q2/Q4; generalisation, Q3) in the sim.

    .venv/bin/python examples/reproduce_sim.py                         # book_insertion, ~1 hour on 2 CPU cores
    .venv/bin/python examples/reproduce_sim.py --task hanoi_ring
    .venv/bin/python examples/reproduce_sim.py --quick                 # smoke-test budget, a few minutes

Pipeline, all with the tiny model and 32 px wrist images:
1. data: scripted-expert episodes -- D_v in the *handheld* embodiment (vision only, has_force = 0), extra
   handheld data and *robot* demos (with force), each of the online sample budget, for the offline baselines;
2. stage one: LIFT trained on D_v with force masked (its pi0.5 part is the vision-only model);
3. stage two, the five variants with the same budget and seeds (presets in configs/dagger/):
   pi0.5 + online DAgger, LIFT single-frame + online DAgger, LIFT offline, pi0.5 offline, LIFT;
4. every published checkpoint scored with twenty rollouts (the paper: ten), against its online samples;
5. the final LIFT checkpoint under the shifted conditions.

Writes results/<task>_curves.png, results/<task>_summary.md and results/<task>.json. Resumable: finished
steps are skipped when their outputs exist (delete --out to start over).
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


def stage_one(task: str, data: Path, out: Path, steps: int, logs: Path) -> Path:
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
            f"--save_freq={steps}",
            "--batch_size=16",
            "--policy.optimizer_lr=1e-3",
            "--policy.force_scale=10.0",
            f"--output_dir={out}",
            "--log_freq=100",
            "--wandb.enable=false",
            "--num_workers=0",
        ],
        logs / "stage1.log",
    )
    return ckpt


def run_variant(name: str, task: str, base: Path, b: dict[str, int], stage1: Path, logs: Path) -> Path:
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


def plot(task: str, curves: dict, markers: dict, path: Path, evals: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name, pts in curves.items():
        xs, ys = zip(*pts, strict=True)
        ax.plot(xs, ys, marker="o", label=VARIANTS[name][0])
    for name, (x, y) in markers.items():
        ax.scatter([x], [y], marker="*", s=160, zorder=5, label=VARIANTS[name][0] + " (offline)")
    ax.set_xlabel("online samples (#)")
    ax.set_ylabel(f"graded score (mean of {evals} rollouts)")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title(f"{task}: score vs online samples (sim, tiny model)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def summary_table(curves: dict, markers: dict) -> str:
    rows = [
        "| variant | peak score | samples to reach the peak | final score | mean over the online checkpoints |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, pts in curves.items():
        peak = max(y for _, y in pts)
        first = min(x for x, y in pts if y == peak)
        mean = statistics.mean(y for _, y in pts[1:]) if len(pts) > 1 else pts[0][1]
        rows.append(f"| {VARIANTS[name][0]} | {peak:.2f} | {first} | {pts[-1][1]:.2f} | {mean:.2f} |")
    for name, (x, y) in markers.items():
        rows.append(f"| {VARIANTS[name][0]} | {y:.2f} | {x} (offline, same budget) | {y:.2f} | - |")
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="book_insertion", choices=sorted(SHIFTS))
    parser.add_argument("--quick", action="store_true", help="smoke-test budget (minutes, not meaningful)")
    parser.add_argument("--out", default=None, help="work directory (default outputs/sim/<task>[_quick])")
    parser.add_argument("--results", default=str(REPO / "results"))
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS))
    args = parser.parse_args()
    b = budget(args.quick)
    task = args.task
    base = Path(args.out or REPO / "outputs" / "sim" / (task + ("_quick" if args.quick else "")))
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
    stage1 = stage_one(task, data, base / "stage1", b["stage1_steps"], logs)

    cache_path = base / "scores.json"
    cache = json.loads(cache_path.read_text()) if cache_path.exists() else {}
    curves: dict[str, list[tuple[int, float]]] = {}
    markers: dict[str, tuple[int, float]] = {}
    for name in args.variants:
        label, online = VARIANTS[name]
        log(f"3/5 {label}")
        workdir = run_variant(name, task, base, b, stage1, logs)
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

    tag = task + ("_quick" if args.quick else "")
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
        f"# {task}: the five variants in sim ({'quick smoke budget' if args.quick else 'full budget'})\n\n"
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
        + f"Wall time of this invocation: {(time.time() - start) / 60:.0f} min (steps whose outputs existed "
        "were skipped).\n"
    )
    (results / f"{tag}_summary.md").write_text(md)
    (results / f"{tag}.json").write_text(
        json.dumps(
            {
                "budget": b,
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
