"""LeRobot's training loop on D_v + a growing D_f, through a small hook in it (``lift-train``, the learner).

:class:`LIFTTrainPipelineConfig` is ``lerobot-train``'s config plus:

- ``--online.repo_id`` / ``--online.root``: D_f, a local dataset that may grow while training runs;
- ``--sampler.kind=symmetric|adaptive`` and its parameters (``--sampler.online_ratio``,
  ``--sampler.window``, ``--sampler.alpha``, ``--sampler.w_min``, ``--sampler.w_max``, ...).

It runs LeRobot's unmodified ``lerobot.scripts.lerobot_train.train``. :class:`LIFTTrainingHooks`
swaps, for the duration of the run, six names that loop looks up in its module
(:func:`lerobot_lift.compat.train_loop.hooked`):

========================== ============================================================================
``make_train_eval_datasets`` builds D_v as LeRobot does, D_f as a :class:`GrowingLeRobotDataset`, and
                           returns their :class:`LIFTMixedDataset` (mixed stats feed the normaliser)
``EpisodeAwareSampler``    returns the symmetric or adaptive :mod:`~lerobot_lift.data.samplers` sampler
``compute_sampler_state``  returns the sampler state saved with the checkpoint (exact resume)
``save_checkpoint``        also saves the sampler state in ``training_state/lift_sampler.json`` (main process)
``update_policy``          after each optimiser step: publishes per-source losses, polls D_f (multi-GPU:
                           rank 0's view is broadcast), logs ``w_on`` / ``frac_online`` / D_f size
``make_pre_post_processors`` carries the mix's per-sample keys through a non-LIFT policy's preprocessor
========================== ============================================================================

Checkpointing, ``--resume``, ``torchrun`` (LeRobot's distributed runtime), trackio and the console log are LeRobot's. Without
``--online``, :func:`run` is ``lerobot-train``. The command is :mod:`lerobot_lift.scripts.lift_train`; the
DAgger learner (:mod:`lerobot_lift.online.learner`) builds the config in process and calls :func:`run`.
"""
# No `from __future__ import annotations`: draccus reads these dataclasses' field types at run time.

import contextlib
import inspect
import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.distributed import is_main_process
from lerobot.processor.converters import batch_to_transition
from lerobot.transforms import ImageTransforms
from lerobot.utils.constants import TRAINING_STATE_DIR

from lerobot_lift.compat import datasets as compat_datasets
from lerobot_lift.compat import train_loop
from lerobot_lift.data import feedback, fsutil
from lerobot_lift.data.growing import GrowingLeRobotDataset
from lerobot_lift.data.integrity import check_local
from lerobot_lift.data.mixing import LIFTMixedDataset
from lerobot_lift.data.samplers import (
    AdaptiveMixSampler,
    MixSampler,
    MixSamplerConfig,
    SymmetricMixSampler,
    make_mix_sampler,
)
from lerobot_lift.keys import (
    LIFT_BATCH_KEYS,
    LOSS_OFFLINE,
    LOSS_ONLINE,
    SOURCE,
    SOURCE_LOSS_KEYS,
    SOURCE_ONLINE,
)
from lerobot_lift.policy.processor_lift import LIFTBatchToTransition

logger = logging.getLogger(__name__)

SAMPLER_STATE_FILE = "lift_sampler.json"


@dataclass
class OnlineDatasetConfig:
    # D_f: a local LeRobot dataset (it may be empty and grow while training runs).
    repo_id: str
    root: str | None = None
    # Check both datasets against the LIFT schema at start-up (and new D_f episodes as they arrive).
    validate: bool = True


