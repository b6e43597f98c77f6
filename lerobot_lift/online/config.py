"""The online DAgger run's configuration: one draccus dataclass for ``lift-dagger``, the actor and the learner.

A run config is a JSON file (the presets in ``configs/dagger/``) parsed by draccus, as LeRobot parses its
own configs; overrides are draccus arguments (``lift-dagger --set learner.steps=80`` is
``--learner.steps=80``; a value may be JSON, e.g. ``--set 'offline={"repo_id": "local/dv"}'``). The
learner's sampler is the data layer's :class:`~lerobot_lift.data.samplers.MixSamplerConfig`, embedded as
``learner.sampler``; the learner builds its ``lift-train`` config from this one in process
(:func:`lerobot_lift.online.learner.train_config`).
"""

# No `from __future__ import annotations`: draccus reads these dataclasses' field types at run time.

import argparse
import dataclasses
import json
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import draccus
from draccus.utils import DraccusException
from lerobot.configs import PeftConfig

from lerobot_lift.data.fsutil import write_text_beside
from lerobot_lift.data.samplers import MixSamplerConfig
from lerobot_lift.online.corrector import CorrectorConfig
from lerobot_lift.sim.layout import MAX_IMAGE_SIZE, MIN_IMAGE_SIZE

MODES = ("online", "offline")


class DAggerConfigError(ValueError):
    """A run config (file or ``--set`` override) that ``lift-dagger`` cannot run; the message names the field."""


UNRECOGNIZED = "unrecognized arguments: "  # draccus's (argparse's) message for an option it has no field for


def unknown_key(config: type, key: str) -> str | None:
    """Why the dataclass ``config`` has no field ``key`` (dotted): the first part that is no field, with the
    fields there are, or the field that takes no subkeys (a dict or a value: set it whole). None: it has."""
    owner: Any = config
    parts = key.split(".")
    for depth, part in enumerate(parts):
        where = ".".join(parts[:depth]) or "the run config"
        if not dataclasses.is_dataclass(owner):
            return f"{where} takes no subkeys (set it whole, a dict as JSON: --set '{where}={{...}}')"
        fields = {f.name: f.type for f in dataclasses.fields(owner)}
        if part not in fields:
            return f"{where} has no field {part!r} (its fields: {', '.join(fields)})"
        # An optional section (`X | None`) has X's fields.
        kinds = [t for t in typing.get_args(fields[part]) if dataclasses.is_dataclass(t)]
        owner = kinds[0] if kinds else fields[part]
    return None


def _positive(owner: str, name: str, value: Any, optional: bool = False) -> None:
    if optional and value is None:
        return
    # bool is an int to Python, never a count here.
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        allowed = "a positive int or null" if optional else "a positive int"
        where = f"{owner}.{name}" if owner else name
        raise DAggerConfigError(f"{where} must be {allowed}, got {value!r}")


@dataclass
class DatasetRef:
    repo_id: str
    root: str | None = None


@dataclass
class LearnerConfig:
    steps: int = 2000  # learner optimiser steps in total (across restarts)
    batch_size: int = 16
    push_every: int = 100  # publish a checkpoint to the actor every N steps (the paper's 100)
    keep_checkpoints: int = 5  # published checkpoints kept in the channel (0: all, e.g. to score each later)
    # How batches mix D_v and D_f: "symmetric" (1:1, RLPD) or "adaptive" (SOP), and their parameters.
    sampler: MixSamplerConfig = field(default_factory=MixSamplerConfig)
    num_workers: int = 0
    seed: int = 0
    # LeRobot's trackio run tracking (on by default in lerobot-train; off here unless asked for).
    trackio: bool = False
    # Policy config fields the learner trains with, over the run's `policy_overrides`, e.g.
    # {"optimizer_lr": 1e-4}. The actor does not apply them.
    policy_overrides: dict[str, Any] = field(default_factory=dict)
    # LeRobot's PEFT for the learner (lerobot-train's --peft.*), e.g. {"r": 16}; None: full fine-tuning.
    peft: PeftConfig | None = None
    # Multi-GPU: run the learner under `accelerate launch` with these arguments (e.g. ["--num_processes=8"]).
    accelerate_args: list[str] | None = None
    # lift-dagger restarts a learner that exits with an error this many times (it resumes from its last
    # checkpoint) before it stops the run; the actor keeps running meanwhile.
    max_restarts: int = 3

    def __post_init__(self) -> None:
        # push_every = 0 would never publish a checkpoint (LeRobot's save_freq), so the actor never learns.
        for name in ("steps", "batch_size", "push_every"):
            _positive("learner", name, getattr(self, name))
        if isinstance(self.keep_checkpoints, bool) or not (
            isinstance(self.keep_checkpoints, int) and self.keep_checkpoints >= 0
        ):
            raise DAggerConfigError(
                f"learner.keep_checkpoints must be an int >= 0 (0: keep all), got {self.keep_checkpoints!r}"
            )
        if isinstance(self.max_restarts, bool) or not (
            isinstance(self.max_restarts, int) and self.max_restarts >= 0
        ):
            raise DAggerConfigError(f"learner.max_restarts must be an int >= 0, got {self.max_restarts!r}")


