"""The positive control: can the model use force where the sim makes force necessary?

Offline behaviour cloning on the same robot demonstrations (with force), same model, steps and seeds,
only ``force_mode`` differs: ``reactive`` (LIFT's within-chunk refresh from the force memory),
``newest_frame`` (refreshed within the chunk, but each action reads only its newest admissible frame, encoded
alone: no force memory), ``single_frame`` (an open-loop chunk from the chunk's first frame) and ``none``
(vision only, pi0.5). The two single-frame modes are the two readings of the paper's single-frame ablation.
Each run is scored on the same evaluation episodes with common random numbers, beside the sim's scripted
experts on those episodes (the force-using one and its force-blind twin), so the gap a policy could close
is on the same page as the gap it did close. A study with ``per_seed_episodes`` scores each seed on its own
episodes instead (seed s from ``EVAL_SEED + 1000 s``; every mode of a seed on the same ones, so the gaps
stay paired), and its experts' reference stays on the shared episodes (seed 0's).

The latency offset is 0: the sim executes synchronously, so a wrench observed at step t was measured during
step t-1 and there is no inference delay for L to model (``latency_offset`` is a run option).

One job is one (task, mode, seed): train, then score; its result is a JSON file beside its checkpoint, so a
rerun skips finished jobs and several jobs may run at once. :func:`aggregate` writes the report.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import statistics
import textwrap
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lerobot_lift.data.fsutil import create_text_beside, exclusive, write_text_beside
from lerobot_lift.experiments import reports, steps
from lerobot_lift.experiments.steps import log
from lerobot_lift.online.evaluate import EPISODES_PER_SEED, EVAL_SEED, eval_seed
from lerobot_lift.sim.necessity import wilson_interval

MODES = ("reactive", "newest_frame", "single_frame", "none")
TASKS = ("book_insertion", "hanoi_ring", "towel_fold")
IMAGE_SIZE = steps.IMAGE_SIZE
LABELS = {
    "reactive": "LIFT (reactive force)",
    "newest_frame": "newest frame, no memory",
    "single_frame": "single frame, open loop",
    "none": "vision only",
}


@dataclass(frozen=True)
class Budget:
    episodes: int  # robot demonstrations
    steps: int  # training steps
    batch_size: int
    evals: int  # evaluation rollouts per checkpoint
    max_steps: int  # control steps per rollout


# The gaps reported: the positive control, then what the memory and the refresh each add.
GAPS = (
    ("reactive", "none"),
    ("reactive", "newest_frame"),
    ("reactive", "single_frame"),
    ("newest_frame", "single_frame"),
    ("newest_frame", "none"),
    ("single_frame", "none"),
)


DEFAULT_BUDGET = Budget(episodes=100, steps=2500, batch_size=16, evals=20, max_steps=200)


def budget(quick: bool, episodes: int | None = None, steps: int | None = None) -> Budget:
    """The default budget (``quick``: a smoke run), with the demonstrations or training steps replaced."""
    b = Budget(episodes=4, steps=30, batch_size=4, evals=2, max_steps=40) if quick else DEFAULT_BUDGET
    for name, value in (("episodes", episodes), ("steps", steps)):
        if value is not None and value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    return dataclasses.replace(b, episodes=episodes or b.episodes, steps=steps or b.steps)


@dataclass(frozen=True)
class PolicySettings:
    """The options a study varies besides its budget (every mode of the study is trained and scored with
    them): LIFT's, and which evaluation episodes a seed is scored on."""

    latency_offset: int = 0
    force_lr_scale: float = 1.0  # the force path's learning rate over the rest's
    # The GRU force memory's width (None: the policy's default, half the action expert's width).
    force_hidden_dim: int | None = None
    # Seed s scored on its own episodes, from EVAL_SEED + 1000 s (False: every seed on those from EVAL_SEED).
    per_seed_episodes: bool = False

    def __post_init__(self):
        if self.latency_offset < 0:
            raise ValueError(f"latency_offset must be >= 0, got {self.latency_offset}")
        if not (math.isfinite(self.force_lr_scale) and self.force_lr_scale > 0):
            raise ValueError(f"force_lr_scale must be positive and finite, got {self.force_lr_scale}")
        if self.force_hidden_dim is not None and (
            isinstance(self.force_hidden_dim, bool)
            or not isinstance(self.force_hidden_dim, int)
            or self.force_hidden_dim < 1
        ):
            raise ValueError(
                f"force_hidden_dim must be an integer >= 1 (or None), got {self.force_hidden_dim!r}"
            )
        if not isinstance(self.per_seed_episodes, bool):
            raise ValueError(f"per_seed_episodes must be true or false, got {self.per_seed_episodes!r}")


SETTINGS = "settings.json"


def settings(b: Budget, policy: PolicySettings) -> dict[str, Any]:
    """What a study's jobs are run with, as recorded in its work directory."""
    return {**dataclasses.asdict(b), **dataclasses.asdict(policy)}


