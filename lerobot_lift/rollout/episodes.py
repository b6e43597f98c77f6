"""``lift_dagger`` on a sim robot: every episode is one rollout, logged, resumable, filmed on request.

One line per finished rollout goes to ``<log_dir>/rollouts.jsonl`` (:class:`~lerobot_lift.online.rollout_log.
RolloutLog`): end reason (``success``, ``safety_wrench``, ``time_limit``, ..., ``interrupted``,
``sample_budget``, ``sensor_fault``), graded score, the corrector's steps and triggers, the D_f episodes it
wrote, the checkpoint step and D_f's size. After a kill, the killed rollout's saved segments are logged first
(reason ``killed``) and the run resumes at the next rollout index, so every D_f episode belongs to exactly
one logged rollout. Rollout ``r`` starts the sim with seed ``seed + r``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_lift.keys import ENV_SCORE, ENV_WRENCH
from lerobot_lift.online.progress import RolloutFilm
from lerobot_lift.online.rollout_log import RolloutLog, log_killed_rollouts, resume_index
from lerobot_lift.sim.ending import end_reason

logger = logging.getLogger(__name__)


@dataclass
class OpenRollout:
    """What a rollout has done so far."""

    index: int
    checkpoint_step: int
    started: float = field(default_factory=time.perf_counter)
    steps: int = 0
    interventions: int = 0
    triggers: list[str] = field(default_factory=list)
    segments: list[int] = field(default_factory=list)
    film: RolloutFilm | None = None


def sim_outcome(latest: Any) -> tuple[str, float, bool]:
    """(end reason, graded score, success) of a sim robot's finished episode (``SimRobot.latest``)."""
    metrics = {name: float(np.asarray(value).reshape(-1)[0]) for name, value in latest.metrics.items()}
    success = bool(np.asarray(latest.is_success).reshape(-1)[0])
    reason = end_reason(metrics)
    if reason is None:
        reason = "success" if success else ("terminated" if bool(latest.terminated[0]) else "time_limit")
    return reason, metrics.get(ENV_SCORE, 0.0), success


class SimRollouts:
    """The rollout log of a sim robot's episodes, and the rollout in progress."""

    def __init__(
        self,
        log_dir: str | Path,
        meta: Any,
        *,
        max_rollouts: int | None = None,
        film_every: int | None = None,
        on_rollout: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        self.dir = Path(log_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.log = RolloutLog(self.dir)
        log_killed_rollouts(self.log, meta)
        self.next_index = resume_index(self.log, meta)
        self.max_rollouts = max_rollouts
        self.film_every = film_every
        self.on_rollout = on_rollout
        self.open: OpenRollout | None = None
        self.rolling_s = 0.0

    def done(self) -> bool:
        return self.max_rollouts is not None and self.next_index >= self.max_rollouts

    def begin(self, checkpoint_step: int) -> OpenRollout:
        index = self.next_index
        filmed = bool(self.film_every) and index % self.film_every == 0
        self.open = OpenRollout(index, checkpoint_step, film=RolloutFilm() if filmed else None)
        return self.open

    def step(self, env: Any, wrench: np.ndarray, intervention: bool, trigger: str | None) -> None:
        """One control step of the open rollout; ``env`` renders its film frame (None: no film)."""
        rollout = self.open
        rollout.steps += 1
        if intervention:
            rollout.interventions += 1
            if trigger:
                rollout.triggers.append(trigger)
        if rollout.film is not None and env is not None:
            rollout.film.add(env, {ENV_WRENCH: wrench}, intervention)

    def segment_info(self, reason: str) -> dict[str, Any]:
        """The episode info of the open rollout's next D_f segment."""
        rollout = self.open
        return {"rollout": rollout.index, "segment": len(rollout.segments), "reason": reason}

    def finish(
        self, reason: str, score: float | None, success: bool, online_samples: int, checkpoint_step: int
    ) -> dict[str, Any] | None:
        """Log the open rollout; None (nothing logged) if it ended before its first step and saved nothing,
        so that a restart runs it again."""
        rollout, self.open = self.open, None
        if rollout is None or (rollout.steps == 0 and not rollout.segments):
            return None
        duration = time.perf_counter() - rollout.started
        record = {
            "rollout": rollout.index,
            "checkpoint_step": checkpoint_step,
            "reason": reason,
            "interrupted": reason == "interrupted",
            "score": None if score is None else float(score),
            "is_success": bool(success),
            "steps": rollout.steps,
            "interventions": rollout.interventions,
            "triggers": rollout.triggers,
            "episodes": rollout.segments,
            "online_samples": int(online_samples),
            "duration_s": duration,
            "time": time.time(),
        }
        self.log.append(record)  # first: a film that cannot be saved must not lose the log line
        if rollout.film is not None:
            title = f"rollout {rollout.index}, checkpoint step {checkpoint_step}: {reason}, score {record['score'] or 0:.2f}"
            try:
                rollout.film.save(self.dir / "films" / f"rollout_{rollout.index:05d}.png", title)
            except Exception as e:  # a picture, not data: the run goes on
                logger.warning("lift_dagger: the film of rollout %d was not saved: %r", rollout.index, e)
        self.rolling_s += duration
        self.next_index = rollout.index + 1
        if self.on_rollout is not None:
            self.on_rollout(record)
        return record