@dataclass
class ActorConfig:
    max_rollouts: int | None = None
    max_online_samples: int | None = 2000  # the online sample budget (D_f frames)
    seed: int = 1000
    max_steps: int | None = None  # per rollout; None: the task's 2-minute limit
    first_checkpoint_timeout_s: float = 0.0
    # DAgger rounds: after this many samples with one checkpoint, wait for the next push. None: free-running.
    samples_per_checkpoint: int | None = None
    corrector: CorrectorConfig = field(default_factory=CorrectorConfig)
    # Every K-th rollout saved as a PNG strip (front view over the wrench) in <workdir>/actor/films. None: off.
    film_every: int | None = None
    # Each rollout's record to trackio, LeRobot's tracker (the learner's own: learner.trackio).
    trackio: bool = False

    def __post_init__(self) -> None:
        for name in (
            "max_rollouts",
            "max_online_samples",
            "max_steps",
            "samples_per_checkpoint",
            "film_every",
        ):
            _positive("actor", name, getattr(self, name), optional=True)
        if not self.first_checkpoint_timeout_s >= 0:
            raise DAggerConfigError(
                f"actor.first_checkpoint_timeout_s must be >= 0, got {self.first_checkpoint_timeout_s!r}"
            )


@dataclass
class EvaluationConfig:
    """``lift-dagger``'s periodic evaluation (:mod:`lerobot_lift.online.progress`): the initial policy,
    then the newest checkpoint every ``every`` learner steps, ``rollouts`` rollouts each, no corrector."""

    every: int = 0  # learner steps between scored checkpoints; 0: off
    rollouts: int = 5
    max_steps: int | None = None  # per rollout; None: actor.max_steps

    def __post_init__(self) -> None:
        if isinstance(self.every, bool) or not (isinstance(self.every, int) and self.every >= 0):
            raise DAggerConfigError(f"evaluation.every must be an int >= 0 (0: off), got {self.every!r}")
        _positive("evaluation", "rollouts", self.rollouts)
        _positive("evaluation", "max_steps", self.max_steps, optional=True)


