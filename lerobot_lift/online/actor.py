"""The DAgger actor: rollouts with the latest checkpoint, corrections, and D_f recording.

Per rollout:
1. between rollouts (never during one), the newest *verified* checkpoint of the channel replaces the
   running policy; a corrupt or partial one is skipped and the previous policy keeps running;
2. the policy acts with reactive inference; the corrector may take over at any step (stall, safety
   wrench, deviation from its plan) and hand control back;
3. only the corrector's frames are recorded: each contiguous intervention segment becomes one D_f episode
   (``intervention`` = 1, ``has_force`` = 1), saved atomically when control is handed back or the rollout
   ends, with the rollout index, the segment index and the rollout's end reason in the episode info;
4. one line per finished rollout goes to ``rollouts.jsonl`` (reason, score, interventions, checkpoint).

Restarting after a kill resumes at the rollout after the last one that left any trace (a saved segment
or a log line): nothing saved is lost or repeated, and the online sample count is D_f's frame count.
"""

from __future__ import annotations

import copy
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_lift.data.frames import dataset_frame, policy_batch
from lerobot_lift.online.checkpoints import CheckpointChannel, PublishedCheckpoint
from lerobot_lift.online.corrector import Corrector

logger = logging.getLogger(__name__)

ROLLOUT_LOG = "rollouts.jsonl"


@dataclass
class PolicyBundle:
    """A loaded policy with its processors, and the checkpoint step it came from."""

    policy: Any
    preprocessor: Any
    postprocessor: Any
    step: int
    source: str
    saved_config: Any = None  # the checkpoint's own config, before overrides: how its weights load

    @classmethod
    def load(
        cls, path: str | Path, step: int, device: str = "cpu", overrides: dict | None = None
    ) -> PolicyBundle:
        from lerobot.configs import PreTrainedConfig
        from lerobot.policies.factory import has_peft_adapter_config, make_pre_post_processors

        from lerobot_lift import LIFTPolicy

        config = PreTrainedConfig.from_pretrained(path)
        saved = copy.deepcopy(config)
        for key, value in (overrides or {}).items():
            setattr(config, key, value)
        config.device = device
        if has_peft_adapter_config(str(path)):  # a PEFT learner's: its base model, then the adapter
            from peft import PeftConfig, PeftModel

            peft_config = PeftConfig.from_pretrained(str(path))
            base = LIFTPolicy.from_pretrained(peft_config.base_model_name_or_path, config=config)
            policy = PeftModel.from_pretrained(base, str(path), config=peft_config)
        else:
            policy = LIFTPolicy.from_pretrained(path, config=config)
        pre, post = make_pre_post_processors(
            policy.config,
            pretrained_path=str(path),
            preprocessor_overrides={"device_processor": {"device": device}},
        )
        return cls(policy, pre, post, step, str(path), saved)

    def swap_weights(self, path: str | Path, step: int) -> PolicyBundle | None:
        """This bundle running checkpoint ``path``'s weights, copied in place; None if it cannot be.

        A learner's checkpoints share one config and one set of normaliser stats, so between them only
        ``model.safetensors`` changes: copying the weights into the running policy skips rebuilding the
        model, the config parse and the processors (about 6x faster at the tiny size). Any other file
        differing from the running checkpoint's means a whole ``load``. The weights load by the same
        rule as ``from_pretrained`` (``grafting.load_weights``), which checks every name and shape
        before copying, so a file that does not fit raises and leaves the running weights untouched.
        """
        from safetensors.torch import load_file

        from lerobot_lift.policy.grafting import SAFETENSORS_FILE, load_weights

        new = Path(path)
        if self.saved_config is None or not _same_except_weights(new, Path(self.source)):
            return None
        with torch.no_grad():
            load_weights(self.policy, self.saved_config, load_file(str(new / SAFETENSORS_FILE)))
        self.policy.reset()
        return PolicyBundle(
            self.policy, self.preprocessor, self.postprocessor, step, str(new), self.saved_config
        )

    @torch.no_grad()
    def act(self, observation: dict, task: str) -> np.ndarray:
        batch = self.preprocessor(policy_batch(observation, task))
        action = self.postprocessor(self.policy.select_action(batch))
        return action[0].cpu().numpy().astype(np.float32)