@dataclass
class LIFTTrainPipelineConfig(train_loop.BuiltInProcess, TrainPipelineConfig):
    online: OnlineDatasetConfig | None = None
    sampler: MixSamplerConfig = field(default_factory=MixSamplerConfig)

    def validate(self) -> None:
        super().validate()
        self._check_force_lr_scale()
        self._follow_world_size()
        if self.online is None:
            return
        if self.online.root is None:
            raise ValueError("--online.root is required: D_f must be a local dataset that the actor writes")
        if self.dataset.streaming:
            raise ValueError(
                "Streaming datasets cannot be mixed with a growing D_f; set --dataset.streaming=false"
            )
        if self.job.is_remote:
            raise ValueError("lift-train runs locally; remote HF jobs would run plain lerobot-train")

    def _follow_world_size(self) -> None:
        """A resumed DDP run takes the world it is launched on: LeRobot saves the resolved degree
        (``dp_replicate=2``) and refuses any other world size, so a checkpoint of 2 processes would not
        resume on 1. The global batch sequence continues either way (the sampler state counts batches)."""
        from lerobot.configs import world_size_from_env

        par = self.parallelism
        world = world_size_from_env()
        if self.resume and not par.is_sharded and par.dp_replicate not in (1, world):
            logger.warning(f"Resuming a checkpoint of {par.dp_replicate} DDP processes on {world}")
            par.dp_replicate = 1  # filled with the world size when the accelerator is made

    def _check_force_lr_scale(self) -> None:
        """``force_lr_scale`` lives in the optimiser's parameter groups: refuse where it would be ignored."""
        scale = getattr(self.policy, "force_lr_scale", 1.0)
        if scale != 1 and not self.use_policy_training_preset:
            raise ValueError(
                f"--policy.force_lr_scale={scale} needs the policy's optimiser groups; "
                "--use_policy_training_preset=false trains every parameter at one rate"
            )
        if not self.resume or self.checkpoint_path is None:
            return
        saved = Path(self.checkpoint_path) / "pretrained_model" / "config.json"
        if not saved.is_file():
            return  # LeRobot reports the missing checkpoint itself
        before = json.loads(saved.read_text()).get("force_lr_scale", 1.0)
        if hasattr(self.policy, "force_lr_scale") and before != scale:
            # The resumed optimiser keeps the checkpoint's groups and rates: a new value would be
            # recorded but not used (or, from or to 1, fail on the group count).
            raise ValueError(
                f"force_lr_scale cannot change on resume: {saved} has {before}, this run asks for {scale}. "
                "Resume without it, or start a new run from the checkpoint with --policy.path"
            )


class _OfflineView(torch.utils.data.Dataset):
    """D_v items with the mix's placeholders and ``source`` = 0 (the held-out eval split)."""

    def __init__(self, dataset, mixed: LIFTMixedDataset):
        self._dataset = dataset
        self._mixed = mixed

    def __len__(self) -> int:
        return len(self._dataset)

    def __getitem__(self, idx: int) -> dict:
        return self._mixed.as_offline_item(self._dataset[idx])

    def __getattr__(self, name: str) -> Any:
        # Only called for missing attributes; during unpickling _dataset is not there yet.
        if name.startswith("__") or "_dataset" not in self.__dict__:
            raise AttributeError(name)
        return getattr(self._dataset, name)


