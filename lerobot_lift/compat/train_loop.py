"""Hooks into ``lerobot.scripts.lerobot_train``, LeRobot's training loop, which has no hook API.

``train`` looks up its helpers in its own module at call time, so ``lift-train`` swaps a few of them for
the duration of one run (:func:`hooked`), and the DAgger learner wraps ``update_last_checkpoint`` to
publish each checkpoint (:func:`after_last_checkpoint`). Neither is applied by
:func:`lerobot_lift.compat.install`: both belong to a process that runs the loop.

:class:`BuiltInProcess` lets a ``TrainPipelineConfig`` subclass be built in process rather than parsed
from a command line, resumes included.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from lerobot.configs.train import TrainPipelineConfig
from lerobot.scripts import lerobot_train

# The names `lift-train` replaces; tests/test_compat.py checks their signatures.
HOOKABLE: tuple[str, ...] = (
    "make_train_eval_datasets",
    "EpisodeAwareSampler",
    "compute_sampler_state",
    "save_checkpoint",
    "update_policy",
    "make_pre_post_processors",
)


@contextlib.contextmanager
def hooked(replacements: Mapping[str, Callable[..., Any]]) -> Iterator[dict[str, Callable[..., Any]]]:
    """Swap ``lerobot_train``'s helpers for ``replacements`` while the block runs; yields the originals."""
    unknown = sorted(set(replacements) - set(HOOKABLE))
    if unknown:
        raise ValueError(f"Not a hookable lerobot_train name: {unknown}; expected some of {HOOKABLE}")
    originals = {name: getattr(lerobot_train, name) for name in replacements}
    for name, fn in replacements.items():
        setattr(lerobot_train, name, fn)
    try:
        yield originals
    finally:
        for name, fn in originals.items():
            setattr(lerobot_train, name, fn)


class BuiltInProcess:
    """Mixin for a ``TrainPipelineConfig`` subclass: a resume built in process names its checkpoint itself.

    ``TrainPipelineConfig.validate`` resolves ``--policy.path`` and, on ``--resume``, ``--config_path``
    from ``sys.argv``; a config built in process has no such command line. One that sets ``resume`` and
    ``checkpoint_path`` (what LeRobot would resolve ``--config_path`` to) skips that resolution.
    """

    def _resolve_pretrained_from_cli(self) -> None:
        if self.resume and self.checkpoint_path is not None:  # type: ignore[attr-defined]
            return
        super()._resolve_pretrained_from_cli()  # type: ignore[misc]


def run(cfg: TrainPipelineConfig) -> None:
    """LeRobot's ``train`` on an already parsed config (its CLI-parsing decorator skipped)."""
    lerobot_train.train.__wrapped__(cfg)


def after_last_checkpoint(callback: Callable[[Path], None]) -> None:
    """Call ``callback(checkpoint_dir)`` each time LeRobot points its ``last`` link at a new checkpoint.

    Once per process: a second call keeps the first callback.
    """
    original = lerobot_train.update_last_checkpoint
    if getattr(original, "__lift_callback__", None) is not None:
        return

    def update_last_checkpoint(checkpoint_dir: Path) -> None:
        original(checkpoint_dir)
        callback(Path(checkpoint_dir))

    update_last_checkpoint.__lift_callback__ = callback  # type: ignore[attr-defined]
    lerobot_train.update_last_checkpoint = update_last_checkpoint