def _same_except_weights(new: Path, old: Path) -> bool:
    """Whether two checkpoint directories hold the same config and processor files.

    Folders count too: since LeRobot 0.7 the tokenizer step saves its tokenizer in ``tokenizer/``.
    """
    from lerobot.configs.train import TRAIN_CONFIG_NAME

    from lerobot_lift.policy.grafting import SAFETENSORS_FILE

    def files(root: Path) -> set[Path]:
        found = {p.relative_to(root) for p in root.rglob("*") if p.is_file()}
        return found - {Path(SAFETENSORS_FILE), Path(TRAIN_CONFIG_NAME)}

    try:  # the old directory may have been pruned from the channel meanwhile
        names = files(new)
        return names == files(old) and all((old / n).read_bytes() == (new / n).read_bytes() for n in names)
    except OSError:
        return False


@dataclass
class ActorSettings:
    max_rollouts: int | None = None  # stop after this many rollouts in total (across restarts)
    max_online_samples: int | None = None  # ... or once D_f holds this many frames
    seed: int = 0  # rollout r resets the env with seed + r
    max_steps: int | None = None  # per rollout; None: the env's own limit
    first_checkpoint_timeout_s: float = 0.0  # wait this long for the learner's first push (0: use initial)
    # DAgger rounds: once this many samples were collected with one policy version, wait (up to
    # round_timeout_s) for a newer one before the next rollout. None: free-running actor.
    samples_per_checkpoint: int | None = None
    round_timeout_s: float = 600.0
    device: str = "cpu"
    policy_overrides: dict = field(default_factory=dict)  # config overrides when loading checkpoints


