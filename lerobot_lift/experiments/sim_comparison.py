"""The paper's comparison in the sim: five post-training variants (and three more), their curves, the generalisation check.

Pipeline (``examples/reproduce_sim.py`` runs it), all with the tiny model, 64 px wrist images and latency offset 0:

1. data: scripted-expert episodes -- D_v in the *handheld* embodiment (vision only, has_force = 0), extra
   handheld data and *robot* demos (with force), each of the online sample budget, for the offline
   baselines;
2. stage one: LIFT trained on D_v with force masked (its pi0.5 part is the vision-only model);
3. stage two, the five variants, LIFT and pi0.5 + DAgger with the adaptive (SOP) sampler and LIFT refreshed
   from the newest force frame only, with the same budget and seeds (presets in ``configs/dagger/``);
4. every published checkpoint scored (``budget["evals"]`` rollouts) against its online samples, on the
   evaluation episodes every seed shares or (``per_seed_episodes``) on the seed's own;
5. the final LIFT checkpoint under the shifted conditions.

Every step is one of :mod:`~lerobot_lift.experiments.steps`, so a rerun resumes.
"""

from __future__ import annotations

import json
import math
import statistics
import time
from pathlib import Path
from typing import Any

from lerobot_lift.data.fsutil import create_text_beside, write_text_beside
from lerobot_lift.experiments import reports, steps
from lerobot_lift.experiments.reports import Variant
from lerobot_lift.experiments.steps import log
from lerobot_lift.online.evaluate import EPISODES_PER_SEED, EVAL_SEED, eval_seed

VARIANTS: dict[str, Variant] = {  # preset name -> how it is shown
    "pi05_dagger": Variant("pi0.5 w/ online DAgger", online=True),
    "lift_single_frame": Variant("LIFT w/o reactive force injection", online=True),
    "lift_offline": Variant("LIFT w/o online DAgger", online=False),
    "pi05_offline": Variant("pi0.5 w/ offline handheld data", online=False),
    "lift": Variant("LIFT", online=True),
    "lift_sop": Variant("LIFT, adaptive (SOP) sampler", online=True),
    # The other reading of the paper's single-frame ablation: refresh within the chunk, newest frame only.
    "lift_newest_frame": Variant("LIFT, newest force frame only (no memory)", online=True),
    # pi0.5 + DAgger with LIFT SOP's sampler, so that the SOP pair differs in force alone (last: the others
    # keep their colours).
    "pi05_dagger_sop": Variant("pi0.5 w/ online DAgger, adaptive (SOP) sampler", online=True),
}
# --quick runs these two by default: the online pipeline end to end with and without force, in minutes.
QUICK_VARIANTS = ("pi05_dagger", "lift")
SHIFTS = {
    "towel_fold": ("blue_towel", "alt_tablecloth", "purple_light"),
    "book_insertion": ("grey_book", "alt_tablecloth", "purple_light"),
    "hanoi_ring": ("alt_tablecloth", "purple_light"),
}


def budget(quick: bool) -> dict[str, int]:
    if quick:
        return dict(
            dv_episodes=4,
            stage1_steps=30,
            online=60,
            per_ckpt=30,
            push_every=20,
            steps=40,
            evals=2,
            max_steps=60,
        )
    # One seed of one task in about 45 min on 2 CPU cores (64 px): the learners' steps dominate.
    return dict(
        dv_episodes=40,
        stage1_steps=1000,
        online=1000,
        per_ckpt=200,
        push_every=200,
        steps=1000,
        evals=20,
        max_steps=steps.MAX_STEPS,
    )


def stage_one(task: str, data: Path, out: Path, steps_: int, logs: Path, seed: int, configs: Path) -> Path:
    """LIFT on the handheld D_v, force masked (it has none); the start of every variant."""
    return steps.train_policy(
        out,
        configs / "policy" / "lift_tiny.json",
        f"local/{task}_handheld",
        data / "handheld",
        steps=steps_,
        seed=1000 + seed,  # lerobot-train's default is 1000
        logfile=logs / "stage1.log",
        # L = 0: the sim runs synchronously, so there is no inference delay for L to model.
        policy={
            "optimizer_lr": "1e-3",
            "force_scale": "10.0",
            "latency_offset": 0,
            "image_resolution": f"[{steps.IMAGE_SIZE},{steps.IMAGE_SIZE}]",
        },
    )