def _has_work(base: Path) -> bool:
    return any(base.glob("*/data_robot")) or any(base.glob("*/*_s*/eval.json"))


def _recorded_settings(base: Path, quick: bool) -> dict[str, Any] | None:
    """``base``'s recorded settings; a directory with work in it but no record (from before the record)
    holds the defaults; None: a new directory."""
    path = base / SETTINGS
    if path.exists():
        # A setting added since the record was written held its default there.
        try:
            record = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(
                f"{path} is not a settings record ({e}); restore it or start another --name"
            ) from e
        if not isinstance(record, dict):
            raise ValueError(
                f"{path} is not a settings record (a JSON object); restore it or start another --name"
            )
        return {**dataclasses.asdict(PolicySettings()), **record}
    return settings(budget(quick), PolicySettings()) if _has_work(base) else None


def claim_settings(base: Path, b: Budget, policy: PolicySettings, quick: bool = False) -> dict[str, Any]:
    """Record what every job under ``base`` runs with; refuse a run that asks for something else.

    A work directory holds one study: its data, checkpoints and results were made with these settings,
    and a finished job is skipped on a rerun, so another budget or policy setting there would be
    reported under the wrong numbers.
    """
    want = settings(b, policy)
    have = _recorded_settings(base, quick)
    for key, value in want.items():
        if have is not None and have.get(key) != value:
            raise ValueError(
                f"{base} holds a study run with {key}={have.get(key)}, this run asks for {key}={value}: "
                "give another --name (or --out) for another setting"
            )
    path = base / SETTINGS
    if path.exists():
        return have
    base.mkdir(parents=True, exist_ok=True)
    # Exclusive: of two runs started at once on one directory, the second reads the first's record.
    if not create_text_beside(path, json.dumps(want, indent=1)):
        return claim_settings(base, b, policy, quick)
    return want


def recorded(base: Path, quick: bool) -> tuple[Budget, PolicySettings]:
    """The budget and policy settings a work directory was run with (the defaults where unrecorded)."""
    have = _recorded_settings(base, quick) or settings(budget(quick), PolicySettings())
    b = Budget(**{f.name: int(have[f.name]) for f in dataclasses.fields(Budget)})
    hidden = have["force_hidden_dim"]
    return b, PolicySettings(
        int(have["latency_offset"]),
        float(have["force_lr_scale"]),
        None if hidden is None else int(hidden),
        have["per_seed_episodes"],  # not coerced: a record's "false" is refused, not read as true
    )


def report_tag(name: str | None, quick: bool) -> str:
    """The stem of a study's work directory and reports: positive_control[_name][_quick]."""
    return "positive_control" + (f"_{name}" if name else "") + ("_quick" if quick else "")


def data_root(base: Path, task: str) -> Path:
    return base / task / "data_robot"


def collect_data(task: str, base: Path, b: Budget) -> Path:
    """The task's robot demonstrations (fixed seed: the same data for every mode and seed)."""
    root = data_root(base, task)
    logs = base / task / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    steps.collect(task, "robot", root, f"local/{task}_robot", b.episodes, 0, logs, image_size=IMAGE_SIZE)
    return root


def demonstrations(base: Path, task: str, asked: int) -> dict[str, int] | None:
    """The robot demonstrations a study's jobs trained on, as kept in its work directory: episodes and
    frames (None: not collected here). Only the scripted operator's successful episodes are kept, so a
    task can hold fewer than the ``asked`` episodes the budget attempts."""
    root = data_root(base, task)
    marker = steps.collected_marker(root)
    if not marker.exists():
        return None
    path = root / "meta" / "info.json"
    remedy = f"delete {root} and {marker}, then rerun the study to collect it again"
    info = reports.read_json(path, "dataset info", remedy)
    if not isinstance(info, dict):
        raise ValueError(f"{path}: expected an object with total_episodes, total_frames, got {info!r:.60}")
    episodes = _check_int(info.get("total_episodes"), f"{path}: total_episodes", 1)
    if episodes > asked:
        raise ValueError(f"{path}: total_episodes: {episodes}, more than the {asked} the budget attempts")
    return {
        "episodes": episodes,
        "frames": _check_int(info.get("total_frames"), f"{path}: total_frames", episodes),
    }


def _check_demonstrations(d: Any, where: str, asked: int) -> dict[str, int]:
    """A report's ``{"episodes", "frames"}`` of one task's kept demonstrations, at most ``asked`` episodes;
    ``where`` names the field in a refusal. Other keys (a later version's) are dropped."""
    if not isinstance(d, dict) or not {"episodes", "frames"} <= d.keys():
        raise ValueError(f"{where}: expected an object with episodes, frames, got {d!r:.80}")
    episodes = _check_int(d["episodes"], f"{where}.episodes", 1)
    if episodes > asked:
        raise ValueError(f"{where}.episodes: {episodes}, more than the {asked} the budget attempts")
    return {"episodes": episodes, "frames": _check_int(d["frames"], f"{where}.frames", episodes)}


