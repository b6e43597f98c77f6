"""Every change this plugin makes to LeRobot's own modules, in one place (LeRobot 0.7.x).

LeRobot has no extension point yet for what these do, so each module here replaces one LeRobot name
(or extends one LeRobot table) and keeps what it replaces, for the standard case, unchanged:

- :mod:`~lerobot_lift.compat.processor`: per-sample batch keys survive the processor pipelines, and a
  saved pipeline's parsed config can be checked before LeRobot builds it;
- :mod:`~lerobot_lift.compat.datasets`: per-key frame offsets (the wrench chunk without H images);
- :mod:`~lerobot_lift.compat.pi05`: pi0.5 builds and accepts the extra model sizes of
  :mod:`~lerobot_lift.compat.variants` (``dummy``, custom);
- :mod:`~lerobot_lift.compat.train_loop`: the names ``lift-train`` swaps in ``lerobot_train`` for one
  run, and the learner's checkpoint publisher (scoped, not installed here);
- :mod:`~lerobot_lift.compat.video`: the project's commands pick the video decoder once and drop LeRobot's
  repeated pyav-fallback warning (called by each command, not installed here);
- :mod:`~lerobot_lift.compat.sim_robot`: what ``lift_dagger`` reads of LeRobot's sim robot (its gymnasium env)
  and a cycle timer that does not pace a sim (nothing replaced: read only).

:func:`install` (called by ``import lerobot_lift`` with LIFT's batch keys) applies the first three; it is
idempotent. This package imports LeRobot only: what it installs for LIFT is passed in.
``tests/test_compat.py`` checks that every LeRobot target still exists with the signature relied on, so
a LeRobot release that moves one fails there rather than at run time.
"""

from __future__ import annotations

from collections.abc import Sequence

from lerobot_lift.compat import datasets, pi05, processor


def install(batch_keys: Sequence[str] = ()) -> None:
    """Apply the process-wide patches; ``batch_keys`` are carried through the processor pipelines. Idempotent."""
    processor.install(batch_keys)
    datasets.install()
    pi05.install()


__all__ = ["install"]
