"""A process-local feed of per-source training losses, from the training loop to the adaptive sampler.

The ``lift-train`` hook publishes ``loss_offline`` / ``loss_online`` once per learner step, from the
policy's output dict (averaged over ranks); the adaptive sampler subscribes. The policy only reports the
losses: any policy whose output dict has these keys drives the sampler, and none knows the data loader.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Mapping

from lerobot_lift.keys import SOURCE_LOSS_KEYS

logger = logging.getLogger(__name__)

Callback = Callable[[Mapping[str, float]], None]

_lock = threading.Lock()
_subscribers: list[Callback] = []


def _as_float(value) -> float:
    # Accept 0-dim tensors and numpy scalars without importing torch here.
    return float(value.item() if hasattr(value, "item") else value)


def publish_source_losses(losses: Mapping[str, float]) -> None:
    """Send this step's per-source losses to every subscriber.

    Only ``loss_offline`` and ``loss_online`` are forwarded (a batch without one source omits its key);
    non-finite values are dropped with a warning rather than poisoning the sampler's windows.
    """
    clean: dict[str, float] = {}
    for key in SOURCE_LOSS_KEYS:
        if key in losses and losses[key] is not None:
            value = _as_float(losses[key])
            if math.isfinite(value):
                clean[key] = value
            else:
                logger.warning(f"Ignoring non-finite {key}={value}")
    if not clean:
        return
    with _lock:
        subscribers = list(_subscribers)
    for callback in subscribers:
        callback(clean)


def subscribe(callback: Callback) -> Callable[[], None]:
    """Register ``callback(losses)``; returns a function that unsubscribes it (idempotent)."""
    with _lock:
        _subscribers.append(callback)

    def unsubscribe() -> None:
        with _lock:
            if callback in _subscribers:
                _subscribers.remove(callback)

    return unsubscribe
