"""Curves, tables and figures of an experiment's scores, for one training seed or pooled over several.

A *curve* is ``[(online samples, score), ...]`` of one variant, its first point the stage-one policy; a
*marker* is ``(samples, score)`` of a variant that trains offline on the same budget. Variants are named
by a :class:`Variant` table. Plots draw into a given matplotlib axes, so a figure may have one panel per
task (:func:`score_figure`).
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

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


def plot_curves(
    ax: Any,
    curves: Mapping[str, Curve],
    markers: Mapping[str, tuple[int, float]],
    variants: Mapping[str, Variant],
) -> None:
    """One seed's curves (lines) and offline markers (stars) on ``ax``."""
    for name, pts in curves.items():
        xs, ys = zip(*pts, strict=True)
        ax.plot(xs, ys, marker="o", label=variants[name].label)
    for name, (x, y) in markers.items():
        ax.scatter([x], [y], marker="*", s=160, zorder=5, label=variants[name].label + " (offline)")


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


def seed_results(tag: str, results: Path) -> dict[int, dict[str, Any]]:
    """Every training seed's ``<tag>.json`` (seed 0) or ``<tag>_seed<S>.json`` in ``results``, by seed."""
    found = {}
    for path in [results / f"{tag}.json", *sorted(results.glob(f"{tag}_seed*.json"))]:
        if path.exists():
            data = json.loads(path.read_text())
            found[int(data.get("seed", 0))] = data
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
    plt = pyplot()
    seeds = sorted(runs)
    online = max(r["budget"]["online"] for r in runs.values())
    grid = list(range(0, online + 1, max(1, online // 8)))
    rows = [
        "| variant | mean over online checkpoints | peak | final | per seed (mean over online checkpoints) |",
        "| --- | --- | --- | --- | --- |",
    ]
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    per_seed_mean: dict[str, dict[int, float]] = {}
    for k, (name, variant) in enumerate(variants.items()):
        label = variant.label
        colour = colours[k % len(colours)]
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
    return rows, per_seed_mean


def paired_differences(
    per_seed_mean: Mapping[str, Mapping[int, float]],
    variants: Mapping[str, Variant],
    reference: str,
    others: Sequence[str],
) -> list[str]:
    """Per seed, ``reference`` minus each of ``others`` (mean over online checkpoints), as markdown items."""
    lines = []
    if reference not in per_seed_mean:
        return lines
    for other in others:
        common = sorted(set(per_seed_mean[reference]) & set(per_seed_mean.get(other, {})))
        if common:
            diffs = [per_seed_mean[reference][s] - per_seed_mean[other][s] for s in common]
            ahead = sum(d > 0 for d in diffs)
            lines.append(
                f"- {variants[reference].label} minus {variants[other].label}, mean over online checkpoints, "
                "per seed: "
                + ", ".join(f"{d:+.2f}" for d in diffs)
                + f" (mean {statistics.mean(diffs):+.2f}; {variants[reference].label} ahead in {ahead} of "
                f"{len(diffs)})"
            )
    return lines
