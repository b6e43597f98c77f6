"""Curves, tables and figures of an experiment's scores, for one training seed or pooled over several.

A *curve* is ``[(online samples, score), ...]`` of one variant, its first point the stage-one policy; a
*marker* is ``(samples, score)`` of a variant that trains offline on the same budget. Variants are named
by a :class:`Variant` table. Plots draw into a given matplotlib axes, so a figure may have one panel per
task (:func:`score_figure`).
"""

from __future__ import annotations

import json
import logging
import math
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

Curve = Sequence[tuple[int, float]]


@dataclass(frozen=True)
class Variant:
    label: str  # as it appears in tables and legends
    online: bool  # a curve over online samples, or one offline marker


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def score_figure(panels: int = 1, width: float = 7, height: float = 4.2) -> tuple[Any, list[Any]]:
    """A figure with ``panels`` axes side by side, each ``width`` x ``height`` inches."""
    fig, axes = pyplot().subplots(1, panels, figsize=(width * panels, height), squeeze=False)
    return fig, list(axes[0])


def style_score_axes(ax: Any, title: str, ylabel: str, legend_size: int) -> None:
    """The settings every score-vs-samples panel shares."""
    ax.set_xlabel("online samples (#)")
    ax.set_ylabel(ylabel)
    ax.set_ylim(-0.05, 1.05)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=legend_size, loc="best")


