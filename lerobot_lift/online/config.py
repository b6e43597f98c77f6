"""The online DAgger run's configuration (one JSON file for ``lift-dagger``, the actor and the learner)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from lerobot_lift.online.corrector import CorrectorConfig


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
    sampler: str = "symmetric"  # "symmetric" (1:1, RLPD) or "adaptive" (SOP)
    online_ratio: float = 0.5
    num_workers: int = 0
    seed: int = 0
    # LeRobot's trackio run tracking (on by default in lerobot-train; off here unless asked for).
    trackio: bool = False
    # Any further lerobot-train / lift-train options, e.g. ["--policy.optimizer_lr=1e-4"].
    extra_args: list[str] = field(default_factory=list)
    # Multi-GPU: run the learner under `accelerate launch` with these arguments (e.g. ["--num_processes=8"]).
    accelerate_args: list[str] | None = None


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


MODES = ("online", "offline")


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
    env: dict[str, Any] = field(default_factory=dict)  # LiftEnv kwargs, e.g. {"image_size": 64}
    policy_overrides: dict[str, Any] = field(default_factory=dict)  # e.g. {"force_mode": "none"}
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    device: str = "cpu"
    # Torch CPU threads per process. Actor and learner share the machine: oversubscribed OpenMP threads
    # slow small matmuls by an order of magnitude, so each gets half the cores by default.
    torch_threads: int | None = None

    def threads(self) -> int:
        import os

        return self.torch_threads or max(1, (os.cpu_count() or 2) // 2)

    # ----- paths ----------------------------------------------------------------------------------------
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

    # ----- io -------------------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DAggerConfig:
        d = dict(d)
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"Unknown DAgger config keys {sorted(unknown)}; expected {sorted(known)}")
        d["offline"] = DatasetRef(**d["offline"])
        if d.get("offline_force_data") is not None:
            d["offline_force_data"] = DatasetRef(**d["offline_force_data"])
        d["learner"] = LearnerConfig(**d.get("learner", {}))
        actor = dict(d.get("actor", {}))
        actor["corrector"] = CorrectorConfig(**actor.get("corrector", {}))
        d["actor"] = ActorConfig(**actor)
        cfg = cls(**d)
        if cfg.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {cfg.mode!r}")
        if cfg.mode == "online" and cfg.offline_force_data is not None:
            raise ValueError("offline_force_data is for mode='offline'; an online run grows its own D_f")
        if cfg.learner.sampler not in ("symmetric", "adaptive"):
            raise ValueError(
                f"learner.sampler must be 'symmetric' or 'adaptive', got {cfg.learner.sampler!r}"
            )
        return cfg

    @classmethod
    def load(cls, path: str | Path, **overrides: Any) -> DAggerConfig:
        data = json.loads(Path(path).read_text())
        data.update(overrides)
        return cls.from_dict(data)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))