def _preset(configs: Path, name: str) -> Path:
    return configs / "dagger" / f"{name}.json"


def _overrides(configs: Path, name: str) -> dict[str, Any]:
    """The policy overrides a preset scores its checkpoints with (its force reading)."""
    return json.loads(_preset(configs, name).read_text())["policy_overrides"]


def run_variant(
    name: str, task: str, base: Path, b: dict[str, int], stage1: Path, logs: Path, seed: int, configs: Path
) -> Path:
    """One preset's DAgger run (or offline training) from ``stage1``, on this budget; its workdir."""
    workdir = base / "runs" / name
    data = base / "data"
    sets: dict[str, Any] = {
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
        "actor.max_steps": b["max_steps"],
    }
    preset = json.loads(_preset(configs, name).read_text())
    if seed:  # seed 0 keeps the presets' seeds; rollout seeds stay clear of collection and evaluation ones
        sets["learner.seed"] = preset["learner"]["seed"] + seed
        sets["actor.seed"] = preset["actor"]["seed"] + 20_000 * seed
    if preset.get("offline_force_data"):
        kind = "robot_demos" if name == "lift_offline" else "handheld_extra"
        sets["offline_force_data"] = {"repo_id": f"local/{task}_{kind}", "root": str(data / kind)}
    if not steps.dagger_finished(workdir, VARIANTS[name].online, b["online"], b["steps"]):
        steps.run_dagger(_preset(configs, name), sets, logs / f"{name}.log")
    if VARIANTS[name].online and steps.learner_step(workdir) < b["steps"]:
        # The run ends when the actor has spent its budget, wherever the learner is (how far depends on
        # the machine's load); every variant's learner then finishes its steps on the same final D_f.
        steps.run_dagger(_preset(configs, name), sets, logs / f"{name}.log", only="learner")
    return workdir


def plot(task: str, curves: dict, markers: dict, path: Path, evals: int) -> None:
    fig, (ax,) = reports.score_figure()
    reports.plot_curves(ax, curves, markers, VARIANTS)
    title = f"{task}: score vs online samples (sim, tiny model)"
    reports.style_score_axes(ax, title, f"graded score (mean of {evals} rollouts)", legend_size=8)
    reports.save_figure(fig, path)


def aggregate(tag: str, results: Path) -> None:
    """Pool every training seed of one task: per-seed and across-seed statistics, and a plot."""
    runs = reports.seed_results(tag, results)
    if not runs:
        raise SystemExit(
            f"no results/{tag}.json or results/{tag}_seed*.json in {results}: run the seeds first"
        )
    seeds = sorted(runs)
    per_seed = pooled_choice(tag, runs)
    fig, (ax,) = reports.score_figure()
    rows, per_seed_mean = reports.pooled_seeds(ax, runs, VARIANTS)
    title = f"{tag}: {len(seeds)} training seeds (faint: each seed, bold: their mean)"
    reports.style_score_axes(ax, title, "graded score", legend_size=7)
    reports.save_figure(fig, results / f"{tag}_seeds_curves.png")

    others = ("pi05_dagger", "lift_single_frame", "lift_newest_frame", "lift_sop")
    # The SOP pair (both with the adaptive sampler); absent from reports without pi05_dagger_sop.
    sop = ("lift_sop", ("pi05_dagger_sop",))
    paired = reports.paired_differences(per_seed_mean, VARIANTS, "lift", others)
    paired += reports.paired_differences(per_seed_mean, VARIANTS, *sop)
    paired += reports.success_pairs(runs, VARIANTS, "lift", others)
    paired += reports.success_pairs(runs, VARIANTS, *sop)
    evals = sorted({r["budget"]["evals"] for r in runs.values()})
    rollouts = f"{'/'.join(map(str, evals))} rollouts per checkpoint"
    if per_seed:
        episodes = (
            f"Every seed shares the data; each seed is scored on its own evaluation episodes (seed s on those "
            f"from {EVAL_SEED} + {EPISODES_PER_SEED} s, {rollouts}), every variant of a seed on the same ones, "
            "so the paired differences stay paired and the spread over seeds covers the draw of episodes "
            "too; seeds differ in stage one, the learners, the actors' rollouts and the evaluation episodes."
        )
    else:
        episodes = (
            f"Every seed shares the data and the evaluation episodes ({rollouts}); seeds differ in stage "
            "one, the learners and the actors' rollouts."
        )
    md = (
        f"# {tag}: the variants over {len(seeds)} training seeds ({', '.join(map(str, seeds))})\n\n"
        f"Per-seed runs: {', '.join(f'[seed {s}]({tag}{f"_seed{s}" if s else ""}_summary.md)' for s in seeds)}. "
        f"{episodes} Cells are mean ± standard deviation across seeds.\n\n"
        f"![curves]({tag}_seeds_curves.png)\n\n"
        + "\n".join(rows)
        + "\n\n"
        + "\n".join(paired)
        + "\n"
        + reports.outcomes_table(runs, VARIANTS)
    )
    write_text_beside(results / f"{tag}_seeds_summary.md", md)
    log(f"done: {results / (tag + '_seeds_summary.md')}")
    print(md)


