"""A robot's wrench, checked every control tick before the policy or the corrector reads it.

Force/torque sensors drop out: a frame of NaN or Inf (a lost EtherCAT packet, a saturated amplifier). The
rule, the same on a sim robot and on a robot:

- a non-finite reading is replaced, *for the policy and the operator*, by the last good one, for at most
  ``hold_steps`` consecutive ticks; the frame is recorded as it was read, so D_f stores it as no force
  (``has_force`` = 0, the zero wrench);
- past that the sensor is **faulted**: on a sim robot the rollout ends with reason ``sensor_fault`` (its open
  correction saved); on a robot the policy holds the arm still until the sensor reads again (a correction
  under way goes on: the operator is in control);
- an observation that lacks a wrench component, or whose value is not a number, is malformed: the run stops
  with an error naming the component, after saving the open correction.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from numbers import Real
from typing import Any


class SensorFaultError(ValueError):
    """A robot observation whose wrench cannot be read; the message names the component."""


class WrenchGuard:
    """The last good wrench held over at most ``hold_steps`` non-finite ticks; then :attr:`faulted`."""

    def __init__(self, names: Sequence[str], hold_steps: int = 3) -> None:
        if isinstance(hold_steps, bool) or not isinstance(hold_steps, int) or hold_steps < 0:
            raise ValueError(f"sensor_hold_steps must be an int >= 0, got {hold_steps!r}")
        self.names = list(names)
        self.hold_steps = hold_steps
        self.bad_ticks = 0  # consecutive non-finite readings
        self.dropped = 0  # non-finite readings seen in all
        self._last: dict[str, float] | None = None

    @property
    def faulted(self) -> bool:
        return self.bad_ticks > self.hold_steps

    def reset(self) -> None:
        """A new episode: nothing to hold over from the last one."""
        self.bad_ticks = 0
        self._last = None

    def check(self, observation: dict[str, Any]) -> dict[str, Any]:
        """``observation`` for the policy: as read when its wrench is finite, else with the last good one
        (zeros before any) while the hold lasts. Raises :class:`SensorFaultError` if it is malformed."""
        values = {}
        for name in self.names:
            if name not in observation:
                raise SensorFaultError(
                    f"The robot's observation has no wrench component {name!r}; it reports {sorted(observation)}"
                )
            value = observation[name]
            if isinstance(value, bool) or not isinstance(value, Real):
                try:
                    value = float(value)
                except (TypeError, ValueError):
                    raise SensorFaultError(
                        f"Wrench component {name!r} is {type(value).__name__} {value!r}, not a number"
                    ) from None
            values[name] = float(value)
        if all(math.isfinite(v) for v in values.values()):
            self.bad_ticks = 0
            self._last = values
            return observation
        self.bad_ticks += 1
        self.dropped += 1
        held = self._last if self._last is not None else dict.fromkeys(self.names, 0.0)
        return {**observation, **held}