def save_figure(fig: Any, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    pyplot().close(fig)


OFFLINE_MARKERS = ("*", "D", "s", "P", "X")  # one shape per offline variant, so equal scores stay apart


def variant_styles(variants: Mapping[str, Variant]) -> dict[str, tuple[str, str]]:
    """(colour, offline marker) per variant, fixed by its place in ``variants``: the same in every plot,
    whichever variants a plot has."""
    colours = pyplot().rcParams["axes.prop_cycle"].by_key()["color"]
    offline = [name for name, v in variants.items() if not v.online]
    return {
        name: (
            colours[k % len(colours)],
            OFFLINE_MARKERS[offline.index(name) % len(OFFLINE_MARKERS)] if name in offline else "o",
        )
        for k, name in enumerate(variants)
    }


def _offline_x(x: float, name: str, variants: Mapping[str, Variant], span: float) -> float:
    """The offline variants' points side by side around their budget (each at ``x`` would hide the others)."""
    offline = [n for n, v in variants.items() if not v.online]
    return x + (offline.index(name) - (len(offline) - 1) / 2) * 0.02 * span


def plot_curves(
    ax: Any,
    curves: Mapping[str, Curve],
    markers: Mapping[str, tuple[int, float]],
    variants: Mapping[str, Variant],
) -> None:
    """One seed's curves (lines, a dot per scored checkpoint) and offline markers on ``ax``."""
    styles = variant_styles(variants)
    span = max([x for pts in curves.values() for x, _ in pts] + [x for x, _ in markers.values()] + [1])
    for name, pts in curves.items():
        xs, ys = zip(*pts, strict=True)
        ax.plot(
            xs, ys, marker="o", color=styles[name][0], label=f"{variants[name].label} (dot: a checkpoint)"
        )
    for name, (x, y) in markers.items():
        colour, shape = styles[name]
        ax.scatter(
            [_offline_x(x, name, variants, span)],
            [y],
            marker=shape,
            s=120,
            zorder=5,
            color=colour,
            edgecolors="black",
            linewidths=0.6,
            label=f"{variants[name].label} (offline, trained on {x} samples)",
        )


def curve_stats(pts: Curve) -> tuple[float, float, float]:
    """(mean over the online checkpoints, peak, final) of one curve; its first point is stage one."""
    mean = statistics.mean(y for _, y in pts[1:]) if len(pts) > 1 else pts[0][1]
    return mean, max(y for _, y in pts), pts[-1][1]


def summary_table(
    curves: Mapping[str, Curve], markers: Mapping[str, tuple[int, float]], variants: Mapping[str, Variant]
) -> str:
    """One seed's markdown table: peak, samples to reach it, final and mean score per variant."""
    rows = [
        "| variant | peak score | samples to reach the peak | final score | mean over the online checkpoints |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, pts in curves.items():
        mean, peak, final = curve_stats(pts)
        first = min(x for x, y in pts if y == peak)
        rows.append(f"| {variants[name].label} | {peak:.2f} | {first} | {final:.2f} | {mean:.2f} |")
    for name, (x, y) in markers.items():
        rows.append(f"| {variants[name].label} | {y:.2f} | {x} (offline, same budget) | {y:.2f} | - |")
    return "\n".join(rows)


def read_json(path: Path, what: str, remedy: str) -> Any:
    """``path`` parsed as JSON (plain data, no code), refused naming the file, ``what`` it should be and
    the ``remedy`` when it cannot be read or parsed."""
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"{path}: not a readable {what} ({err}); {remedy}") from err


def seed_results(tag: str, results: Path) -> dict[int, dict[str, Any]]:
    """Every training seed's ``<tag>.json`` (seed 0) or ``<tag>_seed<S>.json`` in ``results``, by seed."""
    found = {}
    for path in [results / f"{tag}.json", *sorted(results.glob(f"{tag}_seed*.json"))]:
        if path.exists():
            data = read_json(path, "report", "move it aside")
            seed = data.get("seed", 0) if isinstance(data, dict) else None
            if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
                raise ValueError(f"{path}: expected a report object with an integer seed >= 0")
            found[seed] = data
    return found


def on_grid(pts: Curve, grid: Sequence[int]) -> list[float]:
    """A curve with repeated sample counts averaged, interpolated linearly onto ``grid``."""
    by_x: dict[int, list[float]] = {}
    for x, y in pts:
        by_x.setdefault(int(x), []).append(float(y))
    xs = sorted(by_x)
    return [float(v) for v in np.interp(grid, xs, [statistics.mean(by_x[x]) for x in xs])]


def mean_sd(values: Sequence[float]) -> str:
    """``mean ± sd`` over seeds, or the one value."""
    if len(values) < 2:
        return f"{values[0]:.2f}"
    return f"{statistics.mean(values):.2f} ± {statistics.stdev(values):.2f}"


def outcomes_table(
    runs: Mapping[int, Mapping[str, Any]], variants: Mapping[str, Variant], early: int = 5
) -> str:
    """How rollouts ended, per variant, pooled over seeds: online checkpoints (step > 0), or offline finals.

    ``runs[seed]["scores"]`` maps ``"<variant>@<step or final>"`` to an evaluation result.
    """
    counts: dict[str, dict[str, int]] = {}
    early_sides: dict[str, int] = {}
    for run in runs.values():
        for key, res in run["scores"].items():
            name, _, at = key.partition("@")
            if name not in variants or not (at == "final" or (at.isdigit() and int(at) > 0)):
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
    for name in (n for n in variants if n in counts):
        c = counts[name]
        n = sum(c.values())
        cells = " | ".join(f"{c.get(r, 0) / n:.0%}" for r in reasons)
        rows.append(f"| {variants[name].label} | {n} | {cells} | {early_sides.get(name, 0) / n:.0%} |")
    return (
        "\n## How the rollouts ended (all seeds, online checkpoints or offline finals)\n\n"
        + "\n".join(rows)
        + "\n"
    )


def pooled_seeds(
    ax: Any, runs: Mapping[int, Mapping[str, Any]], variants: Mapping[str, Variant]
) -> tuple[list[str], dict[str, dict[int, float]]]:
    """Pool the seeds' curves and markers on ``ax`` (faint: each seed, bold: their mean).

    Returns the markdown rows of the pooled table and, per online variant, each seed's mean over its
    online checkpoints (for paired comparisons).
    """
    seeds = sorted(runs)
    online = max(r["budget"]["online"] for r in runs.values())
    grid = list(range(0, online + 1, max(1, online // 8)))
    rows = [
        "| variant | mean over online checkpoints | peak | final | per seed (mean over online checkpoints) |",
        "| --- | --- | --- | --- | --- |",
    ]
    styles = variant_styles(variants)
    per_seed_mean: dict[str, dict[int, float]] = {}
    for name, variant in variants.items():
        label = variant.label
        colour, shape = styles[name]
        if variant.online:
            have = [s for s in seeds if name in runs[s]["curves"]]
            if not have:
                continue
            stats = {s: curve_stats(runs[s]["curves"][name]) for s in have}
            per_seed_mean[name] = {s: v[0] for s, v in stats.items()}
            cells = [mean_sd([stats[s][i] for s in have]) for i in range(3)]
            each = ", ".join(f"seed {s}: {stats[s][0]:.2f}" for s in have)
            rows.append(f"| {label} | {cells[0]} | {cells[1]} | {cells[2]} | {each} |")
            curves = [on_grid(runs[s]["curves"][name], grid) for s in have]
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
            rows.append(f"| {label} (offline, same budget) | - | - | {mean_sd(vals)} | {each} |")
            x = _offline_x(online, name, variants, online)
            ax.scatter([x] * len(vals), vals, color=colour, marker=shape, s=40, alpha=0.5)
            ax.scatter(
                [x],
                [statistics.mean(vals)],
                color=colour,
                marker=shape,
                s=140,
                zorder=5,
                edgecolors="black",
                linewidths=0.6,
                label=f"{label} (offline, {online} samples: mean of {len(vals)}, small: each seed)",
            )
    # What the faint lines are: one legend entry, in grey, for every online variant.
    ax.plot([], [], color="grey", alpha=0.3, linewidth=1, label="thin faint line: one seed")
    return rows, per_seed_mean


def t95(n: int) -> float:
    """Two-sided 95% Student t quantile for n - 1 degrees of freedom (nan for n < 2: no spread to scale)."""
    if n < 2:
        return float("nan")
    from scipy import stats  # scipy is slow to import; only a report needs it

    return float(stats.t.ppf(0.975, n - 1))


def t_interval(diffs: Sequence[float]) -> tuple[float, float, list[float]]:
    """The mean of per-seed ``diffs``, their sd and the mean's 95% t interval over seeds (the sd and the
    interval nan from one seed, everything nan from none)."""
    mean = statistics.fmean(diffs) if diffs else float("nan")
    if len(diffs) < 2:
        return mean, float("nan"), [float("nan"), float("nan")]
    sd = statistics.stdev(diffs)
    half = t95(len(diffs)) * sd / math.sqrt(len(diffs))
    return mean, sd, [mean - half, mean + half]


def t_test_p(diffs: Sequence[float]) -> float:
    """Two-sided one-sample t test of per-seed ``diffs`` against 0 (nan below 2 seeds; 1 for all-zero diffs;
    diffs that are all the same non-zero value have no spread and give 0)."""
    if len(diffs) < 2:
        return float("nan")
    if not any(diffs):
        return 1.0
    from scipy import stats

    return float(stats.ttest_1samp(list(diffs), 0.0).pvalue)


def holm(pvalues: Mapping[str, float]) -> dict[str, float]:
    """Holm's step-down adjusted p-values of a family of claims (family-wise error control): the k-th
    smallest of m is multiplied by m - k + 1, kept monotone, capped at 1. A claim survives at level a when
    its adjusted p is <= a. A claim without a p (nan: fewer than 2 seeds) is refused by name: it is still
    part of the family, and leaving it out would make the others' correction smaller."""
    missing = [name for name, p in pvalues.items() if not math.isfinite(p)]
    if missing:
        raise ValueError(f"Holm needs a p for every claim of the family; none for {', '.join(missing)}")
    order = sorted(pvalues, key=pvalues.get)
    m, running, out = len(order), 0.0, {}
    for k, name in enumerate(order):
        running = max(running, min(1.0, (m - k) * pvalues[name]))
        out[name] = running
    return out


def sign_test(wins: int, losses: int) -> float:
    """Exact two-sided binomial p of ``wins`` against ``losses`` discordant pairs (McNemar's exact test)."""
    if wins + losses == 0:
        return 1.0
    from scipy import stats

    return float(stats.binomtest(wins, wins + losses, 0.5).pvalue)


def success_pairs(
    runs: Mapping[int, Mapping[str, Any]],
    variants: Mapping[str, Variant],
    reference: str,
    others: Sequence[str],
) -> list[str]:
    """Same-episode success pairs of ``reference`` against each of ``others``, over every seed and online
    checkpoint both have (``<variant>@<step>``, step > 0): rollout k of a checkpoint meets evaluation
    episode k whatever the variant (common random numbers), so the pairs where exactly one succeeds
    carry the evidence. Markdown items, with the exact sign test (it treats rollouts as independent, so
    it carries rollout noise only, not the seed-to-seed spread)."""
    lines = []
    for other in others:
        wins = losses = checkpoints = 0
        for run in runs.values():
            scores = run["scores"]
            for key, res in scores.items():
                name, _, at = key.partition("@")
                twin = scores.get(f"{other}@{at}")
                if name != reference or not (at.isdigit() and int(at) > 0) or twin is None:
                    continue
                mine, theirs = res.get("reasons", []), twin.get("reasons", [])
                if len(mine) != len(theirs):  # scored at another budget: its episodes do not pair up
                    logger.warning(
                        "success pairs: %s and %s@%s have %d and %d rollouts; not paired",
                        key,
                        other,
                        at,
                        len(mine),
                        len(theirs),
                    )
                    continue
                checkpoints += 1
                for a, b in zip(mine, theirs, strict=True):
                    wins += a == "success" and b != "success"
                    losses += b == "success" and a != "success"
        if checkpoints:
            lines.append(
                f"- {variants[reference].label} against {variants[other].label}, same-episode success pairs "
                f"over {checkpoints} checkpoints: {wins} won / {losses} lost (exact sign test p = "
                f"{sign_test(wins, losses):.2g})"
            )
    return lines


def paired_differences(
    per_seed_mean: Mapping[str, Mapping[int, float]],
    variants: Mapping[str, Variant],
    reference: str,
    others: Sequence[str],
) -> list[str]:
    """Per seed, ``reference`` minus each of ``others`` (mean over online checkpoints), as markdown items,
    with the 95% t interval of the mean difference from three seeds on (from two its quantile is 12.7)."""
    lines = []
    if reference not in per_seed_mean:
        return lines
    for other in others:
        common = sorted(set(per_seed_mean[reference]) & set(per_seed_mean.get(other, {})))
        if common:
            diffs = [per_seed_mean[reference][s] - per_seed_mean[other][s] for s in common]
            ahead = sum(d > 0 for d in diffs)
            mean, _, (lo, hi) = t_interval(diffs)
            ci = f", 95% t interval [{lo:+.2f}, {hi:+.2f}]" if len(diffs) >= 3 else ""
            lines.append(
                f"- {variants[reference].label} minus {variants[other].label}, mean over online checkpoints, "
                "per seed: "
                + ", ".join(f"{d:+.2f}" for d in diffs)
                + f" (mean {mean:+.2f}{ci}; {variants[reference].label} ahead in {ahead} of {len(diffs)})"
            )
    return lines