class LIFTTrainingHooks:
    """The five replacements described in the module docstring, installed with :meth:`installed`."""

    def __init__(self, cfg: LIFTTrainPipelineConfig):
        self.cfg = cfg
        self.dataset: LIFTMixedDataset | None = None
        self.sampler: MixSampler | None = None
        # Optimiser steps done, counting those before a resume (set by compute_sampler_state).
        self.steps = 0
        # (loop step, global batches consumed) where this run started: a resume on another number of
        # processes continues the global batch count, not step * num_processes.
        self._start = (0, 0)
        self._distributed = False
        self._orig: dict[str, Any] = {}

    # ----- Installation -------------------------------------------------------------------------------

    @contextlib.contextmanager
    def installed(self) -> Iterator["LIFTTrainingHooks"]:
        replacements = {"update_policy": self.update_policy, "make_pre_post_processors": self.make_processors}
        if self.cfg.online is not None:
            replacements.update(
                make_train_eval_datasets=self.make_train_eval_datasets,
                EpisodeAwareSampler=self.make_sampler,
                compute_sampler_state=self.compute_sampler_state,
                save_checkpoint=self.save_checkpoint,
            )
        try:
            with train_loop.hooked(replacements) as self._orig:
                yield self
        finally:
            if isinstance(self.sampler, AdaptiveMixSampler):
                self.sampler.close()

    def make_processors(self, *args: Any, **kwargs: Any):
        """LeRobot's processors; the mix's per-sample keys (``source``, ``has_force``, ...) carried through a
        non-LIFT policy's preprocessor too (LeRobot's converter drops them), for the per-source bookkeeping."""
        preprocessor, postprocessor = self._orig["make_pre_post_processors"](*args, **kwargs)
        if preprocessor.to_transition is batch_to_transition:
            preprocessor.to_transition = LIFTBatchToTransition(LIFT_BATCH_KEYS)
        return preprocessor, postprocessor

    # ----- Datasets -----------------------------------------------------------------------------------

    def make_train_eval_datasets(self, cfg: TrainPipelineConfig):
        # LeRobot's and datasets' errors about a damaged or incomplete local dataset name no file.
        check_local(cfg.dataset.root)
        check_local(self.cfg.online.root)
        offline, eval_dataset = self._orig["make_train_eval_datasets"](cfg)
        online_cfg = self.cfg.online
        online_meta = LeRobotDatasetMetadata(online_cfg.repo_id, root=online_cfg.root)
        transforms = (
            ImageTransforms(cfg.dataset.image_transforms) if cfg.dataset.image_transforms.enable else None
        )
        online = GrowingLeRobotDataset(
            online_cfg.repo_id,
            online_cfg.root,
            delta_timestamps=compat_datasets.resolve_delta_timestamps(
                cfg.trainable_config, online_meta, cfg.rename_map
            ),
            image_transforms=transforms,
            video_backend=cfg.dataset.video_backend,
            return_uint8=True,
            tolerance_s=cfg.tolerance_s,
            validate=online_cfg.validate,
        )
        self.dataset = LIFTMixedDataset(
            offline, online, use_imagenet_stats=cfg.dataset.use_imagenet_stats, validate=online_cfg.validate
        )
        logger.info(f"Mixed dataset: {self.dataset}")
        if eval_dataset is not None:
            eval_dataset = _OfflineView(eval_dataset, self.dataset)
        return self.dataset, eval_dataset

    def make_sampler(self, *args: Any, **kwargs: Any) -> MixSampler:
        """Stands in for the training ``EpisodeAwareSampler(...)``; takes the loop's seed and frame drops."""
        from accelerate.state import PartialState

        if "seed" not in kwargs:  # the eval split's frame filter, not the training order
            return self._orig["EpisodeAwareSampler"](*args, **kwargs)

        state = PartialState()
        distributed = state.num_processes > 1
        refresh_every = self.cfg.sampler.refresh_every
        online_episodes = None
        if distributed:
            # Ranks built their datasets one after the other: start from the D_f view of rank 0.
            from accelerate.utils import broadcast

            count = torch.tensor([self.dataset.online.num_episodes], device=state.device)
            online_episodes = int(broadcast(count).item())
        common = {
            "online_episodes": online_episodes,
            "seed": kwargs.get("seed", 0),
            "drop_n_first_frames": kwargs.get("drop_n_first_frames", 0),
            "drop_n_last_frames": kwargs.get("drop_n_last_frames", 0),
            "shuffle": kwargs.get("shuffle", True),
            # Several ranks must agree on D_f's size at every batch: update_policy polls for them.
            "refresh_every": None if distributed or refresh_every == 0 else refresh_every,
        }
        self.sampler = make_mix_sampler(self.cfg.sampler, self.dataset, self.cfg.batch_size, **common)
        self._distributed = distributed
        return self.sampler

    # ----- Checkpoints --------------------------------------------------------------------------------

    def save_checkpoint(self, *args: Any, **kwargs: Any) -> None:
        # Called on every rank; LeRobot writes from the main process, and so does this.
        original = self._orig["save_checkpoint"]
        original(*args, **kwargs)
        if not is_main_process():
            return
        bound = inspect.signature(original).bind(*args, **kwargs)
        bound.apply_defaults()
        checkpoint_dir = Path(bound.arguments["checkpoint_dir"])
        accelerator = bound.arguments["accelerator"]
        num_processes = accelerator.num_processes if accelerator is not None else 1
        state = self.sampler.state_dict(
            consumed_batches=self.consumed(int(bound.arguments["step"]), num_processes)
        )
        fsutil.write_json_beside(checkpoint_dir / TRAINING_STATE_DIR / SAMPLER_STATE_FILE, state)

    def compute_sampler_state(self, step: int, num_frames: int, batch_size: int, num_processes: int) -> dict:
        self.steps = step
        path = Path(self.cfg.checkpoint_path) / TRAINING_STATE_DIR / SAMPLER_STATE_FILE
        if path.is_file():
            state = json.loads(path.read_text())
        else:
            logger.warning(f"{path} not found: resuming the data order approximately")
            state = self._approximate_state(step * num_processes)
        self._start = (step, int(state["next_batch"]))
        # lerobot-train logs these two.
        state["epoch"], state["start_index"] = divmod(
            int(state["offline_cursor"]), self.sampler.offline_frames
        )
        return state

    def consumed(self, step: int, num_processes: int) -> int:
        """Global batches trained on before loop step ``step`` (every step takes one per process)."""
        start_step, start_batches = self._start
        return start_batches + (step - start_step) * num_processes

    def _approximate_state(self, consumed: int) -> dict:
        sampler = self.sampler
        if isinstance(sampler, SymmetricMixSampler):
            online = sum(sampler.online_count(g) for g in range(consumed))
        else:
            online = round(consumed * sampler.batch_size * sampler.initial_w_on)
        state = sampler.state_dict()
        state.update(next_batch=consumed, offline_cursor=consumed * sampler.batch_size - online, inflight=[])
        return state

    # ----- Per step -----------------------------------------------------------------------------------

    def update_policy(
        self, train_metrics, policy, batch, optimizer, grad_clip_norm, accelerator, *args, **kwargs
    ):
        train_metrics, output_dict = self._orig["update_policy"](
            train_metrics, policy, batch, optimizer, grad_clip_norm, accelerator, *args, **kwargs
        )
        if self.sampler is not None:
            self._after_step(train_metrics, batch, output_dict or {}, accelerator)
        self.steps += 1
        return train_metrics, output_dict

    def _after_step(self, train_metrics, batch: dict, output: dict, accelerator) -> None:
        source = batch.get(SOURCE)
        n_on = int((source == SOURCE_ONLINE).sum()) if source is not None else 0
        n_total = int(source.numel()) if source is not None else 0

        # Per-source losses: the batch-size-weighted mean over ranks, identical on every rank, so that
        # every rank's sampler computes the same w_on and draws the same global sequence.
        losses = torch.zeros(4, dtype=torch.float64)
        for i, (key, n) in enumerate(((LOSS_OFFLINE, n_total - n_on), (LOSS_ONLINE, n_on))):
            if key in output and n > 0:
                losses[2 * i] = float(output[key]) * n
                losses[2 * i + 1] = n
        if accelerator.num_processes > 1:
            losses = accelerator.reduce(losses.to(accelerator.device), reduction="sum").cpu()
        reduced = {}
        for i, key in enumerate(SOURCE_LOSS_KEYS):
            if losses[2 * i + 1] > 0:
                reduced[key] = float(losses[2 * i] / losses[2 * i + 1])
        if reduced:
            feedback.publish_source_losses(reduced)

        refresh_every = self.cfg.sampler.refresh_every
        if self._distributed and refresh_every and self.steps % refresh_every == 0:
            from accelerate.utils import broadcast

            committed = torch.tensor([self.dataset.online.committed_episodes()], device=accelerator.device)
            self.sampler.refresh(max_episodes=int(broadcast(committed).item()))

        # The w_on this batch was drawn with (its batch index on this rank, as BatchSamplerShard assigns).
        consumed = self.consumed(self.steps, accelerator.num_processes) + accelerator.process_index
        record = self.sampler.batch_record(consumed)
        metrics = {
            "frac_online": n_on / n_total if n_total else 0.0,
            "w_on": record.w_on if record is not None else self.sampler.current_w_on(),
            "online_episodes": float(self.sampler.online_episodes),
            "online_frames": float(self.sampler.online_frames),
        }
        train_metrics.update_metrics(metrics)
        if self.cfg.sampler.trace_path and source is not None:
            entry = {
                "step": self.steps + 1,
                "batch": consumed,  # its index in the one global sequence
                SOURCE: source.tolist(),
                "index": batch["index"].tolist() if "index" in batch else None,
                "loss": float(train_metrics.metrics["loss"].val),  # this rank's
                "rank_losses": {k: float(output[k]) for k in (LOSS_OFFLINE, LOSS_ONLINE) if k in output},
                **metrics,
                **reduced,
            }
            with open(rank_trace_path(self.cfg.sampler.trace_path, accelerator.process_index), "a") as f:
                f.write(json.dumps(entry) + "\n")


def rank_trace_path(path: str | Path, rank: int) -> Path:
    """Where rank ``rank`` writes its ``--sampler.trace_path`` lines: the path itself on rank 0,
    ``<stem>.rank<r><suffix>`` on the others."""
    path = Path(path)
    return path if rank == 0 else path.with_name(f"{path.stem}.rank{rank}{path.suffix}")


def run(cfg: LIFTTrainPipelineConfig) -> None:
    """Train with ``cfg`` (LeRobot's loop, LIFT hooks installed)."""
    with LIFTTrainingHooks(cfg).installed():
        train_loop.run(cfg)


__all__ = ["LIFTTrainPipelineConfig", "LIFTTrainingHooks", "OnlineDatasetConfig", "run"]
