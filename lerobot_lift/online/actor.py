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

Stopping (SIGINT or SIGTERM, e.g. from ``lift-dagger``) ends the current rollout at the next step: its
open intervention segment is saved as an episode and the rollout is logged with reason ``interrupted``.
Restarting after a kill resumes at the rollout after the last one that left any trace (a saved segment
or a log line); a killed rollout's saved segments are first logged as a rollout with reason ``killed``, so
every D_f episode belongs to exactly one logged rollout. Nothing saved is lost or repeated, and the
online sample count is D_f's frame count.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import signal
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import torch
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

from lerobot_lift.compat.video import quiet_video_backend
from lerobot_lift.data.frames import dataset_frame
from lerobot_lift.data.fsutil import write_text_beside
from lerobot_lift.data.recorder import ForceEpisodeRecorder, episode_info
from lerobot_lift.keys import ENV_REASON, ENV_SCORE
from lerobot_lift.online.bundle import PolicyBundle, validate_checkpoint_files
from lerobot_lift.online.checkpoints import CheckpointChannel, PublishedCheckpoint
from lerobot_lift.online.config import DAggerConfig
from lerobot_lift.online.corrector import Corrector, ScriptedCorrector
from lerobot_lift.online.progress import ActorTracker, RolloutFilm
from lerobot_lift.online.rollout_log import BUDGET_REASON, RolloutLog, mean_rollout_s
from lerobot_lift.sim import make_env
from lerobot_lift.sim.experts import make_expert

logger = logging.getLogger(__name__)


@dataclass
class ActorTiming:
    """Where the actor's time went, in seconds, since it started."""

    waiting_s: float = 0.0  # for the first checkpoint
    round_wait_s: float = 0.0  # for a newer checkpoint at the end of a DAgger round (by design)
    loading_s: float = 0.0
    rolling_s: float = 0.0
    loads: int = 0
    started_at: float = field(default_factory=time.time)

    def summary(self, rollouts: int, new_samples: int) -> dict[str, float]:
        """``waiting_fraction``: loading checkpoints and waiting for the first push, over all but the
        deliberate end-of-round waits (reported apart, as ``round_wait_s``)."""
        total = self.rolling_s + self.loading_s + self.waiting_s
        return {
            "rolling_s": self.rolling_s,
            "loading_s": self.loading_s,
            "waiting_s": self.waiting_s,
            "round_wait_s": self.round_wait_s,
            "waiting_fraction": (self.loading_s + self.waiting_s) / total if total else 0.0,
            "mean_rollout_s": self.rolling_s / max(1, rollouts),
            "mean_load_s": self.loading_s / max(1, self.loads),
            "online_samples_per_minute": new_samples / max(1e-9, (time.time() - self.started_at) / 60),
        }


# The end reasons of rollouts that did not run to their end.
INTERRUPTED = "interrupted"  # stopped by a signal: the open segment was saved
KILLED = "killed"  # the process died: logged on restart from the segments it had saved


def resume_index(log: RolloutLog, meta: LeRobotDatasetMetadata) -> int:
    """The rollout after the last one that left any trace: a log line or a saved D_f segment."""
    last = log.last_rollout()
    for ep in range(meta.total_episodes):
        last = max(last, int(episode_info(meta, ep).get("rollout", -1)))
    return last + 1