class Actor:
    def __init__(
        self,
        env,
        corrector: Corrector,
        recorder,
        channel: CheckpointChannel,
        workdir: str | Path,
        initial_policy: str | Path | None,
        settings: ActorSettings | None = None,
        on_rollout: Callable[[dict], None] | None = None,
    ):
        self.env = env
        self.corrector = corrector
        self.recorder = recorder
        self.channel = channel
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.initial_policy = initial_policy
        self.settings = settings or ActorSettings()
        self.on_rollout = on_rollout
        self.bundle: PolicyBundle | None = None
        self.rejected: set[int] = set()
        self.task = env.unwrapped.task_description
        self._repair_log()
        self.next_rollout = self._resume_index()
        self.time_waiting_s = 0.0  # for the first checkpoint
        self.time_round_wait_s = 0.0  # for a newer checkpoint at the end of a DAgger round (by design)
        self.time_loading_s = 0.0
        self.time_rolling_s = 0.0
        self._samples_at_load = self.online_samples()
        self._session_start = (time.time(), self.online_samples())
        self.loads = 0

    # ----- bookkeeping ------------------------------------------------------------------------------
    @property
    def log_path(self) -> Path:
        return self.workdir / ROLLOUT_LOG

    def _logged(self) -> list[dict]:
        if not self.log_path.exists():
            return []
        lines = []
        for line in self.log_path.read_text().splitlines():
            try:
                lines.append(json.loads(line))
            except json.JSONDecodeError:  # a line cut by a kill: that rollout never finished
                continue
        return lines

    def _repair_log(self) -> None:
        """Drop a last line cut by a kill, so that the next record starts on a line of its own."""
        if self.log_path.exists():
            text = self.log_path.read_text()
            if text and not text.endswith("\n"):
                self.log_path.write_text(text[: text.rfind("\n") + 1])

    def _resume_index(self) -> int:
        from lerobot_lift.data.recorder import episode_info

        last = max((r["rollout"] for r in self._logged()), default=-1)
        meta = self.recorder.meta
        for ep in range(meta.total_episodes):
            last = max(last, int(episode_info(meta, ep).get("rollout", -1)))
        return last + 1

    def online_samples(self) -> int:
        return int(self.recorder.meta.total_frames)

    def _append_log(self, record: dict) -> None:
        with open(self.log_path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())

    # ----- policy swap --------------------------------------------------------------------------------
    def maybe_swap_policy(self) -> None:
        """Between rollouts: load the channel's newest valid checkpoint if it is newer than ours."""
        start = time.perf_counter()
        ckpt = self.channel.latest()
        if self.bundle is None and ckpt is None and self.settings.first_checkpoint_timeout_s > 0:
            deadline = time.time() + self.settings.first_checkpoint_timeout_s
            while ckpt is None and time.time() < deadline:
                time.sleep(0.5)
                ckpt = self.channel.latest()
            self.time_waiting_s += time.perf_counter() - start
        round_size = self.settings.samples_per_checkpoint
        if (
            self.bundle is not None
            and round_size
            and self.online_samples() - self._samples_at_load >= round_size
        ):
            ckpt = self._wait_for_newer(ckpt)
        if (
            ckpt is not None
            and (self.bundle is None or ckpt.step > self.bundle.step)
            and ckpt.step not in self.rejected
        ):
            self._load(ckpt)
        if self.bundle is None:
            if self.initial_policy is None:
                raise RuntimeError("No checkpoint published yet and no initial policy given")
            self.bundle = self._timed_load(self.initial_policy, step=0)

    def _wait_for_newer(self, ckpt: PublishedCheckpoint | None) -> PublishedCheckpoint | None:
        start = time.perf_counter()
        deadline = time.time() + self.settings.round_timeout_s
        while (
            ckpt is None or ckpt.step <= self.bundle.step or ckpt.step in self.rejected
        ) and time.time() < deadline:
            time.sleep(0.2)
            ckpt = self.channel.latest()
        self.time_round_wait_s += time.perf_counter() - start
        return ckpt

    def _timed_load(self, path, step: int) -> PolicyBundle:
        start = time.perf_counter()
        self.loads += 1
        try:
            swapped = None if self.bundle is None else self.bundle.swap_weights(path, step)
            if swapped is not None:
                return swapped
            return PolicyBundle.load(path, step, self.settings.device, self.settings.policy_overrides)
        finally:
            self.time_loading_s += time.perf_counter() - start

    def _load(self, ckpt: PublishedCheckpoint) -> None:
        try:
            self.bundle = self._timed_load(ckpt.path, ckpt.step)
            self._samples_at_load = self.online_samples()
            logger.info("actor: running checkpoint step %d", ckpt.step)
        except Exception as e:  # verified files that still fail to load: keep the running policy
            self.rejected.add(ckpt.step)
            logger.warning(
                "actor: checkpoint step %d failed to load (%s); keeping step %s",
                ckpt.step,
                e,
                None if self.bundle is None else self.bundle.step,
            )

    # ----- rollouts -------------------------------------------------------------------------------------
    def done(self) -> bool:
        s = self.settings
        return (s.max_rollouts is not None and self.next_rollout >= s.max_rollouts) or (
            s.max_online_samples is not None and self.online_samples() >= s.max_online_samples
        )

    def run(self) -> None:
        while not self.done():
            self.maybe_swap_policy()
            self.rollout()

    def rollout(self) -> dict:
        index = self.next_rollout
        start = time.perf_counter()
        bundle = self.bundle
        bundle.policy.reset()
        self.corrector.reset()
        obs, info = self.env.reset(seed=self.settings.seed + index)
        info = {"score": 0.0, **info}
        segments: list[int] = []
        in_segment = False
        triggers: list[str] = []
        interventions = steps = 0
        reason = "max_steps"
        limit = self.settings.max_steps
        while limit is None or steps < limit:
            policy_action = bundle.act(obs, self.task)
            decision = self.corrector.step(self.env, obs, policy_action, info)
            if decision.take_over:
                if decision.trigger:
                    triggers.append(decision.trigger)
                self.recorder.add_frame(
                    dataset_frame(obs, decision.action, self.task, has_force=True, intervention=True)
                )
                in_segment = True
                interventions += 1
                action = decision.action
            else:
                if in_segment:  # handed back: the segment is complete, and the policy starts a new chunk
                    segments.append(self._save_segment(index, len(segments), reason="handback"))
                    in_segment = False
                    bundle.policy.reset()
                action = policy_action
            obs, _, terminated, truncated, info = self.env.step(action)
            steps += 1
            if terminated or truncated:
                reason = info.get("reason", "terminated" if terminated else "truncated")
                break
        if in_segment:
            segments.append(self._save_segment(index, len(segments), reason=reason))
        record = {
            "rollout": index,
            "checkpoint_step": bundle.step,
            "reason": reason,
            "score": float(info.get("score", 0.0)),
            "is_success": bool(info.get("is_success", False)),
            "steps": steps,
            "interventions": interventions,
            "triggers": triggers,
            "episodes": segments,
            "online_samples": self.online_samples(),
            "duration_s": time.perf_counter() - start,
            "time": time.time(),
        }
        self._append_log(record)
        self.time_rolling_s += record["duration_s"]
        self.next_rollout = index + 1
        if self.on_rollout is not None:
            self.on_rollout(record)
        return record

    def _save_segment(self, rollout: int, segment: int, reason: str) -> int:
        return self.recorder.save_episode({"rollout": rollout, "segment": segment, "reason": reason})

    def timing(self) -> dict[str, float]:
        """Where the actor's time went. ``waiting_fraction``: loading checkpoints and waiting for the first
        push, over all but the deliberate end-of-round waits (reported apart, as ``round_wait_s``)."""
        total = self.time_rolling_s + self.time_loading_s + self.time_waiting_s
        return {
            "rolling_s": self.time_rolling_s,
            "loading_s": self.time_loading_s,
            "waiting_s": self.time_waiting_s,
            "round_wait_s": self.time_round_wait_s,
            "waiting_fraction": (self.time_loading_s + self.time_waiting_s) / total if total else 0.0,
            "mean_rollout_s": self.time_rolling_s / max(1, len(self._logged())),
            "mean_load_s": self.time_loading_s / max(1, self.loads),
            "online_samples_per_minute": (self.online_samples() - self._session_start[1])
            / max(1e-9, (time.time() - self._session_start[0]) / 60),
        }