def _per_seed_of(report: dict[str, Any], where: str) -> bool:
    """A seed report's ``per_seed_episodes`` (one written before the option was scored on the shared
    episodes: False), refused naming ``where`` when it is not a boolean."""
    value = report.get("per_seed_episodes", False)
    if not isinstance(value, bool):
        raise ValueError(f"{where}: per_seed_episodes: expected true or false, got {value!r:.60}")
    return value


def pooled_choice(tag: str, runs: dict[int, dict[str, Any]]) -> bool:
    """Whether the seeds of ``tag`` were scored on their own evaluation episodes (``per_seed_episodes``);
    seeds scored the two ways are refused by name: their spread would mean two things."""
    choice = {s: _per_seed_of(r, f"{tag} seed {s}") for s, r in runs.items()}
    if len(set(choice.values())) > 1:
        own = [s for s, v in sorted(choice.items()) if v]
        shared = [s for s, v in sorted(choice.items()) if not v]
        raise ValueError(
            f"{tag}: seeds {own} were scored with per_seed_episodes=True (each on its own evaluation "
            f"episodes), seeds {shared} with per_seed_episodes=False (the shared ones): pool the seeds of "
            "one choice (give another --results)"
        )
    return any(choice.values())


def _variant_of(key: str) -> str:
    return key.split("@", 1)[0]


def published_seed(path: Path, b: dict[str, int], seed: int, per_seed: bool = False) -> dict[str, Any] | None:
    """A seed's committed report (None: there is none), refused by field when it is not one of this
    budget, seed and choice of evaluation episodes (``per_seed_episodes``; a report without it holds the
    shared ones) or not in the shape :func:`reproduce` writes."""
    if not path.exists():
        return None
    report = reports.read_json(path, "report", "move it aside to rerun the seed")
    if not isinstance(report, dict):
        raise ValueError(f"{path}: expected an object with budget, seed, curves, markers, scores")
    held = {"budget": report.get("budget"), "seed": report.get("seed", 0)}
    held["per_seed_episodes"] = _per_seed_of(report, str(path))
    for key, want in (("budget", b), ("seed", seed), ("per_seed_episodes", per_seed)):
        if held[key] != want:
            raise ValueError(
                f"{path}: {key} {held[key]!r}, this run has {want!r}: move the report aside (or give "
                "another --results) to report this run"
            )
    for key, ok in (
        ("curves", lambda v: isinstance(v, list) and all(_point(p) for p in v)),
        ("markers", _point),
        (
            "scores",
            lambda v: (
                isinstance(v, dict)
                and isinstance(v.get("mean_score"), int | float)
                and all(isinstance(v.get(f), list) for f in ("scores", "reasons"))
            ),
        ),
    ):
        table = report.get(key, {})
        if not isinstance(table, dict):
            raise ValueError(f"{path}: {key}: expected an object, got {type(table).__name__}")
        for name, value in table.items():
            if _variant_of(name) not in VARIANTS or not ok(value):
                raise ValueError(f"{path}: {key}.{name}: not a variant's {key[:-1]} ({str(value)[:60]})")
    gen = report.get("generalisation", {})
    if not isinstance(gen, dict) or not all(isinstance(v, int | float) for v in gen.values()):
        raise ValueError(f"{path}: generalisation: expected scores by condition, got {str(gen)[:60]}")
    return {"curves": {}, "markers": {}, "scores": {}, "generalisation": {}, **report, "path": path}


