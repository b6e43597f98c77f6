"""What the online loop shows while it runs: a rollout's film strip, a periodic evaluation's curve, and the
actor's metrics in LeRobot's tracker (trackio), each off unless its config field asks for it.

- ``actor.film_every = K``: every K-th rollout is saved as ``<workdir>/actor/films/rollout_<r>.png``, the
  front view at a few steps over the six wrench channels (a strip, so it needs no video encoder).
- ``evaluation.every = N``: ``lift-dagger`` scores the initial policy, then the newest checkpoint each time
  one is published N or more learner steps after the last one scored (``evaluation.rollouts`` rollouts,
  no corrector, :func:`~lerobot_lift.online.evaluate.evaluate_checkpoint`), appends each result to
  ``<workdir>/evaluation.jsonl`` and redraws ``<workdir>/evaluation.png`` (score against the online samples
  the checkpoint was trained on). It runs in a thread of ``lift-dagger``'s own process
  (:class:`BackgroundEvaluation`), so the run keeps watching its processes while it scores (its
  rollouts render off the main thread: fine with EGL or OSMesa, not with GLFW on macOS), at the process's
  torch threads (``lift-dagger`` pins its share, :func:`~lerobot_lift.online.dagger.run_threads`).
- ``actor.trackio = true``: each rollout's record is logged to trackio, in LeRobot's project (the
  learner's ``learner.trackio`` turns on LeRobot's own tracking of the training loop).

The experiments' plotting (``lerobot_lift.experiments.reports``) sits above this package, so the two
figures here draw with matplotlib directly, on the same Agg backend.
"""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_lift.keys import ENV_WRENCH, WRENCH_NAMES
from lerobot_lift.online.checkpoints import CheckpointChannel
from lerobot_lift.online.config import DAggerConfig
from lerobot_lift.online.rollout_log import read_jsonl
from lerobot_lift.threads import pinned

logger = logging.getLogger(__name__)

EVALUATION_LOG = "evaluation.jsonl"
EVALUATION_PLOT = "evaluation.png"
FILM_FRAMES = 6  # front-view frames in a strip


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")  # no display needed
    import matplotlib.pyplot as plt

    return plt


# ----- the actor's film strip ------------------------------------------------------------------------
class RolloutFilm:
    """One rollout's front view and wrench, step by step, saved as a PNG strip."""

    def __init__(self) -> None:
        self.frames: list[np.ndarray] = []
        self.wrench: list[np.ndarray] = []
        self.intervention: list[bool] = []

    def add(self, env: Any, obs: dict[str, Any], intervention: bool) -> None:
        self.frames.append(env.render())
        self.wrench.append(np.asarray(obs[ENV_WRENCH], dtype=np.float32).reshape(-1))
        self.intervention.append(intervention)

    def save(self, path: Path, title: str) -> Path:
        plt = _pyplot()
        n = len(self.frames)
        picks = (
            sorted({round(i * (n - 1) / max(1, FILM_FRAMES - 1)) for i in range(FILM_FRAMES)}) if n else []
        )
        fig = plt.figure(figsize=(2.0 * max(1, len(picks)), 4.6))
        grid = fig.add_gridspec(2, max(1, len(picks)), height_ratios=[1.0, 1.0])
        for k, i in enumerate(picks):
            ax = fig.add_subplot(grid[0, k])
            ax.imshow(self.frames[i])
            ax.set_title(f"step {i}" + (" (corrector)" if self.intervention[i] else ""), fontsize=8)
            ax.axis("off")
        ax = fig.add_subplot(grid[1, :])
        if n:
            wrench = np.stack(self.wrench)
            for c, name in enumerate(WRENCH_NAMES):
                ax.plot(wrench[:, c], label=name, linewidth=1)
            taken = np.asarray(self.intervention, dtype=bool)
            ax.fill_between(
                range(n),
                0,
                1,
                where=taken,
                color="grey",
                alpha=0.2,
                transform=ax.get_xaxis_transform(),
                label="corrector",
            )
            ax.legend(fontsize=7, ncol=7, loc="upper left")
        ax.set_xlabel("control step")
        ax.set_ylabel("wrench (N, N m)")
        fig.suptitle(title, fontsize=9)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.tight_layout()
        fig.savefig(path, dpi=100)
        plt.close(fig)
        return path


# ----- trackio ---------------------------------------------------------------------------------------
class ActorTracker:
    """Each rollout's numbers to trackio, in LeRobot's project (``TrackioConfig().project``), as a run of
    its own beside the learner's (``<name>-actor``); local unless trackio's own environment names a Space."""

    def __init__(self, name: str, config: dict[str, Any] | None = None) -> None:
        import trackio
        from lerobot.configs import TrackioConfig

        self._trackio = trackio
        self._run = trackio.init(
            project=TrackioConfig().project,
            name=f"{name}-actor",
            group=f"lift_dagger:{name}",
            config=config or {},
            resume="allow",  # a restarted actor continues its run
        )

    def __call__(self, record: dict[str, Any]) -> None:
        numbers = {k: float(v) for k, v in record.items() if isinstance(v, (int, float)) and k != "rollout"}
        self._trackio.log({f"actor/{k}": v for k, v in numbers.items()}, step=int(record["rollout"]))

    def finish(self) -> None:
        self._trackio.finish()


# ----- periodic evaluation ---------------------------------------------------------------------------
def trained_samples(cfg: DAggerConfig, step: int) -> int:
    """The online samples (D_f frames) the learner had at ``step``, from its trace; 0 for the initial policy."""
    if step <= 0:
        return 0
    seen = [int(r.get("online_frames", 0)) for r in read_jsonl(cfg.learner_trace) if int(r["step"]) <= step]
    return seen[-1] if seen else 0