def build_actor(cfg) -> Actor:
    """The sim actor of a :class:`~lerobot_lift.online.config.DAggerConfig`."""
    from lerobot_lift.data.recorder import ForceEpisodeRecorder
    from lerobot_lift.online.corrector import ScriptedCorrector
    from lerobot_lift.sim import make_env
    from lerobot_lift.sim.experts import make_expert

    env_kwargs = dict(cfg.env)
    if cfg.actor.max_steps is not None:
        env_kwargs["max_episode_steps"] = cfg.actor.max_steps
    env = make_env(cfg.task, **env_kwargs)
    corrector = ScriptedCorrector(
        make_expert(env), cfg.actor.corrector, safety_threshold=env.unwrapped.safety_wrench_threshold
    )
    settings = ActorSettings(
        max_rollouts=cfg.actor.max_rollouts,
        max_online_samples=cfg.actor.max_online_samples,
        seed=cfg.actor.seed,
        first_checkpoint_timeout_s=cfg.actor.first_checkpoint_timeout_s,
        samples_per_checkpoint=cfg.actor.samples_per_checkpoint,
        device=cfg.device,
        policy_overrides=dict(cfg.policy_overrides),
    )
    recorder = ForceEpisodeRecorder.open(cfg.online_root)
    return Actor(
        env,
        corrector,
        recorder,
        CheckpointChannel(cfg.channel_root),
        cfg.actor_dir,
        cfg.initial_policy,
        settings,
    )


def main(argv: list[str] | None = None) -> None:
    import argparse

    from lerobot_lift.online.config import DAggerConfig

    parser = argparse.ArgumentParser(description="LIFT online DAgger actor (see lift-dagger)")
    parser.add_argument("--config", required=True)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s actor %(message)s")
    cfg = DAggerConfig.load(args.config)
    torch.set_num_threads(cfg.threads())
    actor = build_actor(cfg)
    try:
        actor.run()
    finally:
        actor.recorder.finalize()
        summary = {
            "next_rollout": actor.next_rollout,
            "online_samples": actor.online_samples(),
            **actor.timing(),
        }
        (actor.workdir / "actor_summary.json").write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