def _point(p: Any) -> bool:
    return (
        isinstance(p, list | tuple)
        and len(p) == 2
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in p)
    )


def _check_start(
    old: dict[str, Any],
    name: str,
    task: str,
    b: dict[str, int],
    stage1: Path,
    configs: Path,
    cache: steps.ScoreCache,
) -> None:
    """Refuse to keep the report's ``name`` unless this ``stage1`` scores its start point alike: every
    evaluation episode with the same score, end and length (where both recorded lengths)."""
    start = old["scores"].get(f"{name}@0")
    if start is None:
        raise ValueError(
            f"{old['path']}: {name} has no scored start point ({name}@0) to check its stage one by: run "
            "every preset of the seed here, or move the report aside"
        )
    overrides = _overrides(configs, name)
    mine = cache.score(f"{name}@0", stage1, task, overrides, b["evals"])
    fields = ["scores", "reasons"] + (["steps"] if "steps" in start and "steps" in mine else [])
    differ = {f: sum(x != y for x, y in zip(mine[f], start[f], strict=False)) for f in fields}
    if any(differ.values()) or len(mine["scores"]) != len(start["scores"]):
        counts = ", ".join(f"{f} {n}" for f, n in differ.items() if n)
        raise ValueError(
            f"{old['path']}: its {name} run started from another stage one than this work directory's: "
            f"their start points score {start['mean_score']} and {mine['mean_score']} on the evaluation "
            f"episodes (rollouts differing: {counts or 'their number'}); run every preset of the seed "
            "here, or move the report aside"
        )


def _score_keys(name: str, workdir: Path) -> list[str]:
    """The score-cache keys of a variant's report: stage one and each checkpoint (offline: the final)."""
    if not VARIANTS[name].online:
        return [f"{name}@0", f"{name}@final"]
    return [f"{name}@0", *(f"{name}@{step}" for step, _, _ in steps.checkpoints_with_samples(workdir))]


def _scored(name: str, base: Path, b: dict[str, int], cache: steps.ScoreCache) -> bool:
    """Whether a variant's run under ``base`` is finished and every point of its report is scored."""
    workdir = base / "runs" / name
    return (
        workdir.is_dir()
        and steps.dagger_finished(workdir, VARIANTS[name].online, b["online"], b["steps"])
        and (not VARIANTS[name].online or steps.learner_step(workdir) >= b["steps"])
        and all(k in cache.results for k in _score_keys(name, workdir))
    )


def _score_variant(
    name: str,
    task: str,
    base: Path,
    b: dict[str, int],
    stage1: Path,
    configs: Path,
    cache: steps.ScoreCache,
    curves: dict[str, list[tuple[int, float]]],
    markers: dict[str, tuple[int, float]],
) -> None:
    """A finished variant's curve (online) or final point (offline), scored through ``cache``."""
    workdir = base / "runs" / name
    overrides = _overrides(configs, name)
    s0 = cache.score(f"{name}@0", stage1, task, overrides, b["evals"])
    if VARIANTS[name].online:
        pts = [(0, s0["mean_score"])]
        for step, samples, path in steps.checkpoints_with_samples(workdir):
            pts.append(
                (samples, cache.score(f"{name}@{step}", path, task, overrides, b["evals"])["mean_score"])
            )
        curves[name] = pts
    else:
        final = steps.checkpoints_with_samples(workdir)[-1]
        markers[name] = (
            b["online"],
            cache.score(f"{name}@final", final[2], task, overrides, b["evals"])["mean_score"],
        )


SETTINGS = "settings.json"  # in a work directory: which evaluation episodes its scores are on