def job_dir(base: Path, task: str, mode: str, seed: int) -> Path:
    return base / task / f"{mode}_s{seed}"


def run_job(
    task: str,
    mode: str,
    seed: int,
    base: Path,
    quick: bool,
    configs: Path,
    policy: PolicySettings | None = None,
    b: Budget | None = None,
) -> dict[str, Any]:
    """Train one policy on the task's robot data and score it; skipped when its result exists.
    ``policy``, ``b``: the settings and budget (defaults: ``PolicySettings()``, ``budget(quick)``); the
    caller claims them for ``base`` first."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    out = job_dir(base, task, mode, seed)
    result_path = out / "eval.json"
    if result_path.exists():
        return _read_job(result_path)
    b = b or budget(quick)
    policy = policy or PolicySettings()
    root = collect_data(task, base, b)
    out.parent.mkdir(parents=True, exist_ok=True)
    ckpt = steps.train_policy(
        out / "train",
        configs / "policy" / "lift_tiny.json",
        f"local/{task}_robot",
        root,
        steps=b.steps,
        seed=1000 + seed,
        logfile=base / task / "logs" / f"train_{mode}_s{seed}.log",
        batch_size=b.batch_size,
        policy={
            "force_mode": mode,
            "latency_offset": policy.latency_offset,
            "force_lr_scale": policy.force_lr_scale,
            **({} if policy.force_hidden_dim is None else {"force_hidden_dim": policy.force_hidden_dim}),
            "image_resolution": f"[{IMAGE_SIZE},{IMAGE_SIZE}]",
        },
    )
    first = eval_seed(seed, policy.per_seed_episodes)
    log(f"scoring {task} {mode} seed {seed} ({b.evals} rollouts, episodes from {first})")
    res = steps.evaluate_checkpoint(
        ckpt, task, {"image_size": IMAGE_SIZE}, n_rollouts=b.evals, max_steps=b.max_steps, seed=first
    )
    result = {
        "task": task,
        "mode": mode,
        "seed": seed,
        **dataclasses.asdict(policy),
        "eval_seed": first,
        **res.to_dict(),
        "mujoco": mujoco_version(),
    }
    tmp = result_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=1))
    os.replace(tmp, result_path)  # a kill mid-write leaves no half result to be mistaken for a finished job
    log(f"  {task} {mode} s{seed}: score {res.mean_score:.2f}, success {res.success_rate:.0%}")
    return result


def _read_job(path: Path) -> dict[str, Any]:
    """A finished job's result file as an object, refused with its path when it is not one."""
    r = reports.read_json(path, "job result", "delete it to run the job again")
    if not isinstance(r, dict):
        raise ValueError(f"{path}: expected an object with {', '.join(RUN_FIELDS)}, got {r!r:.60}")
    return r


def mujoco_version() -> str:
    """The MuJoCo release a result was simulated with: the cloth's contacts differ between releases."""
    import mujoco

    return mujoco.__version__


def expert_reference(task: str, base: Path, quick: bool) -> dict[str, Any]:
    """The scripted experts (force-using, force-blind) on the shared evaluation episodes (from
    ``EVAL_SEED``): every seed's under the default, seed 0's in a ``per_seed_episodes`` study (a reference
    for the experts' rates, which the report says are on those episodes)."""
    from lerobot_lift.sim.necessity import evaluate

    path = base / task / "experts.json"
    if path.exists():
        return read_experts(path)
    b = budget(quick)
    seeds = range(EVAL_SEED, EVAL_SEED + b.evals)
    ref = {}
    for controller in ("force", "blind"):
        r = evaluate(task, controller, seeds, max_steps=b.max_steps)
        ref[controller] = {"successes": r.successes, "n": r.n, "mean_score": r.mean_score}
    ref["mujoco"] = mujoco_version()
    write_text_beside(path, json.dumps(ref, indent=1))
    return ref