def log_killed_rollouts(log: RolloutLog, meta: LeRobotDatasetMetadata) -> list[dict]:
    """Log the rollouts whose segments are in D_f but which have no log line (the process was killed).

    So that every D_f episode is named by exactly one line of the log. Returns the records appended.
    """
    logged = log.last_rollout()
    orphans: dict[int, list[int]] = {}
    for ep in range(meta.total_episodes):
        rollout = int(episode_info(meta, ep).get("rollout", -1))
        if rollout > logged:
            orphans.setdefault(rollout, []).append(ep)
    records = []
    for rollout, episodes in sorted(orphans.items()):
        infos = [episode_info(meta, ep) for ep in episodes]
        record = {
            "rollout": rollout,
            "checkpoint_step": infos[-1].get("checkpoint_step"),
            "reason": KILLED,
            "interrupted": True,
            "score": None,  # the rollout's end was never seen
            "is_success": False,
            "steps": None,
            "interventions": int(sum(meta.episodes[ep]["length"] for ep in episodes)),
            "triggers": [],
            "episodes": episodes,
            "online_samples": int(meta.episodes[episodes[-1]]["dataset_to_index"]),
            "duration_s": None,
            "time": time.time(),
        }
        log.append(record)
        records.append(record)
        logger.warning(
            "actor: rollout %d was killed after saving D_f episodes %s; logged with reason %r",
            rollout,
            episodes,
            KILLED,
        )
    return records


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
    # Every K-th rollout as a PNG strip in <workdir>/films; the env must render (render_mode="rgb_array").
    film_every: int | None = None