def claim_evaluation(base: Path, per_seed: bool) -> None:
    """Record in ``base`` which evaluation episodes its checkpoints are scored on (``per_seed_episodes``),
    and refuse a run asking for the other: its cached scores, and the report's, are on those episodes. A
    directory scored before the record (a ``scores.json``, no record) holds the shared episodes."""
    path = base / SETTINGS
    if path.exists():
        record = reports.read_json(path, "settings record", "restore it or give another --out")
        have = record.get("per_seed_episodes") if isinstance(record, dict) else None
        if not isinstance(have, bool):
            raise ValueError(
                f"{path}: per_seed_episodes: expected true or false, got {have!r:.60}; restore it or give "
                "another --out"
            )
    else:
        have = False if (base / "scores.json").exists() else None
    if have is not None and have != per_seed:
        raise ValueError(
            f"{base} holds runs scored with per_seed_episodes={have}, this run asks for "
            f"per_seed_episodes={per_seed}: give another --out for the other evaluation episodes"
        )
    if not path.exists():
        base.mkdir(parents=True, exist_ok=True)
        # Exclusive: of two runs started at once on one directory, the second checks the first's record.
        if not create_text_beside(path, json.dumps({"per_seed_episodes": per_seed})):
            claim_evaluation(base, per_seed)