# ----- report -----------------------------------------------------------------------------------------
def _mean_sd(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else float("nan")


def summarise(task: str, results: list[dict[str, Any]]) -> dict[str, Any]:
    """Per mode: mean and sd over seeds of success and score, how rollouts ended; per pair of modes: the
    paired (same seed, same episodes) gap in success with its 95% t interval over seeds."""
    by_mode: dict[str, dict[int, dict[str, Any]]] = {}
    for r in results:
        by_mode.setdefault(r["mode"], {})[r["seed"]] = r
    modes: dict[str, Any] = {}
    for mode, runs in by_mode.items():
        succ = [runs[s]["success_rate"] for s in sorted(runs)]
        score = [runs[s]["mean_score"] for s in sorted(runs)]
        ends = Counter(reason for s in runs for reason in runs[s]["reasons"])
        pooled = sum(reason == "success" for s in runs for reason in runs[s]["reasons"])
        rollouts = sum(len(runs[s]["reasons"]) for s in runs)
        modes[mode] = {
            "seeds": sorted(runs),
            "pooled": [pooled, rollouts, *wilson_interval(pooled, rollouts)],
            "success": succ,
            "score": score,
            "success_mean_sd": _mean_sd(succ),
            "score_mean_sd": _mean_sd(score),
            "ended": dict(ends.most_common()),
        }
    gaps = {}
    for a, c in GAPS:
        if a in by_mode and c in by_mode and (gap := paired_gap(by_mode[a], by_mode[c])) is not None:
            gaps[f"{a}-{c}"] = gap
    unrecorded = ["unrecorded"] if any("mujoco" not in r for r in results) else []
    return {"task": task, "modes": modes, "gaps": gaps, "mujoco": _releases(results) + unrecorded}


def _releases(runs: Iterable[dict[str, Any]]) -> list[str]:
    """The MuJoCo releases ``runs`` recorded, sorted (runs made before the release was recorded add none)."""
    return sorted({r["mujoco"] for r in runs if "mujoco" in r})


def paired_gap(a: dict[int, dict[str, Any]], c: dict[int, dict[str, Any]]) -> dict[str, Any] | None:
    """``a`` minus ``c`` in success over the seeds both have (runs by seed; None: no seed in common): the
    per-seed differences, their mean with its 95% t interval over seeds, and the same-episode pairs with
    their exact sign test."""
    common = sorted(set(a) & set(c))
    if not common:
        return None
    diffs = [a[s]["success_rate"] - c[s]["success_rate"] for s in common]
    mean, sd, ci = reports.t_interval(diffs)
    # The graded score: where successes are rare (the towel), the partial progress is what differs.
    score_diffs = [a[s]["mean_score"] - c[s]["mean_score"] for s in common]
    score_mean, score_sd, score_ci = reports.t_interval(score_diffs)
    # Common random numbers: rollout k of a seed meets the same episode under both, so the rollouts pair
    # up; pairs where exactly one succeeds carry the evidence.
    pairs = [
        (ra == "success", rc == "success")
        for s in common
        for ra, rc in zip(a[s]["reasons"], c[s]["reasons"], strict=True)
    ]
    wins = sum(x and not y for x, y in pairs)
    losses = sum(y and not x for x, y in pairs)
    return {
        "seeds": common,
        "diffs": diffs,
        "mean": mean,
        "sd": sd,
        "ci95": ci,
        "score": {"diffs": score_diffs, "mean": score_mean, "sd": score_sd, "ci95": score_ci},
        "discordant": [wins, losses],
        "sign_test_p": reports.sign_test(wins, losses),
    }


def _fmt(mean_sd: tuple[float, float] | list[float]) -> str:
    mean, sd = mean_sd
    return f"{mean:.2f} ± {sd:.2f}" if not math.isnan(sd) else f"{mean:.2f}"


def markdown(
    summary: dict[str, Any],
    experts: dict[str, Any] | None,
    b: Budget,
    policy: PolicySettings | None = None,
    demos: dict[str, int] | None = None,
) -> str:
    """One task's section of the report; ``demos``: the demonstrations kept (None: not recorded)."""
    task = summary["task"]
    policy = policy or PolicySettings()
    extra = "" if policy.force_lr_scale == 1 else f", force-path learning rate x{policy.force_lr_scale:g}"
    if policy.force_hidden_dim is not None:
        extra += f", force memory width {policy.force_hidden_dim}"
    data = f"{b.episodes} robot demonstrations"
    if demos is not None:
        data = f"{demos['episodes']} robot demonstrations ({demos['frames']} frames"
        if demos["episodes"] < b.episodes:
            data += f"; the scripted operator succeeded in {demos['episodes']} of {b.episodes} episodes"
        data += ")"
    if policy.per_seed_episodes:
        episodes = (
            f"each seed on its own episodes (seed s from {EVAL_SEED} + {EPISODES_PER_SEED} s), every mode of "
            "a seed on the same ones"
        )
    else:
        episodes = f"every seed on the same episodes (from {EVAL_SEED})"
    lines = [
        f"### {task}",
        "",
        f"Behaviour cloning on {data}, {b.steps} steps (batch {b.batch_size}), "
        f"{IMAGE_SIZE} px, latency offset {policy.latency_offset}{extra}; {b.evals} evaluation rollouts per "
        f"seed, {episodes}, common random numbers; MuJoCo {', '.join(summary['mujoco'])}.",
        "",
        "| policy | seeds | success (mean ± sd over seeds) | pooled rollouts (95% Wilson) | score | how rollouts ended |",
        "|---|---|---|---|---|---|",
    ]
    for mode in MODES:
        m = summary["modes"].get(mode)
        if m is None:
            continue
        ended = ", ".join(f"{k} {v}" for k, v in m["ended"].items())
        k, n, lo, hi = m["pooled"]
        lines.append(
            f"| {LABELS[mode]} | {len(m['seeds'])} | {_fmt(m['success_mean_sd'])} "
            f"(per seed {', '.join(f'{s:.2f}' for s in m['success'])}) | {k}/{n} [{lo:.2f}, {hi:.2f}] "
            f"| {_fmt(m['score_mean_sd'])} | {ended} |"
        )
    if experts:
        for name, label in (("force", "scripted expert, force"), ("blind", "scripted expert, force-blind")):
            e = experts[name]
            lo, hi = wilson_interval(e["successes"], e["n"])
            lines.append(
                f"| {label} | - | {e['successes'] / e['n']:.2f} | {e['successes']}/{e['n']} "
                f"[{lo:.2f}, {hi:.2f}] | {e['mean_score']:.2f} | |"
            )
    lines.append("")
    if experts and policy.per_seed_episodes:
        lines += [
            f"The scripted experts are scored on the shared episodes (from {EVAL_SEED}, seed 0's), not on "
            "each seed's.",
            "",
        ]
    for name, g in summary["gaps"].items():
        a, c = name.split("-")
        lines.append(_gap_line(f"{LABELS[a]} − {LABELS[c]}", g))
    return "\n".join(lines) + "\n"


def _gap_line(head: str, gap: dict[str, Any], per_seed: bool = False) -> str:
    """A :func:`paired_gap` as a markdown item; ``per_seed``: list each seed's difference too."""
    n = len(gap["seeds"])
    if n == 1:  # one seed has no spread to show
        where = f"1 seed, seed {gap['seeds'][0]}" if per_seed else "1 seed"
    else:
        where = f"paired over {n} seeds" + (f" {gap['seeds']}" if per_seed else "")
        where += f", {_spread(gap, per_seed)}"
    score = gap["score"]
    graded = f", {score['mean']:+.2f} graded score" + (f" ({_spread(score, per_seed)})" if n > 1 else "")
    wins, losses = gap["discordant"]
    return (
        f"- {head}: {gap['mean']:+.2f} success ({where}){graded}; same-episode pairs: {wins} won, "
        f"{losses} lost, exact sign test p = {gap['sign_test_p']:.2g}"
    )


def _spread(g: dict[str, Any], per_seed: bool) -> str:
    """``g``'s per-seed differences (``per_seed``), sd and t interval (from two seeds)."""
    parts = [f"per seed {', '.join(f'{d:+.2f}' for d in g['diffs'])}"] if per_seed else []
    parts.append(f"sd {g['sd']:.2f}")
    # A t interval from two seeds says little (its quantile is 12.7); it is shown from three on.
    if len(g["diffs"]) >= 3:
        lo, hi = g["ci95"]
        parts.append(f"95% t interval [{lo:+.2f}, {hi:+.2f}]")
    return ", ".join(parts)


def plot(summaries: list[dict[str, Any]], experts: dict[str, dict[str, Any]], path: Path) -> None:
    """Per task, success (top) and graded score (bottom) by mode: mean ± sd over seeds, each seed a dot,
    the scripted experts on the same episodes as lines."""
    n = len(summaries)
    fig, axes = reports.pyplot().subplots(2, n, figsize=(4 * n, 6.4), squeeze=False)
    rows = (
        ("success", "success_mean_sd", "success rate", lambda e: e["successes"] / e["n"]),
        ("score", "score_mean_sd", "graded score", lambda e: e["mean_score"]),
    )
    for col, summary in enumerate(summaries):
        task = summary["task"]
        modes = [m for m in MODES if m in summary["modes"]]
        for row, (key, mean_key, ylabel, expert_value) in enumerate(rows):
            ax = axes[row][col]
            for x, mode in enumerate(modes):
                m = summary["modes"][mode]
                mean, sd = m[mean_key]
                color = "C0" if mode == "reactive" else "C7"
                ax.bar(x, mean, yerr=0 if math.isnan(sd) else sd, color=color, capsize=4, alpha=0.8)
                ax.scatter([x] * len(m[key]), m[key], color="k", s=12, zorder=3)
            ref = experts.get(task)
            if ref:
                for name, style in (("force", "-"), ("blind", "--")):
                    ax.axhline(expert_value(ref[name]), color="C3", ls=style, lw=1, label=f"expert ({name})")
                ax.legend(fontsize=7, loc="upper right")
            ax.set_xticks(range(len(modes)), [textwrap.fill(LABELS[m], 14) for m in modes], fontsize=7)
            ax.set_ylim(0, 1.05)
            ax.set_ylabel(ylabel)
            if row == 0:
                ax.set_title(task, fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    reports.save_figure(fig, path)


RUN_FIELDS = ("mode", "seed", "mean_score", "success_rate", "reasons")  # a run as a report keeps it


def _check_int(value: Any, where: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{where}: expected an integer >= {minimum}, got {value!r}")
    return value


def _check_run(run: Any, where: str, evals: int) -> dict[str, Any]:
    """One run of a report or a work directory, checked field by field (the file may come from
    anywhere): a run of another rollout count would be pooled unnoticed and break the episode pairs."""
    if not isinstance(run, dict):
        raise ValueError(f"{where}: expected an object with {', '.join(RUN_FIELDS)}, got {run!r:.60}")
    missing = [k for k in RUN_FIELDS if k not in run]
    if missing:
        raise ValueError(f"{where}: missing {', '.join(missing)}")
    if run["mode"] not in MODES:
        raise ValueError(f"{where}.mode: expected one of {MODES}, got {run['mode']!r}")
    _check_int(run["seed"], f"{where}.seed", 0)
    for key in ("mean_score", "success_rate"):
        v = run[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0 <= v <= 1:
            raise ValueError(f"{where}.{key}: expected a number in [0, 1], got {v!r}")
    reasons = run["reasons"]
    if not isinstance(reasons, list) or len(reasons) != evals or not all(isinstance(r, str) for r in reasons):
        raise ValueError(
            f"{where}.reasons: expected a list of {evals} strings (the study's rollouts), got {reasons!r:.60}"
        )
    if abs(sum(r == "success" for r in reasons) / len(reasons) - run["success_rate"]) > 1e-9:
        raise ValueError(f"{where}.success_rate: {run['success_rate']} disagrees with its reasons")
    kept = {k: run[k] for k in RUN_FIELDS}
    if "mujoco" in run:  # runs made before the version was recorded have none
        kept["mujoco"] = _check_release(run["mujoco"], f"{where}.mujoco")
    return kept


def _check_release(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value.strip() or len(value) > 40:
        raise ValueError(f"{where}: expected a version string, got {value!r:.60}")
    return value


def _check_experts(experts: Any, where: str) -> dict[str, Any]:
    if not isinstance(experts, dict):
        raise ValueError(f"{where}: expected an object by task")
    for task, ref in experts.items():
        _check_reference(ref, f"{where}.{task}.")
    return experts


def _check_reference(ref: Any, where: str) -> dict[str, Any]:
    """One task's experts' reference; ``where`` prefixes each field's name in a refusal."""
    for who in ("force", "blind"):
        e = ref.get(who) if isinstance(ref, dict) else None
        ok = isinstance(e, dict) and all(
            isinstance(e.get(k), int) and not isinstance(e.get(k), bool) for k in ("successes", "n")
        )
        score = e.get("mean_score") if ok else None
        ok = ok and isinstance(score, int | float) and not isinstance(score, bool) and 0 <= score <= 1
        if not ok or not 0 <= e["successes"] <= e["n"] or e["n"] < 1:
            raise ValueError(
                f"{where}{who}: expected integers successes, n with 0 <= successes <= n, "
                f"n >= 1 and mean_score in [0, 1], got {e!r:.80}"
            )
    if "mujoco" in ref:  # references made before the version was recorded have none
        _check_release(ref["mujoco"], f"{where}mujoco")
    return ref


def read_experts(path: Path) -> dict[str, Any]:
    """A work directory's experts' reference, refused by field when malformed."""
    ref = reports.read_json(path, "experts' reference", "delete it and rerun the study to measure it again")
    return _check_reference(ref, f"{path}: ")


def published(
    results_dir: Path, tag: str, b: Budget | None = None, policy: PolicySettings | None = None
) -> dict[str, Any] | None:
    """The study's report in ``results_dir`` as committed (None: there is none), checked against the
    settings ``b``/``policy`` where given.

    A report keeps every run it pooled, so the runs survive the loss of the work directory (another
    machine, a wiped ``outputs/``): :func:`aggregate` pools them with the work directory's own, and new
    seeds extend a study instead of replacing it. A report run with other settings is refused by field.
    """
    path = results_dir / f"{tag}.json"
    if not path.exists():
        return None
    payload = reports.read_json(path, "report", "move it aside to start the study anew")
    if not isinstance(payload, dict) or not isinstance(payload.get("budget"), dict):
        raise ValueError(f"{path}: expected an object with a budget, got {str(payload)[:60]}")
    fields = [f.name for f in dataclasses.fields(Budget)]
    if sorted(payload["budget"]) != sorted(fields):
        raise ValueError(f"{path}: budget: expected the fields {', '.join(fields)}, got {payload['budget']}")
    have_b = Budget(**{k: _check_int(payload["budget"][k], f"{path}: budget.{k}", 1) for k in fields})
    # A setting added since the report was written held its default there.
    scale = payload.get("force_lr_scale", 1.0)
    if isinstance(scale, bool) or not isinstance(scale, int | float):
        raise ValueError(f"{path}: force_lr_scale: expected a number, got {scale!r}")
    offset = _check_int(payload.get("latency_offset", 0), f"{path}: latency_offset", 0)
    hidden = payload.get("force_hidden_dim")
    hidden = None if hidden is None else _check_int(hidden, f"{path}: force_hidden_dim", 1)
    per_seed = payload.get("per_seed_episodes", False)  # a report from before the option: shared episodes
    if not isinstance(per_seed, bool):
        raise ValueError(f"{path}: per_seed_episodes: expected true or false, got {per_seed!r:.60}")
    try:
        have_p = PolicySettings(offset, float(scale), hidden, per_seed)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from err
    if payload.get("image_size", IMAGE_SIZE) != IMAGE_SIZE:
        raise ValueError(f"{path}: image_size {payload.get('image_size')}, this code runs {IMAGE_SIZE}")
    want = {**(dataclasses.asdict(b) if b else {}), **(dataclasses.asdict(policy) if policy else {})}
    have = settings(have_b, have_p)
    for key, value in want.items():
        if have[key] != value:
            raise ValueError(
                f"{path} reports a study run with {key}={have[key]}, this one has {key}={value}: give "
                "another --name, or move the report aside to start the study anew"
            )
    runs = payload.get("runs", {})
    if not isinstance(runs, dict):
        raise ValueError(f"{path}: runs: expected an object by task, got {type(runs).__name__}")
    checked: dict[str, list[dict[str, Any]]] = {}
    for task, task_runs in runs.items():
        if task not in TASKS or not isinstance(task_runs, list):
            raise ValueError(f"{path}: runs.{task}: expected a list of runs under one of {TASKS}")
        checked[task], seen = [], set()
        for i, r in enumerate(task_runs):
            run = _check_run(r, f"{path}: runs.{task}[{i}]", have_b.evals)
            if (run["mode"], run["seed"]) in seen:
                raise ValueError(
                    f"{path}: runs.{task}[{i}]: a second {run['mode']} run of seed {run['seed']}"
                )
            seen.add((run["mode"], run["seed"]))
            checked[task].append(run)
    experts = _check_experts(payload.get("experts", {}), f"{path}: experts")
    demos = payload.get("demonstrations", {})  # reports written before it was recorded have none
    if not isinstance(demos, dict):
        raise ValueError(f"{path}: demonstrations: expected an object by task, got {type(demos).__name__}")
    for task in demos:
        if task not in TASKS:
            raise ValueError(f"{path}: demonstrations.{task}: not a task, expected one of {', '.join(TASKS)}")
    demos = {
        task: _check_demonstrations(d, f"{path}: demonstrations.{task}", have_b.episodes)
        for task, d in demos.items()
    }
    return {"budget": have_b, "policy": have_p, "runs": checked, "experts": experts, "demonstrations": demos}


def compare(results_dir: Path, task: str, a: tuple[str | None, str], c: tuple[str | None, str]) -> str:
    """One mode of one study against one mode of another (``(name, mode)``; name None: the default study),
    from their committed reports: the paired gap in success over the seeds both ran, as a markdown item.

    Two studies pair up episode by episode only when they scored the same evaluation episodes (the same
    rollouts and control steps) under one MuJoCo release; otherwise the comparison is refused by field.
    """
    sides = []
    for name, mode in (a, c):
        if mode not in MODES:
            raise ValueError(f"{name or 'the default study'}: mode must be one of {MODES}, got {mode!r}")
        tag = report_tag(name, False)
        report = published(results_dir, tag)
        if report is None:
            raise ValueError(f"{results_dir / tag}.json: no such report")
        runs = {r["seed"]: r for r in report["runs"].get(task, []) if r["mode"] == mode}
        if not runs:
            raise ValueError(f"{results_dir / tag}.json: no {mode} run of {task}")
        sides.append((tag, report["budget"], runs, report["policy"]))
    (tag_a, b_a, runs_a, p_a), (tag_c, b_c, runs_c, p_c) = sides
    for key, have_a, have_c in (
        ("evals", b_a.evals, b_c.evals),
        ("max_steps", b_a.max_steps, b_c.max_steps),
        ("per_seed_episodes", p_a.per_seed_episodes, p_c.per_seed_episodes),
    ):
        if have_a != have_c:
            raise ValueError(
                f"{tag_a} scored with {key}={have_a}, {tag_c} with {key}={have_c}: "
                "their rollouts are not the same episodes"
            )
    found = {tag: _releases(runs.values()) for tag, _, runs, _ in sides}
    if len(set().union(*found.values())) > 1:
        held = "; ".join(f"{tag} MuJoCo {', '.join(v)}" for tag, v in found.items() if v)
        raise ValueError(f"{task}: {held}: the episodes do not pair up across MuJoCo releases")
    gap = paired_gap(runs_a, runs_c)
    if gap is None:
        raise ValueError(f"{tag_a} {a[1]} and {tag_c} {c[1]} have no {task} seed in common")
    return _gap_line(f"{task}, {tag_a} {a[1]} − {tag_c} {c[1]}", gap, per_seed=True)


def _job_result(path: Path, b: Budget, policy: PolicySettings) -> dict[str, Any]:
    """A work directory's finished job, checked like a report's run and against the study's settings."""
    r = _read_job(path)
    for key, value in dataclasses.asdict(policy).items():
        if r.get(key, getattr(PolicySettings(), key)) != value:
            raise ValueError(f"{path}: run with {key}={r.get(key)}, the study with {key}={value}")
    run = _check_run(r, str(path), b.evals)
    # Jobs from before the option recorded no episodes: they were scored on the shared ones.
    want = eval_seed(run["seed"], policy.per_seed_episodes)
    if r.get("eval_seed", EVAL_SEED) != want:
        raise ValueError(
            f"{path}: scored on the evaluation episodes from {r.get('eval_seed', EVAL_SEED)}, the study's seed "
            f"{run['seed']} on those from {want} (per_seed_episodes={policy.per_seed_episodes})"
        )
    return run


def aggregate(
    base: Path,
    results_dir: Path,
    quick: bool,
    tasks: tuple[str, ...] = TASKS,
    name: str | None = None,
) -> list[dict[str, Any]]:
    """Pool the finished jobs of ``tasks`` under ``base`` with the runs the study's report already holds
    into results/positive_control[_name][_quick].{json,md,png}, under the settings ``base`` was run with
    (a job's own result replaces the report's run of the same mode and seed; the report's other tasks are
    kept). Processes reporting one study take turns, so none drops another's new runs."""
    tag = report_tag(name, quick)
    results_dir.mkdir(parents=True, exist_ok=True)
    with exclusive(results_dir / f".{tag}.lock", on_wait=log):
        return _aggregate(base, results_dir, quick, tasks, tag)


def _aggregate(
    base: Path, results_dir: Path, quick: bool, tasks: tuple[str, ...], tag: str
) -> list[dict[str, Any]]:
    if _recorded_settings(base, quick) is None and (old := published(results_dir, tag)) is not None:
        b, policy = old["budget"], old["policy"]  # no work directory here: the report's own settings
    else:
        b, policy = recorded(base, quick)
        old = published(results_dir, tag, b, policy)
    summaries, experts, runs, demos = [], {}, {}, {}
    for task in TASKS:
        merged = {(r["mode"], r["seed"]): r for r in (old["runs"].get(task, []) if old else [])}
        if task in tasks:
            for p in sorted((base / task).glob("*_s*/eval.json")):
                r = _job_result(p, b, policy)
                merged[(r["mode"], r["seed"])] = r
        if not merged:
            continue
        found = [merged[k] for k in sorted(merged, key=lambda k: (MODES.index(k[0]), k[1]))]
        summary = summarise(task, found)
        releases = _releases(found)
        if len(releases) > 1:
            # Another release may simulate the same episode differently: the same-episode pairs break.
            raise ValueError(
                f"{task}: the runs were simulated with MuJoCo {' and '.join(releases)}; pool runs of one "
                "release (rerun the others under it, or give another --name)"
            )
        ref = base / task / "experts.json"
        if task in tasks and ref.exists():
            experts[task], source = read_experts(ref), f"{ref} (delete it and rerun the study)"
        elif old and task in old["experts"]:
            experts[task] = old["experts"][task]
            source = f"{results_dir / tag}.json experts.{task} (rerun the study in a work directory)"
        if task in experts:
            # The experts' column is read as "on the same episodes": other rollouts or another release
            # break that.
            ref_release = experts[task].get("mujoco")
            if ref_release is not None and releases and ref_release != releases[0]:
                raise ValueError(
                    f"{task}: the experts' reference was simulated with MuJoCo {ref_release}, the runs with "
                    f"{releases[0]}; measure it again under {releases[0]}: {source}"
                )
            n = {experts[task][who]["n"] for who in ("force", "blind")}
            if n != {b.evals}:
                raise ValueError(
                    f"{task}: the experts' reference has {sorted(n)} rollouts, the study {b.evals}; "
                    f"measure it again on the study's episodes: {source}"
                )
        here = demonstrations(base, task, b.episodes) if task in tasks else None
        there = old["demonstrations"].get(task) if old else None
        if here is not None and there is not None and here != there:
            # The report's runs trained on other data than this directory's: they do not pool.
            raise ValueError(
                f"{task}: {data_root(base, task)} holds {here['episodes']} demonstrations, "
                f"{here['frames']} frames; {results_dir / tag}.json demonstrations.{task} "
                f"{there['episodes']}, {there['frames']}: the runs trained on other data (give another --name)"
            )
        if here or there:
            demos[task] = here or there
        summaries.append(summary)
        runs[task] = found
    payload = {
        "budget": b.__dict__,
        **dataclasses.asdict(policy),
        "image_size": IMAGE_SIZE,
        "summaries": summaries,
        "experts": experts,
        "demonstrations": demos,
        "runs": runs,
    }
    # Atomic: the report now holds runs that may exist nowhere else.
    write_text_beside(results_dir / f"{tag}.json", json.dumps(payload, indent=1), durable=True)
    md = ["## Positive control: offline behaviour cloning with and without force", ""]
    md += [markdown(s, experts.get(s["task"]), b, policy, demos.get(s["task"])) for s in summaries]
    write_text_beside(results_dir / f"{tag}.md", "\n".join(md))
    if summaries:
        plot(summaries, experts, results_dir / f"{tag}.png")
    log(f"wrote {results_dir / tag}.{{json,md,png}} ({sum(len(r) for r in runs.values())} runs)")
    return summaries