@dataclass
class DAggerConfig:
    """One post-training run. ``mode="online"``: actor + learner DAgger on D_v + the growing D_f.
    ``mode="offline"``: the learner only, on D_v plus ``offline_force_data`` if given (a fixed force
    dataset, e.g. expert demos of the online sample budget), for the paper's offline baselines."""

    name: str
    task: str
    workdir: str
    offline: DatasetRef  # D_v
    initial_policy: str  # the stage-one checkpoint (pretrained_model directory)
    mode: str = "online"
    offline_force_data: DatasetRef | None = None
    online_repo_id: str = "local/lift_online"  # D_f lives in <workdir>/online
    env: dict[str, Any] = field(default_factory=dict)  # LIFTEnv kwargs, e.g. {"image_size": 64}
    # Policy config overrides for the actor's and the learner's policy, e.g. {"force_mode": "none"}.
    policy_overrides: dict[str, Any] = field(default_factory=dict)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    device: str = "cpu"
    # Torch CPU threads of each process (actor, learner, lift-dagger's evaluation). Unset: lift-dagger
    # divides its own count (lerobot_lift.threads: $OMP_NUM_THREADS, else the free cores) among them, as
    # oversubscribed OpenMP threads slow small matmuls by an order of magnitude.
    torch_threads: int | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.mode == "online" and self.offline_force_data is not None:
            raise ValueError("offline_force_data is for mode='offline'; an online run grows its own D_f")
        _positive("", "torch_threads", self.torch_threads, optional=True)
        self.image_hw()  # checked here, not first in a subprocess

    def image_hw(self) -> tuple[int, int]:
        """The camera size of the run's env (``env.image_size``: an int or ``[height, width]``; default 64)."""
        size = self.env.get("image_size", 64)
        hw = [size, size] if isinstance(size, int) and not isinstance(size, bool) else size
        if not (
            isinstance(hw, (list, tuple))
            and len(hw) == 2
            and all(
                isinstance(v, int) and not isinstance(v, bool) and MIN_IMAGE_SIZE <= v <= MAX_IMAGE_SIZE
                for v in hw
            )
        ):
            raise DAggerConfigError(
                f"env.image_size must be an int or [height, width] between {MIN_IMAGE_SIZE} and "
                f"{MAX_IMAGE_SIZE}, got {size!r}"
            )
        return int(hw[0]), int(hw[1])

    def square_image_size(self) -> int:
        """``env.image_size`` as one side, for what records square images (lift-collect, the tiny policy)."""
        height, width = self.image_hw()
        if height != width:
            raise DAggerConfigError(
                f"env.image_size is {height}x{width}; lift-collect and the tiny policy record square images"
            )
        return height

    # ----- paths --------------------------------------------------------------------------------------
    @property
    def root(self) -> Path:
        return Path(self.workdir)

    @property
    def online_root(self) -> Path:
        return self.root / "online"

    def second_dataset(self) -> DatasetRef | None:
        """What the learner mixes with D_v: the growing D_f online, the fixed force data offline."""
        if self.mode == "online":
            return DatasetRef(self.online_repo_id, str(self.online_root))
        return self.offline_force_data

    @property
    def channel_root(self) -> Path:
        return self.root / "checkpoints"

    @property
    def learner_dir(self) -> Path:
        return self.root / "learner"

    @property
    def actor_dir(self) -> Path:
        return self.root / "actor"

    @property
    def learner_trace(self) -> Path:
        return self.root / "learner_trace.jsonl"

    # ----- io -----------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path, overrides: Sequence[str] = ()) -> "DAggerConfig":
        """Parse a run config file; ``overrides`` are ``key.subkey=value`` strings (``lift-dagger --set``),
        draccus's ``--key.subkey=value`` arguments. A key that is no field is refused by name."""
        try:
            with draccus.config_type("json"):
                # exit_on_error=False: draccus raises instead of printing its whole usage and exiting.
                return draccus.parse(
                    cls, str(path), args=[f"--{item}" for item in overrides], exit_on_error=False
                )
        except DraccusException as e:
            if str(e).startswith(UNRECOGNIZED):
                reasons = {item: unknown_key(cls, item.partition("=")[0]) for item in overrides}
                named = "; ".join(f"--set {item}: {why}" for item, why in reasons.items() if why)
                raise DAggerConfigError(f"Invalid run config {path}: {named or e}") from e
            # draccus reports a failed check as "Couldn't instantiate class ..."; the check is its cause.
            cause = e.__cause__ if isinstance(e.__cause__, (TypeError, ValueError)) else e
            raise DAggerConfigError(f"Invalid run config {path}: {cause}") from e
        except argparse.ArgumentError as e:  # e.g. "--set learner.steps" with no value
            raise DAggerConfigError(f"Invalid run config {path}: {e} (--set KEY=VALUE)") from e
        except OSError as e:
            raise DAggerConfigError(f"Cannot read the run config {path}: {e}") from e

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "DAggerConfig":
        return draccus.decode(cls, data)

    def to_dict(self) -> dict[str, Any]:
        return draccus.encode(self)

    def save(self, path: str | Path) -> None:
        write_text_beside(Path(path), json.dumps(self.to_dict(), indent=2))

    # ----- inputs -------------------------------------------------------------------------------------
    def missing_inputs(self, resumes: bool = False) -> list[str]:
        """One line per input the run needs and does not find: D_v, the offline force data, the stage-one
        policy (not needed when the learner ``resumes`` its own checkpoint). Each line names the path and
        the command that makes it. Hub ids (``org/name``, no local root) are left to the processes."""
        height, width = self.image_hw()
        # lift-collect records square images; for another shape the hint says so after the command.
        square = (
            "" if height == width else f" (lift-collect records squares; env.image_size is {height}x{width})"
        )
        lines = []
        for field_name, ref in (("offline", self.offline), ("offline_force_data", self.offline_force_data)):
            if ref is None or ref.root is None or (Path(ref.root) / "meta" / "info.json").is_file():
                continue
            extra = field_name == "offline_force_data"
            embodiment = force_data_embodiment(self) if extra else "handheld"
            seed = " --seed=1000" if extra else ""  # other episodes than D_v's (seeds 0..)
            lines.append(
                f"{field_name}.root {ref.root} holds no dataset (no meta/info.json); make it with: "
                f"lift-collect --task={self.task} --embodiment={embodiment} --num_episodes=40{seed} "
                f"--image_size={height} --use_videos=false --root={ref.root} --repo_id={ref.repo_id}{square}"
            )
        if not resumes and not _is_hub_id(self.initial_policy):
            policy = Path(self.initial_policy)
            if not (policy / "config.json").is_file():
                # LeRobot writes <output_dir>/checkpoints/last/pretrained_model.
                out = policy.parents[2] if policy.parts[-3:-1] == ("checkpoints", "last") else "<dir>"
                lines.append(
                    f"initial_policy {policy} holds no policy (no config.json); make it with: lift-train "
                    "--policy.type=lift --config_path=configs/policy/lift_tiny.json "
                    f"--policy.image_resolution=[{height},{width}] --dataset.repo_id={self.offline.repo_id} "
                    f"--dataset.root={self.offline.root} --output_dir={out}"
                )
        return lines


def force_data_embodiment(cfg: DAggerConfig) -> str:
    """The sim embodiment of an offline run's extra data, as the presets pair them: robot demonstrations
    (with force) for a force-reading LIFT, more handheld data for a force-blind one (pi0.5's baseline)."""
    return "handheld" if cfg.policy_overrides.get("force_mode") == "none" else "robot"


def _is_hub_id(name: str) -> bool:
    """``org/name`` that is not a local path: LeRobot resolves it on the hub."""
    return name.count("/") == 1 and not name.startswith((".", "/", "~")) and not Path(name).exists()