def reproduce(
    task: str,
    quick: bool,
    seed: int,
    variants: list[str],
    base: Path,
    results: Path,
    configs: Path,
    per_seed_episodes: bool = False,
) -> None:
    """The whole pipeline for one task and training seed; writes ``results/<tag>_{curves.png,summary.md}``
    and ``results/<tag>.json``, ``tag`` = ``<task>[_quick][_seed<S>]``.

    ``per_seed_episodes``: every checkpoint of the seed is scored on the seed's own evaluation episodes
    (from ``EVAL_SEED + 1000 * seed``), not on those every seed shares (from ``EVAL_SEED``, the default);
    the choice is recorded in the work directory and the report, and each refuses a run with the other."""
    b = budget(quick)
    first = eval_seed(seed, per_seed_episodes)
    tag = task + ("_quick" if quick else "") + (f"_seed{seed}" if seed else "")
    logs = base / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    results.mkdir(parents=True, exist_ok=True)
    start = time.time()

    # An invocation that stops on an exception (Ctrl-C, an error, a refusal) still counts its time in the
    # report's wall time; a SIGKILL cannot be counted.
    with steps.wall_time_on_failure(base, start):
        # The committed report may hold variants that exist nowhere else (another work directory, a wiped
        # outputs/): they are kept, not overwritten by a run of other presets.
        old = published_seed(results / f"{tag}.json", b, seed, per_seed_episodes)
        claim_evaluation(base, per_seed_episodes)
        data = base / "data"
        log(f"1/5 data for {task}")
        steps.collect(
            task, "handheld", data / "handheld", f"local/{task}_handheld", b["dv_episodes"], 0, logs
        )
        per_episode = max(1, steps.frames_of(data / "handheld") // b["dv_episodes"])
        extra = max(1, -(-b["online"] // per_episode))  # episodes for the online budget in frames
        steps.collect(task, "robot", data / "robot_demos", f"local/{task}_robot_demos", extra, 50_000, logs)
        steps.collect(
            task, "handheld", data / "handheld_extra", f"local/{task}_handheld_extra", extra, 60_000, logs
        )

        log("2/5 stage one (LIFT on D_v, force masked)")
        stage1 = stage_one(task, data, base / "stage1", b["stage1_steps"], logs, seed, configs)

        cache = steps.ScoreCache(base / "scores.json", max_steps=b["max_steps"], eval_seed=first)
        # The report's runs that this work directory has not made: kept if this stage one is theirs, checked
        # before any training (the rollouts of the check and the time spent are kept on a refusal too).
        kept = []
        for name in VARIANTS:
            reported = old is not None and (name in old["curves"] or name in old["markers"])
            if reported and name not in variants and not _scored(name, base, b, cache):
                kept.append(name)
        try:
            for name in kept:
                _check_start(old, name, task, b, stage1, configs, cache)
        finally:
            cache.save()
        curves: dict[str, list[tuple[int, float]]] = {}
        markers: dict[str, tuple[int, float]] = {}
        for name in variants:
            log(f"3/5 {VARIANTS[name].label}")
            run_variant(name, task, base, b, stage1, logs, seed, configs)
            log(f"4/5 scoring {VARIANTS[name].label}")
            _score_variant(name, task, base, b, stage1, configs, cache, curves, markers)
            cache.save()
        # The seed's report also keeps the variants an earlier invocation finished and scored (a run of
        # some presets must not drop the others from results/); nothing is trained or rolled out for them.
        for name in VARIANTS:
            if name not in variants and _scored(name, base, b, cache):
                _score_variant(name, task, base, b, stage1, configs, cache, curves, markers)
        for name in kept:
            if name in old["curves"]:
                curves[name] = [tuple(p) for p in old["curves"][name]]
            else:
                markers[name] = tuple(old["markers"][name])
        if kept:
            log(f"kept from {old['path']}: {', '.join(kept)} (same stage one)")
        curves = {n: curves[n] for n in VARIANTS if n in curves}
        markers = {n: markers[n] for n in VARIANTS if n in markers}

        generalisation = {}
        shift_keys = ["lift@final_id", *(f"lift@final_{flag}" for flag in SHIFTS[task])]
        if "lift" in kept:
            generalisation = old["generalisation"]
        elif "lift" in variants or all(k in cache.results for k in shift_keys):
            log("5/5 generalisation of the final LIFT checkpoint")
            final = steps.checkpoints_with_samples(base / "runs" / "lift")[-1][2]
            generalisation["in-distribution"] = cache.score("lift@final_id", final, task, {}, b["evals"])[
                "mean_score"
            ]
            for flag in SHIFTS[task]:
                generalisation[flag] = cache.score(
                    f"lift@final_{flag}", final, task, {}, b["evals"], **{flag: True}
                )["mean_score"]
            cache.save()
        # A kept variant's points are the report's; any entry of that name in this cache is not its run's.
        scores = {k: v for k, v in cache.results.items() if _variant_of(k) not in kept}
        scores.update({k: v for k, v in (old or {}).get("scores", {}).items() if _variant_of(k) in kept})
    wall = steps.add_wall_time(base, time.time() - start)
    plot(task, curves, markers, results / f"{tag}_curves.png", b["evals"])
    table = reports.summary_table(curves, markers, VARIANTS)
    gen = "\n".join(f"| {k} | {v:.2f} |" for k, v in generalisation.items())
    errors = [
        statistics.stdev(r["scores"]) / math.sqrt(len(r["scores"]))
        for r in scores.values()
        if len(r["scores"]) > 1
    ]
    noise = (
        f"Standard error of one checkpoint's score: {statistics.mean(errors):.2f} on average.\n\n"
        if errors
        else ""
    )
    episodes = (
        f"this seed's own evaluation episodes (from {first} = {EVAL_SEED} + {EPISODES_PER_SEED} x {seed})"
        if per_seed_episodes
        else f"the evaluation episodes every seed shares (from {first})"
    )
    md = (
        f"# {task}: the variants in sim ({'quick smoke budget' if quick else 'full budget'}, "
        f"training seed {seed})\n\n"
        f"Budget: {b['online']} online samples, {b['per_ckpt']} per checkpoint, learner push every "
        f"{b['push_every']} steps, {b['evals']} evaluation rollouts per checkpoint on {episodes}; D_v "
        f"{steps.frames_of(data / 'handheld')} handheld frames; stage one {b['stage1_steps']} steps. Tiny model "
        f"(dummy variant), {steps.IMAGE_SIZE} px wrist camera, latency offset 0.\n\n"
        f"![curves]({tag}_curves.png)\n\n"
        "Points stacked at an online variant's last sample count are the learner's later checkpoints on the "
        "same data, published before the run ended.\n\n"
        f"{table}\n\n{noise}"
        + (
            "Kept from the earlier report (trained in another work directory from the same stage one, "
            f"outside the wall time below): "
            f"{', '.join(VARIANTS[n].label for n in kept)}.\n\n"
            if kept
            else ""
        )
        + (
            f"## Generalisation of the final LIFT checkpoint\n\n| condition | score |\n| --- | --- |\n{gen}\n\n"
            if gen
            else ""
        )
        + f"Wall time: {wall / 60:.0f} min on this machine, summed over the invocations that built "
        f"{base.name}.\n"
    )
    write_text_beside(results / f"{tag}_summary.md", md)
    write_text_beside(
        results / f"{tag}.json",
        json.dumps(
            {
                "budget": b,
                "seed": seed,
                "per_seed_episodes": per_seed_episodes,
                "wall_minutes": round(wall / 60, 1),
                "curves": curves,
                "markers": markers,
                "generalisation": generalisation,
                "scores": scores,
            },
            indent=1,
        ),
    )
    log(f"done: {results / (tag + '_summary.md')}")
    print(md)