class PeriodicEvaluator:
    """Scores the initial policy and then the newest checkpoint every ``cfg.evaluation.every`` learner
    steps; resumes from ``evaluation.jsonl`` (a checkpoint is never scored twice)."""

    def __init__(self, cfg: DAggerConfig) -> None:
        self.cfg = cfg
        self.log = cfg.root / EVALUATION_LOG
        self.plot = cfg.root / EVALUATION_PLOT
        self.channel = CheckpointChannel(cfg.channel_root)

    def results(self) -> list[dict[str, Any]]:
        return read_jsonl(self.log)

    def due(self) -> tuple[int, str] | None:
        """(step, checkpoint path) to score now, or None."""
        every = self.cfg.evaluation.every
        if not every:
            return None
        done = [int(r["step"]) for r in self.results()]
        if not done:
            return 0, self.cfg.initial_policy
        latest = self.channel.latest()
        if latest is not None and latest.step >= max(done) + every:
            return latest.step, str(latest.path)
        return None

    def maybe_run(self) -> dict[str, Any] | None:
        """Score what is due (one checkpoint at most) and redraw the curve; its result, or None."""
        due = self.due()
        if due is None:
            return None
        from lerobot_lift.online.evaluate import evaluate_checkpoint

        step, path = due
        ev = self.cfg.evaluation
        try:
            res = evaluate_checkpoint(
                path,
                self.cfg.task,
                dict(self.cfg.env),
                n_rollouts=ev.rollouts,
                overrides=dict(self.cfg.policy_overrides),
                device=self.cfg.device,
                max_steps=ev.max_steps if ev.max_steps is not None else self.cfg.actor.max_steps,
            )
        except Exception as e:  # a checkpoint that cannot be scored must not stop the run
            logger.warning("evaluation: step %d could not be scored (%s); skipped", step, e)
            self._append({"step": step, "error": str(e)})  # logged as done: not retried at every line
            return None
        record = {
            "step": step,
            "online_samples": trained_samples(self.cfg, step),
            "mean_score": res.mean_score,
            "success_rate": res.success_rate,
            "rollouts": ev.rollouts,
            "seconds": res.seconds,
        }
        self._append(record)
        save_score_curve(
            self.results(), self.plot, f"{self.cfg.name} on {self.cfg.task}: newest checkpoint, no corrector"
        )
        logger.info(
            "evaluation: step %d, %d samples, score %.2f", step, record["online_samples"], res.mean_score
        )
        return record

    def _append(self, record: dict[str, Any]) -> None:
        with open(self.log, "a") as f:
            f.write(json.dumps(record) + "\n")


class BackgroundEvaluation:
    """A :class:`PeriodicEvaluator`'s scoring in a daemon thread, one checkpoint at a time: the caller's
    loop goes on (it notices a process exit, a Ctrl-C) while rollouts run, and an unfinished evaluation
    does not hold up an interrupted run's exit (nothing of it was written yet)."""

    def __init__(self, evaluator: PeriodicEvaluator) -> None:
        self.evaluator = evaluator
        self._thread: threading.Thread | None = None
        self._done: list[dict[str, Any] | None] = []
        self.failed = False  # an unexpected error turns the evaluation off: it would fail again each poll

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def poll(self) -> dict[str, Any] | None:
        """The record of an evaluation finished since the last poll (None if none); starts the next one
        due when none is running. Never waits."""
        record = self._collect()
        if self._thread is None and not self.failed and self.evaluator.due() is not None:
            self._thread = threading.Thread(target=self._score, name="lift-evaluation", daemon=True)
            self._thread.start()
        return record

    def finish(self) -> dict[str, Any] | None:
        """Wait for the evaluation in progress; its record (None if none ran or it scored nothing)."""
        if self._thread is not None:
            self._thread.join()
        return self._collect()

    def _collect(self) -> dict[str, Any] | None:
        if self._thread is None or self._thread.is_alive():
            return None
        self._thread = None
        return self._done.pop() if self._done else None

    def _score(self) -> None:
        if (n := pinned()) is not None:  # the process's count, whatever torch gives a new thread by default
            import torch

            torch.set_num_threads(n)
        try:
            self._done.append(self.evaluator.maybe_run())
        except Exception:  # maybe_run already survives an unscorable checkpoint; this is anything else
            self.failed = True
            logger.exception("evaluation: failed; turned off, the run goes on without it")


def save_score_curve(results: list[dict[str, Any]], path: Path, title: str) -> Path:
    """Score (and success rate) against online samples, a dot per evaluated checkpoint."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.8))
    pts = sorted((r for r in results if "mean_score" in r), key=lambda r: (r["online_samples"], r["step"]))
    xs = [r["online_samples"] for r in pts]
    n = pts[-1]["rollouts"] if pts else 0
    ax.plot(
        xs,
        [r["mean_score"] for r in pts],
        marker="o",
        label=f"graded score (dot: a checkpoint, {n} rollouts)",
    )
    ax.plot(xs, [r["success_rate"] for r in pts], marker="s", linestyle="--", label="success rate")
    for r in pts:
        ax.annotate(
            f"step {r['step']}",
            (r["online_samples"], r["mean_score"]),
            fontsize=6,
            xytext=(2, 4),
            textcoords="offset points",
        )
    ax.set_xlabel("online samples the checkpoint was trained on (#)")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    # Beside, then renamed: a stop while it is drawn leaves the previous figure, not a torn one.
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)
    return path
