"""The benchmark's own proof that force is necessary, per task.

Controllers on the same episodes (the same seeds, so the same worlds and the same perception noise):

* the **force-using** scripted expert (:mod:`lerobot_lift.sim.experts`): noisy estimates of the world plus the wrench;
* its **force-blind** twin: the same estimates, the wrench ignored (``use_force=False``);
* the **red team** (:mod:`lerobot_lift.sim.red_team`): state-only scripts written to win without force, reading
  nothing but ``agent_pos``, their own commands and the step count (``drop``, ``blind_push``, ``stall_search``,
  ``mean_demo``); the shortcuts a benchmark must not reward. ``stall_search`` senses contact from the arm
  lagging its command, a force sensor of its own (:data:`~lerobot_lift.sim.red_team.PROPRIOCEPTIVE`): it is
  reported, and held below the force-using expert, not to the others' bound.

``python -m lerobot_lift.sim.necessity --seeds 30`` prints, per task and controller, the success rate (with a 95%
Wilson interval), the mean graded score, how episodes ended, and for the force-using expert the share of steps in
contact (the hand or what it holds pushed on by the world with more than ``CONTACT_FORCE``).

Protocol: seeds from ``first_seed`` (default 5000: apart from every seed the experiments collect or evaluate on,
and from the mean demonstration's :data:`~lerobot_lift.sim.red_team.DEMO_SEEDS`). An episode ends as the env ends
it (success, a failure, the 2-minute limit), when a script is finished, or when the graded score has not risen for ``stall_steps`` (a controller stuck retrying the same mistake;
the force-using expert never stalls that long on the way to success).
"""

from __future__ import annotations

import argparse
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from lerobot_lift.keys import ENV_AGENT_POS, ENV_REASON, ENV_SCORE
from lerobot_lift.sim import red_team
from lerobot_lift.sim.env import LIFTEnv
from lerobot_lift.sim.registration import TASK_NAMES

CONTACT_FORCE = 1.0  # N: the world pushes on the hand (or the held object) at least this hard
STALL_STEPS = 300
EXPERTS = ("force", "blind")
CONTROLLERS = EXPERTS + red_team.RED_TEAM
FIRST_SEED = 5000
RED_TEAM_MAX = 0.2  # success a state-only script may reach (the proprioceptive one: below the expert instead)


# ----- evaluation -------------------------------------------------------------------------------------
@dataclass
class Outcome:
    success: bool
    score: float
    reason: str
    steps: int
    contact_steps: int


@dataclass
class Result:
    task: str
    controller: str
    outcomes: list[Outcome] = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.outcomes)

    @property
    def successes(self) -> int:
        return sum(o.success for o in self.outcomes)

    @property
    def success_rate(self) -> float:
        return self.successes / max(self.n, 1)

    @property
    def mean_score(self) -> float:
        return float(np.mean([o.score for o in self.outcomes])) if self.outcomes else 0.0

    @property
    def contact_share(self) -> float:
        steps = sum(o.steps for o in self.outcomes)
        return sum(o.contact_steps for o in self.outcomes) / max(steps, 1)

    def reasons(self) -> Counter:
        return Counter(o.reason for o in self.outcomes)


def wilson_interval(successes: int, n: int, confidence_level: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% by default; (0, 1) from no trial)."""
    if n == 0:
        return 0.0, 1.0
    from scipy import stats  # scipy is slow to import; only a report needs it

    ci = stats.binomtest(successes, n).proportion_ci(confidence_level=confidence_level, method="wilson")
    return float(ci.low), float(ci.high)


def run_episode(
    env: LIFTEnv,
    seed: int,
    act: Callable[[LIFTEnv, dict], np.ndarray | None],
    stall_steps: int = STALL_STEPS,
    max_steps: int = 1200,
) -> Outcome:
    """One episode of ``act(env, obs)`` (``None`` ends it) under the protocol of this module."""
    obs, _ = env.reset(seed=seed)
    info: dict = {ENV_SCORE: 0.0, "is_success": False}
    best, since, contact, reason = 0.0, 0, 0, "time_limit"
    for step in range(1, max_steps + 1):
        action = act(env, obs)
        if action is None:
            reason = "script_done"
            break
        obs, _, terminated, truncated, info = env.step(action)
        contact += env.lift_task.hand_contact_force() > CONTACT_FORCE
        if terminated or truncated:
            reason = info.get(ENV_REASON, "time_limit")
            break
        if info[ENV_SCORE] > best:
            best, since = info[ENV_SCORE], step
        elif step - since >= stall_steps:
            reason = "stalled"
            break
    return Outcome(bool(info.get("is_success")), float(info[ENV_SCORE]), reason, env.elapsed_steps, contact)


def evaluate(
    task: str, controller: str, seeds: Iterable[int], stall_steps: int = STALL_STEPS, max_steps: int = 1200
) -> Result:
    """Run ``controller`` (one of :data:`CONTROLLERS`) on ``seeds`` of ``task``, state observations only."""
    from lerobot_lift.sim.experts import make_expert

    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    replay = red_team.mean_demo(task, red_team.DEMO_SEEDS) if controller == "mean_demo" else None
    env = LIFTEnv(task, obs_type="state")
    result = Result(task, controller)
    for seed in seeds:
        if controller in red_team.RED_TEAM:
            script = (
                red_team.ReplayScript(replay) if replay is not None else red_team.SCRIPTS[task][controller]()
            )
            # Only the arm's own pose reaches a script: no wrench, no image, no world.
            act = lambda _env, obs, p=script: p.act({ENV_AGENT_POS: obs[ENV_AGENT_POS]})  # noqa: E731
        else:
            expert = make_expert(task, use_force=controller == "force")
            act = lambda env_, _obs, e=expert: e.act(env_)  # noqa: E731
        result.outcomes.append(run_episode(env, seed, act, stall_steps, max_steps))
    env.close()
    return result


def format_table(results: list[Result]) -> str:
    lines = [
        f"{'task':<16}{'controller':<12}{'success':>9}{'95% CI':>15}{'score':>8}{'contact':>9}  ended",
    ]
    for r in results:
        lo, hi = wilson_interval(r.successes, r.n)
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(r.reasons().items()))
        lines.append(
            f"{r.task:<16}{r.controller:<12}{r.successes:>4}/{r.n:<4}{f'[{lo:.2f}, {hi:.2f}]':>15}"
            f"{r.mean_score:>8.2f}{r.contact_share:>8.0%}  {reasons}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description="Is force necessary? The force-using expert, its force-blind twin and the red team."
    )
    parser.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), choices=TASK_NAMES)
    parser.add_argument("--seeds", type=int, default=30, help="episodes per task and controller")
    parser.add_argument(
        "--first_seed", type=int, default=FIRST_SEED, help="seeds first_seed .. first_seed+n-1"
    )
    parser.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=CONTROLLERS)
    parser.add_argument("--stall_steps", type=int, default=STALL_STEPS)
    args = parser.parse_args(argv)
    from lerobot_lift.threads import pin_threads

    pin_threads()
    results = []
    for task in args.tasks:
        for controller in args.controllers:
            seeds = range(args.first_seed, args.first_seed + args.seeds)
            results.append(evaluate(task, controller, seeds, args.stall_steps))
            print(format_table(results[-1:]).splitlines()[-1], flush=True)
    print()
    print(format_table(results))


if __name__ == "__main__":
    main()
