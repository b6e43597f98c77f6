"""The actor's rollout log: one JSON line per finished rollout, kept whole across kills."""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any

from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

from lerobot_lift.data import fsutil
from lerobot_lift.data.recorder import episode_info

logger = logging.getLogger(__name__)

ROLLOUT_LOG = "rollouts.jsonl"
BUDGET_REASON = "sample_budget"  # a rollout the actor ended because D_f reached its sample budget
# The end reasons of rollouts that did not run to their end.
INTERRUPTED = "interrupted"  # stopped by a signal: the open segment was saved
KILLED = "killed"  # the process died: logged on restart from the segments it had saved
SENSOR_FAULT = "sensor_fault"  # the wrench read non-finite too long, or the observation was malformed


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """Every whole JSON line of ``path`` (none if it is missing); a line being written or cut is skipped."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def mean_rollout_s(records: list[dict[str, Any]]) -> float:
    """Mean wall time of the logged rollouts with a known duration (all of them, across restarts; a killed
    rollout's is unknown: None); 0 for none."""
    durations = [float(r["duration_s"]) for r in records if r.get("duration_s") is not None]
    return sum(durations) / len(durations) if durations else 0.0


class RolloutLog:
    """``<directory>/rollouts.jsonl``; opening it drops a last line cut by a kill."""

    def __init__(self, directory: str | Path):
        self.path = Path(directory) / ROLLOUT_LOG
        self._repair()

    def _repair(self) -> None:
        # So that the next record starts on a line of its own.
        if self.path.exists():
            text = self.path.read_text()
            if text and not text.endswith("\n"):
                # Atomically: a kill during the repair must not lose the whole lines before the cut one.
                fsutil.write_text_beside(self.path, text[: text.rfind("\n") + 1], durable=True)

    def records(self) -> list[dict[str, Any]]:
        return read_jsonl(self.path)

    def last_rollout(self) -> int:
        """The index of the last rollout logged; -1 for none."""
        return max((r["rollout"] for r in self.records()), default=-1)

    def append(self, record: dict[str, Any]) -> None:
        """Add one rollout's record, on disk when this returns."""
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())


def resume_index(log: RolloutLog, meta: LeRobotDatasetMetadata) -> int:
    """The rollout after the last one that left any trace: a log line or a saved D_f segment."""
    last = log.last_rollout()
    for ep in range(meta.total_episodes):
        last = max(last, int(episode_info(meta, ep).get("rollout", -1)))
    return last + 1


def log_killed_rollouts(log: RolloutLog, meta: LeRobotDatasetMetadata) -> list[dict]:
    """Log the rollouts whose segments are in D_f but which have no log line (the process was killed).

    So that every D_f episode is named by exactly one line of the log. Returns the records appended.
    """
    logged = log.last_rollout()
    orphans: dict[int, list[int]] = {}
    for ep in range(meta.total_episodes):
        rollout = int(episode_info(meta, ep).get("rollout", -1))
        if rollout > logged:
            orphans.setdefault(rollout, []).append(ep)
    records = []
    for rollout, episodes in sorted(orphans.items()):
        infos = [episode_info(meta, ep) for ep in episodes]
        record = {
            "rollout": rollout,
            "checkpoint_step": infos[-1].get("checkpoint_step"),
            "reason": KILLED,
            "interrupted": True,
            "score": None,  # the rollout's end was never seen
            "is_success": False,
            "steps": None,
            "interventions": int(sum(meta.episodes[ep]["length"] for ep in episodes)),
            "triggers": [],
            "episodes": episodes,
            "online_samples": int(meta.episodes[episodes[-1]]["dataset_to_index"]),
            "duration_s": None,
            "time": time.time(),
        }
        log.append(record)
        records.append(record)
        logger.warning(
            "actor: rollout %d was killed after saving D_f episodes %s; logged with reason %r",
            rollout,
            episodes,
            KILLED,
        )
    return records
