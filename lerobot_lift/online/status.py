"""Reading a DAgger run's progress from its files (the actor's rollout log, the learner's trace)."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot_lift.online.config import DAggerConfig
from lerobot_lift.online.rollout_log import ROLLOUT_LOG, read_jsonl


@dataclass
class RunStatus:
    rollouts: int
    online_samples: int
    interventions: int
    recent_score: float | None  # mean graded score of the last 5 rollouts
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
            f"{self.interventions} | score(last 5) {fmt(self.recent_score, '.2f')} | actor ckpt "
            f"{fmt(self.actor_checkpoint, 'd')} | learner step {self.learner_step} | w_on {fmt(self.w_on, '.2f')}"
            f" | loss off/on {fmt(self.loss_offline)}/{fmt(self.loss_online)}"
        )


def run_status(cfg: DAggerConfig) -> RunStatus:
    rollouts = read_jsonl(cfg.actor_dir / ROLLOUT_LOG)
    trace = read_jsonl(cfg.learner_trace)
    last = trace[-1] if trace else {}
    # A killed rollout's score was never seen (None).
    recent = [r["score"] for r in rollouts[-5:] if r.get("score") is not None]
    return RunStatus(
        rollouts=len(rollouts),
        online_samples=rollouts[-1]["online_samples"] if rollouts else 0,
        interventions=sum(r["interventions"] for r in rollouts),
        recent_score=sum(recent) / len(recent) if recent else None,
        actor_checkpoint=rollouts[-1]["checkpoint_step"] if rollouts else None,
        learner_step=int(last.get("step", 0)),
        w_on=last.get("w_on"),
        loss_offline=last.get("loss_offline"),
        loss_online=last.get("loss_online"),
    )
