"""Reading a DAgger run's progress from its files (the actor's rollout log, D_f, the learner's trace).

Every figure is computed here, once, from the files, so the live line, the final line and the summary
agree, and a resumed run counts all its rollouts: the online sample count is D_f's frame count, the mean
rollout time the mean of the logged rollouts' durations. Only the actor's time spent loading and waiting,
which no log holds, comes from this run's ``actor_summary.json``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from lerobot_lift.online.config import DAggerConfig
from lerobot_lift.online.rollout_log import BUDGET_REASON, ROLLOUT_LOG, mean_rollout_s, read_jsonl

ACTOR_SUMMARY = "actor_summary.json"
RECENT = 5  # rollouts in the live score


@dataclass
class RunStatus:
    rollouts: int
    online_samples: int
    interventions: int
    recent_score: float | None  # mean graded score of the last RECENT finished rollouts, rescues included
    # ... of those of them the policy ran alone (no intervention): what the policy itself achieves
    recent_autonomous: float | None
    recent_autonomous_n: int
    actor_checkpoint: int | None
    learner_step: int
    w_on: float | None
    loss_offline: float | None
    loss_online: float | None

    def line(self) -> str:
        def fmt(x, spec=".3f"):
            return "-" if x is None else format(x, spec)

        return (
            f"rollouts {self.rollouts} | online samples {self.online_samples} | interventions "
            f"{self.interventions} | score(last {RECENT}) {fmt(self.recent_score, '.2f')} with rescues, "
            f"{fmt(self.recent_autonomous, '.2f')} autonomous ({self.recent_autonomous_n} of them) | actor ckpt "
            f"{fmt(self.actor_checkpoint, 'd')} | learner step {self.learner_step} | w_on {fmt(self.w_on, '.2f')}"
            f" | loss off/on {fmt(self.loss_offline)}/{fmt(self.loss_online)}"
        )


def online_samples(cfg: DAggerConfig, rollouts: list[dict[str, Any]] | None = None) -> int:
    """D_f's frame count (what the learner trains on, kept across restarts); the last logged rollout's
    count while D_f's metadata cannot be read."""
    try:
        return int(json.loads((cfg.online_root / "meta" / "info.json").read_text())["total_frames"])
    except (OSError, ValueError, KeyError):
        rollouts = read_jsonl(cfg.actor_dir / ROLLOUT_LOG) if rollouts is None else rollouts
        return int(rollouts[-1]["online_samples"]) if rollouts else 0


def _mean(xs: list[float]) -> float | None:
    return sum(xs) / len(xs) if xs else None


def run_status(cfg: DAggerConfig) -> RunStatus:
    rollouts = read_jsonl(cfg.actor_dir / ROLLOUT_LOG)
    trace = read_jsonl(cfg.learner_trace)
    last = trace[-1] if trace else {}
    # Only whole rollouts are counted: not one cut at the sample budget, stopped by a signal or killed
    # (whose score was never seen: None).
    whole = [
        r
        for r in rollouts
        if r.get("reason") != BUDGET_REASON and not r.get("interrupted") and r.get("score") is not None
    ]
    recent = whole[-RECENT:]
    alone = [r["score"] for r in recent if r["interventions"] == 0]
    return RunStatus(
        rollouts=len(rollouts),
        online_samples=online_samples(cfg, rollouts),
        interventions=sum(r["interventions"] for r in rollouts),
        recent_score=_mean([r["score"] for r in recent]),
        recent_autonomous=_mean(alone),
        recent_autonomous_n=len(alone),
        actor_checkpoint=rollouts[-1]["checkpoint_step"] if rollouts else None,
        learner_step=int(last.get("step", 0)),
        w_on=last.get("w_on"),
        loss_offline=last.get("loss_offline"),
        loss_online=last.get("loss_online"),
    )


def finished(cfg: DAggerConfig) -> str | None:
    """Why the run in ``cfg``'s workdir is complete, in words, or None if it is not. Online: D_f (its own
    metadata, not the rollout log) holds the actor's whole sample budget and the actor ended cleanly (its
    summary written), where the run ends, the learner stopped at its last checkpoint; offline: the learner's
    last checkpoint is at its total steps."""
    try:
        step = int((cfg.learner_dir / "checkpoints" / "last").resolve(strict=True).name)
    except (OSError, ValueError):
        step = 0
    learner = f"the learner's last checkpoint is step {step} of {cfg.learner.steps}"
    if cfg.mode != "online":
        return learner if step >= cfg.learner.steps else None
    budget = cfg.actor.max_online_samples
    try:
        samples = int(json.loads((cfg.online_root / "meta" / "info.json").read_text())["total_frames"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if budget is None or samples < budget or not (cfg.actor_dir / ACTOR_SUMMARY).is_file():
        return None
    return f"D_f holds {samples} online samples of a {budget} budget; {learner}"


def summary_lines(cfg: DAggerConfig) -> list[str]:
    """The end-of-run summary: samples against the budget, where the actor's time went, throughput."""
    rollouts = read_jsonl(cfg.actor_dir / ROLLOUT_LOG)
    samples = online_samples(cfg, rollouts)
    path = cfg.actor_dir / ACTOR_SUMMARY
    if not rollouts:
        return [f"actor: no rollout finished; D_f holds {samples} samples"]
    budget = cfg.actor.max_online_samples
    lines = [
        f"actor: {len(rollouts)} rollouts, {samples} online samples" + _budget_note(samples, budget, rollouts)
    ]
    if not path.exists():
        return lines
    s = json.loads(path.read_text())
    mean_s = mean_rollout_s(rollouts)
    lines.append(
        f"actor time (this run): blocked on checkpoints {s['waiting_fraction']:.1%} (loading {s['loading_s']:.1f} s, "
        f"first push {s['waiting_s']:.1f} s, rolling out {s['rolling_s']:.1f} s); mean rollout {mean_s:.2f} s "
        f"over all {len(rollouts)}; end-of-round waits for a newer policy {s['round_wait_s']:.1f} s"
    )
    swap = (
        f"{s['mean_load_s']:.2f} s = {s['mean_load_s'] / mean_s:.1%} of a mean rollout" if mean_s > 0 else "-"
    )
    lines.append(
        f"throughput: {s['online_samples_per_minute']:.0f} online samples per minute (this run); "
        f"a checkpoint swap takes {swap}"
    )
    return lines


def _budget_note(samples: int, budget: int | None, rollouts: list[dict[str, Any]]) -> str:
    if budget is None:
        return ""
    if samples < budget:
        return f" of a {budget} budget"
    if samples == budget:
        cut = " (the last rollout cut at the budget)" if rollouts[-1].get("reason") == BUDGET_REASON else ""
        return f": the budget of {budget} reached{cut}"
    # The actor stops at the budget, so only a budget lowered below what D_f held can be passed.
    return f": {samples - budget} over the budget of {budget} (D_f held more when the budget was set)"