class Actor:
    def __init__(
        self,
        env,
        corrector: Corrector,
        recorder: ForceEpisodeRecorder,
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
        self.log = RolloutLog(self.workdir)
        log_killed_rollouts(self.log, recorder.meta)
        self.next_rollout = resume_index(self.log, recorder.meta)
        # Set by request_stop() (from a signal handler: a plain flag, no lock): the rollout ends at its
        # next step, saving its open segment.
        self.stopping = False
        self.time_spent = ActorTiming()
        self._probe: dict | None = None
        self._samples_at_load = self._samples_at_start = self.online_samples()

    def online_samples(self) -> int:
        return int(self.recorder.meta.total_frames)

    def request_stop(self) -> None:
        """End the current rollout at its next step (its open segment saved) and run no other."""
        self.stopping = True

    # ----- policy swap --------------------------------------------------------------------------------
    def maybe_swap_policy(self) -> None:
        """Between rollouts: load the channel's newest valid checkpoint if it is newer than ours."""
        start = time.perf_counter()
        ckpt = self.channel.latest()
        if self.bundle is None and ckpt is None and self.settings.first_checkpoint_timeout_s > 0:
            deadline = time.time() + self.settings.first_checkpoint_timeout_s
            while ckpt is None and time.time() < deadline and not self.stopping:
                time.sleep(0.5)
                ckpt = self.channel.latest()
            self.time_spent.waiting_s += time.perf_counter() - start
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
            (ckpt is None or ckpt.step <= self.bundle.step or ckpt.step in self.rejected)
            and time.time() < deadline
            and not self.stopping
        ):
            time.sleep(0.2)
            ckpt = self.channel.latest()
        self.time_spent.round_wait_s += time.perf_counter() - start
        return ckpt

    def _probe_observation(self) -> dict:
        """An observation for the dry forward pass of a new checkpoint: the last rollout's first one."""
        if self._probe is None:
            self._probe, _ = self.env.reset(seed=self.settings.seed)
        return self._probe

    def _timed_load(self, path, step: int) -> PolicyBundle:
        """The checkpoint at ``path`` as a bundle, validated (:mod:`~lerobot_lift.online.bundle`) before it
        replaces the running one; raises and keeps the running weights if it is unfit."""
        start = time.perf_counter()
        self.time_spent.loads += 1
        try:
            validate_checkpoint_files(path, self.bundle)

            def check(bundle: PolicyBundle) -> None:
                bundle.dry_run(self._probe_observation(), self.task)

            swapped = None if self.bundle is None else self.bundle.swap_weights(path, step, check)
            if swapped is not None:
                return swapped
            bundle = PolicyBundle.load(path, step, self.settings.device, self.settings.policy_overrides)
            bundle.check_env(self.env)
            check(bundle)
            return bundle
        finally:
            self.time_spent.loading_s += time.perf_counter() - start

    def _load(self, ckpt: PublishedCheckpoint) -> None:
        try:
            self.bundle = self._timed_load(ckpt.path, ckpt.step)
            self._samples_at_load = self.online_samples()
            logger.info("actor: running checkpoint step %d", ckpt.step)
        except Exception as e:  # verified files that still fail to load: keep the running policy
            self.rejected.add(ckpt.step)
            running = None if self.bundle is None else self.bundle.step
            if isinstance(e, OSError | torch.OutOfMemoryError):
                # This machine's trouble, not the checkpoint's: refused by this process only.
                logger.warning(
                    "actor: checkpoint step %d failed to load (%s); keeping step %s", ckpt.step, e, running
                )
                return
            # Unfit: quarantined, so that a restarted actor does not load it again (a crash loop).
            try:
                self.channel.quarantine(ckpt, f"{type(e).__name__}: {e}")
            except OSError as write_error:  # a read-only channel: refused by this process only
                logger.warning("actor: could not quarantine step %d (%s)", ckpt.step, write_error)
            logger.warning(
                "actor: checkpoint step %d refused and quarantined (%s); keeping step %s",
                ckpt.step,
                e,
                running,
            )

    # ----- rollouts -----------------------------------------------------------------------------------
    def done(self) -> bool:
        s = self.settings
        return (s.max_rollouts is not None and self.next_rollout >= s.max_rollouts) or (
            s.max_online_samples is not None and self.online_samples() >= s.max_online_samples
        )

    def run(self) -> None:
        while not self.done() and not self.stopping:
            self.maybe_swap_policy()
            if self.stopping:
                break
            self.rollout()

    def rollout(self) -> dict | None:
        """One rollout; its record, or None if a stop came before its first step (nothing logged)."""
        index = self.next_rollout
        start = time.perf_counter()
        bundle = self.bundle
        bundle.policy.reset()
        self.corrector.reset()
        obs, info = self.env.reset(seed=self.settings.seed + index)
        self._probe = obs
        info = {ENV_SCORE: 0.0, **info}
        segments: list[int] = []
        in_segment = False
        triggers: list[str] = []
        interventions = steps = 0
        reason = "max_steps"
        limit = self.settings.max_steps
        every = self.settings.film_every
        film = RolloutFilm() if every and index % every == 0 else None
        while limit is None or steps < limit:
            if self.stopping:
                reason = INTERRUPTED
                break
            policy_action = bundle.act(obs, self.task)
            decision = self.corrector.step(self.env, obs, policy_action, info)
            if film is not None:
                film.add(self.env, obs, decision.take_over)
            if decision.take_over:
                if decision.trigger:
                    triggers.append(decision.trigger)
                self.recorder.add_frame(
                    dataset_frame(obs, decision.action, self.task, has_force=True, intervention=True)
                )
                in_segment = True
                interventions += 1
                action = decision.action
                if self._budget_spent():  # stop at the budget, not past it by the rest of a correction
                    reason = BUDGET_REASON
                    break
            else:
                if in_segment:  # handed back: the segment is complete, and the policy starts a new chunk
                    segments.append(self._save_segment(index, len(segments), reason="handback"))
                    in_segment = False
                    bundle.policy.reset()
                action = policy_action
            obs, _, terminated, truncated, info = self.env.step(action)
            steps += 1
            if terminated or truncated:
                reason = info.get(ENV_REASON, "terminated" if terminated else "truncated")
                break
        if in_segment:
            segments.append(self._save_segment(index, len(segments), reason=reason))
        if steps == 0 and not segments:  # stopped before it began: no trace, so a restart runs this rollout
            return None
        record = {
            "rollout": index,
            "checkpoint_step": bundle.step,
            "reason": reason,
            "interrupted": reason == INTERRUPTED,
            "score": float(info.get(ENV_SCORE, 0.0)),
            "is_success": bool(info.get("is_success", False)),
            "steps": steps,
            "interventions": interventions,
            "triggers": triggers,
            "episodes": segments,
            "online_samples": self.online_samples(),
            "duration_s": time.perf_counter() - start,
            "time": time.time(),
        }
        self.log.append(record)  # first: a film that cannot be saved must not lose the rollout's log line
        if film is not None:
            title = f"rollout {index}, checkpoint step {bundle.step}: {reason}, score {record['score']:.2f}"
            try:
                film.save(self.workdir / "films" / f"rollout_{index:05d}.png", title)
            except Exception as e:  # a picture, not data: the run goes on
                logger.warning("actor: the film of rollout %d was not saved: %r", index, e)
        self.time_spent.rolling_s += record["duration_s"]
        self.next_rollout = index + 1
        if self.on_rollout is not None:
            self.on_rollout(record)
        return record

    def _budget_spent(self) -> bool:
        budget = self.settings.max_online_samples
        return budget is not None and self.online_samples() + self.recorder.pending_frames >= budget

    def _save_segment(self, rollout: int, segment: int, reason: str) -> int:
        info = {
            "rollout": rollout,
            "segment": segment,
            ENV_REASON: reason,
            "checkpoint_step": self.bundle.step,
        }
        return self.recorder.save_episode(info)

    def timing(self) -> dict[str, float]:
        """Where the actor's time went (:meth:`ActorTiming.summary`); the mean rollout over every logged
        rollout, this run's and a killed run's, as the run's summary computes it."""
        records = self.log.records()
        timing = self.time_spent.summary(len(records), self.online_samples() - self._samples_at_start)
        return {**timing, "mean_rollout_s": mean_rollout_s(records)}


