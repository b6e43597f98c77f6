"""How an episode ended, in the env's step info: ``reason`` for the project, one-hot ``metrics`` for LeRobot.

No MuJoCo here: ``import lerobot_lift`` loads this through the registration.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from lerobot_lift.keys import END_REASON_PREFIX, ENV_METRICS, ENV_REASON

__all__ = ["end_info", "end_reason"]


def end_info(info: Mapping[str, Any], reason: str) -> dict[str, Any]:
    """``info`` of an episode's last step: ``reason``, and the same as LeRobot's one-hot ``metrics`` entry.

    ``lerobot-eval`` keeps only float metrics (each episode's last value, in ``eval_info.json``'s
    ``per_episode[i]["metrics"]``), so the reason travels there as ``end_<reason>: 1.0``.
    """
    metrics = {**info.get(ENV_METRICS, {}), f"{END_REASON_PREFIX}{reason}": 1.0}
    return {**info, ENV_REASON: reason, ENV_METRICS: metrics}


def end_reason(metrics: Mapping[str, float]) -> str | None:
    """The end reason in one episode's ``metrics`` (as in ``eval_info.json``); None if none was reported.

    An episode cut short by ``--eval.max_episode_steps`` below the env's own limit reports none.
    """
    ended = [
        k.removeprefix(END_REASON_PREFIX) for k, v in metrics.items() if k.startswith(END_REASON_PREFIX) and v
    ]
    if len(ended) > 1:
        raise ValueError(f"More than one end reason in {dict(metrics)}")
    return ended[0] if ended else None
