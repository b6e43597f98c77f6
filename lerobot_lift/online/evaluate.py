"""Evaluating checkpoints in the sim: autonomous rollouts per checkpoint (the paper's protocol: ten).

The same loop as the actor without a corrector (reactive inference, no intervention). ``lerobot-eval
--env.type=lift`` does the same with videos; this in-process version is what the experiment uses to score
many checkpoints quickly. Reported: the mean graded score (the paper's metric) and the success rate.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_lift.keys import ENV_REASON, ENV_SCORE
from lerobot_lift.online.bundle import PolicyBundle

EVAL_SEED = 10_000  # evaluation seeds are far from any collection / rollout seed
EPISODES_PER_SEED = 1000  # with per-seed episodes, training seed s is scored from EVAL_SEED + 1000 s
MAX_PER_SEED = 40  # seeds below it keep their episodes under 50000, the first collection seed of the runners


def eval_seed(seed: int, per_seed: bool) -> int:
    """The first evaluation episode of training seed ``seed``: :data:`EVAL_SEED` for every seed (the shared
    episodes, the default), or with ``per_seed`` that seed's own, from ``EVAL_SEED + 1000 * seed`` (so an
    interval over seeds covers the draw of episodes too; seed 0's are the shared ones). Rollout i of a
    checkpoint meets episode ``eval_seed(...) + i``, so the modes or variants of one seed stay paired."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"a training seed is an integer >= 0, got {seed!r}")
    if per_seed and seed >= MAX_PER_SEED:
        # Seed 40's episodes would start at 50000, the robot demonstrations' collection seeds.
        raise ValueError(
            f"per-seed evaluation episodes stop at training seed {MAX_PER_SEED - 1} (seed {seed}'s would start "
            f"at {EVAL_SEED + EPISODES_PER_SEED * seed}, where the experiments' collection seeds begin)"
        )
    return EVAL_SEED + EPISODES_PER_SEED * seed if per_seed else EVAL_SEED


@dataclass
class EvalResult:
    mean_score: float
    success_rate: float
    scores: list[float]
    reasons: list[str]
    steps: list[int]
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def evaluate_policy(
    bundle: PolicyBundle,
    task: str,
    env_kwargs: dict[str, Any] | None = None,
    n_rollouts: int = 10,
    seed: int = EVAL_SEED,
    max_steps: int | None = None,
) -> EvalResult:
    from lerobot_lift.sim import make_env

    kwargs = dict(env_kwargs or {})
    if max_steps is not None:
        kwargs["max_episode_steps"] = max_steps
    env = make_env(task, **kwargs)
    try:
        bundle.check_env(env)
    except ValueError:
        env.close()
        raise
    text = env.unwrapped.task_description
    scores, reasons, steps = [], [], []
    start = time.perf_counter()
    try:
        with torch.random.fork_rng():
            for i in range(n_rollouts):
                obs, info = env.reset(seed=seed + i)
                # Rollout i draws the same policy noise for every checkpoint (common random numbers), so two
                # checkpoints' scores differ by their weights, not by luck, and a rescore repeats exactly.
                torch.manual_seed(seed + i)
                bundle.policy.reset()
                n = 0
                while True:
                    obs, _, terminated, truncated, info = env.step(bundle.act(obs, text))
                    n += 1
                    if terminated or truncated:
                        break
                scores.append(float(info.get(ENV_SCORE, 0.0)))
                reasons.append(str(info.get(ENV_REASON, "")))
                steps.append(n)
    finally:
        env.close()
    successes = [r == "success" for r in reasons]
    return EvalResult(
        mean_score=float(np.mean(scores)),
        success_rate=float(np.mean(successes)),
        scores=scores,
        reasons=reasons,
        steps=steps,
        seconds=time.perf_counter() - start,
    )


def evaluate_checkpoint(
    path: str | Path,
    task: str,
    env_kwargs: dict[str, Any] | None = None,
    n_rollouts: int = 10,
    overrides: dict[str, Any] | None = None,
    device: str = "cpu",
    **kwargs: Any,
) -> EvalResult:
    """Load a checkpoint (``pretrained_model`` directory) and run ``n_rollouts`` evaluation rollouts."""
    bundle = PolicyBundle.load(path, step=-1, device=device, overrides=overrides)
    return evaluate_policy(bundle, task, env_kwargs, n_rollouts, **kwargs)