def build_actor(cfg: DAggerConfig) -> Actor:
    """The sim actor of a :class:`~lerobot_lift.online.config.DAggerConfig`."""
    env_kwargs = dict(cfg.env)
    if cfg.actor.max_steps is not None:
        env_kwargs["max_episode_steps"] = cfg.actor.max_steps
    if cfg.actor.film_every:
        env_kwargs["render_mode"] = "rgb_array"  # the front view, rendered only for filmed rollouts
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
        film_every=cfg.actor.film_every,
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
        on_rollout=ActorTracker(cfg) if cfg.actor.trackio else None,
    )


@contextlib.contextmanager
def stop_on_signals(actor: Actor) -> Iterator[None]:
    """SIGINT and SIGTERM ask ``actor`` to stop after saving what was corrected; the same signal again aborts.

    Only a repeat of the same signal aborts: a Ctrl-C reaches the actor as SIGINT from the terminal and
    then as SIGTERM from ``lift-dagger``, which is one request to stop, not two.
    """
    received: set[int] = set()

    def handler(signum: int, _frame) -> None:
        if signum in received:
            raise KeyboardInterrupt  # asked twice: do not wait for the rollout to end
        received.add(signum)
        if actor.stopping:
            return
        logger.info(
            "actor: %s received; ending the rollout, saving its open segment", signal.Signals(signum).name
        )
        actor.request_stop()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="LIFT online DAgger actor (see lift-dagger)")
    parser.add_argument("--config", required=True)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s actor %(message)s")
    quiet_video_backend()
    cfg = DAggerConfig.load(args.config)
    torch.set_num_threads(cfg.threads())
    actor = build_actor(cfg)
    try:
        with stop_on_signals(actor):
            actor.run()
    finally:
        actor.recorder.finalize()
        write_summary(actor)
        if isinstance(actor.on_rollout, ActorTracker):
            actor.on_rollout.finish()


def write_summary(actor: Actor) -> None:
    """``actor_summary.json``: this run's timing (what no log holds) for ``lift-dagger``'s summary."""
    summary = {"next_rollout": actor.next_rollout, "online_samples": actor.online_samples(), **actor.timing()}
    write_text_beside(actor.workdir / "actor_summary.json", json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
