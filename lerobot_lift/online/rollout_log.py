"""The actor's rollout log: one JSON line per finished rollout, kept whole across kills."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from lerobot_lift.data import fsutil

ROLLOUT_LOG = "rollouts.jsonl"
BUDGET_REASON = "sample_budget"  # a rollout the actor ended because D_f reached its sample budget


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
