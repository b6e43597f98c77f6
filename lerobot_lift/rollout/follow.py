"""The running policy following a learner's checkpoint channel, in place, validated, unfit checkpoints quarantined.

LeRobot's rollout engine holds the policy and its pipelines, so a newer checkpoint is copied *into* them
(:func:`lerobot_lift.online.swap.swap_in_place`: the weights, or the PEFT adapter, and the normaliser
statistics). Before it runs a step it must prove fit: every tensor finite, the same config but for what only
names or trains a checkpoint, weights that fit by name and shape, and a dry run of the live pipeline on a real
observation giving a finite action of the action's shape. A checkpoint that fails is **quarantined**
(``QUARANTINE.json`` in its channel directory) so that no later follower loads it again; the running weights
and statistics are put back first. A failure that is this machine's, not the checkpoint's (out of memory, a
disk error), is raised as itself and leaves the checkpoint eligible; a checkpoint pruned from the channel
while it was being read is skipped by this process only.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from draccus.utils import DraccusException
from lerobot.configs import PreTrainedConfig
from safetensors import SafetensorError, safe_open

from lerobot_lift.online.bundle import CheckpointValidationError
from lerobot_lift.online.checkpoints import CheckpointChannel, PublishedCheckpoint
from lerobot_lift.online.swap import ADAPTER_WEIGHTS, CheckpointMismatchError, swap_in_place
from lerobot_lift.policy.grafting import CheckpointKeyError, load_weights, resolve_weights_file

logger = logging.getLogger(__name__)

# What proves a checkpoint unfit: its files, config or outputs are wrong (the validation errors above, a
# config that does not parse, weights that do not decode). Any other error is raised as itself.
UNFIT_ERRORS: tuple[type[BaseException], ...] = (
    CheckpointValidationError,
    CheckpointMismatchError,
    CheckpointKeyError,
    SafetensorError,
    DraccusException,
    ValueError,  # json.JSONDecodeError, a config field out of range
    TypeError,
    KeyError,
)
# This machine's trouble: raised as itself, the checkpoint stays eligible.
MACHINE_ERRORS: tuple[type[BaseException], ...] = (MemoryError, torch.OutOfMemoryError, OSError)


@dataclass
class FollowTiming:
    """Seconds spent loading checkpoints and waiting for them, since the follower started."""

    loads: int = 0
    loading_s: float = 0.0
    waiting_s: float = 0.0  # for the first checkpoint
    round_wait_s: float = 0.0  # for a newer one at the end of a DAgger round (by design)
    started_at: float = field(default_factory=time.time)


class CheckpointFollower:
    """The newest fit checkpoint of a channel, copied into a running policy and its pipelines.

    ``dry_run`` computes one action (numpy) from a real observation through the live pipeline and resets the
    policy after; :meth:`pull` raises nothing for a checkpoint that is unfit.
    """

    def __init__(
        self,
        channel_root: str | Path,
        policy: Any,
        preprocessor: Any,
        postprocessor: Any,
        running_config: PreTrainedConfig,
        running_path: str | Path,
        action_dim: int,
        dry_run: Callable[[], Any] | None = None,
    ) -> None:
        self.channel = CheckpointChannel(channel_root)
        self.policy, self.preprocessor, self.postprocessor = policy, preprocessor, postprocessor
        self.running_config = running_config
        self.running_path = Path(running_path)
        self.action_dim = action_dim
        self.dry_run = dry_run
        self.step = 0  # 0: the checkpoint the run started from
        self.rejected: set[int] = set()  # refused by this process (quarantined ones are refused by all)
        self.timing = FollowTiming()

    # ----- what is newer ------------------------------------------------------------------------------
    def newer(self) -> PublishedCheckpoint | None:
        """The channel's newest verified checkpoint, if newer than the running one and not refused."""
        ckpt = self.channel.latest()
        if ckpt is None or ckpt.step <= self.step or ckpt.step in self.rejected:
            return None
        return ckpt

    def wait_for_newer(self, timeout_s: float, stop: Callable[[], bool], first: bool = False) -> None:
        """Wait up to ``timeout_s`` (or until ``stop()``) for a newer checkpoint to be published."""
        start = time.perf_counter()
        deadline = time.monotonic() + timeout_s
        while self.newer() is None and time.monotonic() < deadline and not stop():
            time.sleep(0.2)
        spent = time.perf_counter() - start
        if first:
            self.timing.waiting_s += spent
        else:
            self.timing.round_wait_s += spent

    # ----- the swap -----------------------------------------------------------------------------------
    def pull(self) -> bool:
        """Run the newest fit checkpoint if it is newer; True if the running policy changed."""
        ckpt = self.newer()
        if ckpt is None:
            return False
        start = time.perf_counter()
        self.timing.loads += 1
        try:
            self._swap(ckpt)
        except FileNotFoundError as e:  # pruned from the channel while it was read: gone, not unfit
            self.rejected.add(ckpt.step)
            logger.warning(
                "lift_dagger: checkpoint step %d vanished while loading (%s); skipped", ckpt.step, e
            )
            return False
        except MACHINE_ERRORS:
            raise
        except UNFIT_ERRORS as e:
            self._quarantine(ckpt, e)
            return False
        finally:
            self.timing.loading_s += time.perf_counter() - start
        logger.info("lift_dagger: running checkpoint step %d from %s", ckpt.step, ckpt.path)
        return True

    def _swap(self, ckpt: PublishedCheckpoint) -> None:
        restore = self._restorer()
        new_config = swap_in_place(
            self.policy, self.preprocessor, self.postprocessor, self.running_config, ckpt.path
        )
        try:
            self._check(ckpt)
        except BaseException:
            restore()
            raise
        self.step, self.running_config, self.running_path = ckpt.step, new_config, ckpt.path

    def _check(self, ckpt: PublishedCheckpoint) -> None:
        if self.dry_run is None:
            return
        try:
            action = self.dry_run()
        except MACHINE_ERRORS:
            raise
        except Exception as e:
            raise CheckpointValidationError(
                f"{ckpt.path}: the dry run of the live pipeline failed: {e!r}"
            ) from e
        action = torch.as_tensor(action).reshape(-1)
        if action.shape != (self.action_dim,):
            raise CheckpointValidationError(
                f"{ckpt.path}: the dry run gave an action of shape {tuple(action.shape)}, expected ({self.action_dim},)"
            )
        if not torch.isfinite(action).all():
            raise CheckpointValidationError(
                f"{ckpt.path}: the dry run gave a non-finite action {action.tolist()}"
            )

    def _quarantine(self, ckpt: PublishedCheckpoint, error: BaseException) -> None:
        self.rejected.add(ckpt.step)
        try:
            self.channel.quarantine(ckpt, f"{type(error).__name__}: {error}")
        except OSError as write_error:  # a read-only channel: refused by this process only
            logger.warning("lift_dagger: could not quarantine step %d (%s)", ckpt.step, write_error)
        logger.warning(
            "lift_dagger: checkpoint step %d refused and quarantined (%s); keeping step %d",
            ckpt.step,
            error,
            self.step,
        )

    def _restorer(self) -> Callable[[], None]:
        """What puts the running weights and statistics back, made before the swap overwrites them.

        The statistics are copied (small). The weights are read back from the running checkpoint's file,
        opened now (memory-mapped, so a prune of the channel cannot take it away); only where it cannot be
        opened is a copy of the weights taken.
        """
        states = [
            (step, {k: v.clone() for k, v in step.state_dict().items()})
            for pipeline in (self.preprocessor, self.postprocessor)
            for step in pipeline.steps
            if step.state_dict()
        ]
        adapter = self.running_path / ADAPTER_WEIGHTS
        weights: Callable[[], None]
        if adapter.is_file() or type(self.policy).__name__ == "PeftModel":
            from peft import get_peft_model_state_dict, set_peft_model_state_dict

            saved = {k: v.detach().clone() for k, v in get_peft_model_state_dict(self.policy).items()}

            def weights() -> None:
                set_peft_model_state_dict(self.policy, saved)
        else:
            try:
                handle = safe_open(resolve_weights_file(self.running_path), framework="pt")

                def weights() -> None:
                    tensors = {name: handle.get_tensor(name) for name in handle.keys()}  # noqa: SIM118
                    with torch.no_grad():
                        load_weights(self.policy, self.running_config, tensors)
            except Exception:
                copied = {k: v.detach().to("cpu", copy=True) for k, v in self.policy.state_dict().items()}

                def weights() -> None:
                    with torch.no_grad():
                        self.policy.load_state_dict(copied)

        def restore() -> None:
            weights()
            for step, state in states:
                step.load_state_dict(state)
            self.policy.reset()

        return restore
