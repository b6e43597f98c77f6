"""The benchmark's own proof that force is necessary, per task.

Three controllers on the same episodes (the same seeds, so the same worlds and the same perception noise):

* the **force-using** scripted expert (:mod:`lerobot_lift.sim.experts`): noisy estimates of the world plus the wrench;
* its **force-blind** twin: the same estimates, the wrench ignored (``use_force=False``);
* a **state-only** script (:class:`StateOnlyPolicy`): reads nothing but ``agent_pos`` and the step count and
  assumes the nominal world (the centre of every randomised range), the shortcut a benchmark must not reward.

``python -m lerobot_lift.sim.necessity --seeds 20`` prints, per task and controller, the success rate (with a 95%
Wilson interval), the mean graded score, how episodes ended, and for the force-using expert the share of steps in
contact (the hand or what it holds pushed on by the world with more than ``CONTACT_FORCE``).

Protocol: an episode ends as the env ends it (success, a failure, the 2-minute limit), when a state-only script is
finished, or when the graded score has not risen for ``stall_steps`` (a controller stuck retrying the same mistake;
the force-using expert never stalls that long on the way to success).
"""

from __future__ import annotations

import argparse
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from lerobot_lift.keys import ENV_AGENT_POS, ENV_REASON, ENV_SCORE
from lerobot_lift.sim.env import LiftEnv
from lerobot_lift.sim.registration import TASK_NAMES
from lerobot_lift.sim.robot import MAX_OPENING
from lerobot_lift.sim.tasks import book, hanoi, towel

CONTACT_FORCE = 1.0  # N: the world pushes on the hand (or the held object) at least this hard
STALL_STEPS = 300
CONTROLLERS = ("force", "blind", "state_only")


# ----- state only -------------------------------------------------------------------------------------
class StateOnlyPolicy:
    """A script that reads only ``agent_pos`` (and counts steps) and acts on the nominal world.

    ``act(obs)`` returns the next action, or ``None`` once the script is done. Subclasses list waypoints:
    ``(xyz, opening, max_step, hold_steps)`` with the gripper pointing down.
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.plan: list[tuple[np.ndarray, float, float, int]] | None = None
        self.index = 0
        self.held = 0
        self.steps = 0

    def waypoints(self, start: np.ndarray) -> list[tuple[np.ndarray, float, float, int]]:
        raise NotImplementedError

    def act(self, obs: dict) -> np.ndarray | None:
        pos = np.asarray(obs[ENV_AGENT_POS][:3], float)
        if self.plan is None:
            self.plan = self.waypoints(pos)
        self.steps += 1
        while self.index < len(self.plan):
            goal, opening, max_step, hold = self.plan[self.index]
            delta = goal - pos
            if float(np.linalg.norm(delta)) > 1.5e-3:
                return _down_action(delta, opening, max_step)
            if self.held < hold:
                self.held += 1
                return _down_action(delta, opening, max_step)
            self.index, self.held = self.index + 1, 0
        return None


def _down_action(delta: np.ndarray, opening: float, max_step: float) -> np.ndarray:
    """Relative action with the hand pointing down (TCP frame = world x, -y, -z) and an absolute gripper."""
    norm = float(np.linalg.norm(delta))
    if norm > max_step:
        delta = delta * (max_step / norm)
    move = np.array([delta[0], -delta[1], -delta[2]]) / 0.02
    move /= max(1.0, float(np.abs(move).max()))
    grip = 1.0 - 2.0 * float(np.clip(opening, 0.0, MAX_OPENING)) / MAX_OPENING
    return np.concatenate([move, np.zeros(3), [grip]]).astype(np.float32)


class BookStateOnly(StateOnlyPolicy):
    """Straight down from the start (it begins over the slot), to the nominal board, release, push the spine to
    the nominal depth."""

    def waypoints(self, start: np.ndarray) -> list:
        w = book.BookWorld.nominal()
        hz = 2 * book.BOOK_HALF[2]
        release_z = w.floor_z + hz - w.grip_depth
        spine0 = start[0] - book.BOOK_HALF[0]  # the book hangs centred under the TCP
        home_spine = w.stop_x - 2 * book.BOOK_HALF[0]
        push_z = w.floor_z + 0.16
        closed, release = 0.0, 2 * book.BOOK_HALF[1] + 0.03
        y = start[1]
        return [
            (np.array([start[0], y, release_z]), closed, 0.01, 0),
            (np.array([start[0], y, release_z]), release, 0.01, 2),
            (np.array([start[0], y, w.floor_z + hz + 0.03]), release, 0.015, 0),
            (np.array([spine0 - 0.03, y, w.floor_z + hz + 0.03]), closed, 0.015, 0),
            (np.array([spine0 - 0.03, y, push_z]), closed, 0.015, 0),
            (np.array([home_spine - 0.013, y, push_z]), closed, 0.006, 3),
        ]


class HanoiStateOnly(StateOnlyPolicy):
    """Over the nominal pole, down to the nominal base, release, rise."""

    def waypoints(self, start: np.ndarray) -> list:
        w = hanoi.HanoiWorld.nominal()
        tcp_seated = w.base_top + w.ring_below_tips
        above = w.pole_top + 0.03
        closed, release = 0.0, 2 * hanoi.RING_R_OUT + 0.02
        return [
            (np.array([start[0], start[1], max(start[2], above)]), closed, 0.01, 0),
            (np.array([*w.pole_xy, max(start[2], above)]), closed, 0.01, 0),
            (np.array([*w.pole_xy, tcp_seated]), closed, 0.006, 0),
            (np.array([*w.pole_xy, tcp_seated]), release, 0.006, 3),
            (np.array([*w.pole_xy, tcp_seated + 0.04]), release, 0.01, 0),
        ]


class TowelStateOnly(StateOnlyPolicy):
    """The first corner is under the start pose; the nominal (unturned) towel and table give the rest."""

    def waypoints(self, start: np.ndarray) -> list:
        w = towel.TowelWorld.nominal()
        touch = w.table_z + towel.RADIUS * 2 + 0.001
        a = np.array([start[0], start[1]])
        side = towel.SIZE
        along_x, along_y = np.array([side, 0.0]), np.array([0.0, side])
        b, s = a + along_x, a + along_y  # first fold a -> b along +x, then s -> t along +x
        t = s + along_x
        approach, closed = 0.035, 0.0
        lay = w.table_z + 0.012
        plan = [(np.array([*a, touch]), approach, 0.01, 0), (np.array([*a, touch]), closed, 0.01, 1)]
        for src, dst in ((a, b), (s, t)):
            if src is not a:
                plan += [
                    (np.array([*src, touch + 0.05]), approach, 0.02, 0),
                    (np.array([*src, touch]), approach, 0.01, 0),
                    (np.array([*src, touch]), closed, 0.01, 1),
                ]
            mid = (src + dst) / 2
            plan += [
                (np.array([*(src + 0.25 * (dst - src)), w.table_z + 0.10]), closed, 0.025, 0),
                (np.array([*mid, w.table_z + 0.13]), closed, 0.025, 0),
                (np.array([*(src + 0.75 * (dst - src)), w.table_z + 0.10]), closed, 0.025, 0),
                (np.array([*dst, lay]), closed, 0.025, 0),
                (np.array([*dst, lay]), MAX_OPENING, 0.01, 1),
                (np.array([*dst, lay + 0.05]), MAX_OPENING, 0.02, 0),
            ]
        plan.append((np.array([*t, w.table_z + 0.16]), MAX_OPENING, 0.02, 25))
        return plan


STATE_ONLY: dict[str, type[StateOnlyPolicy]] = {
    "book_insertion": BookStateOnly,
    "hanoi_ring": HanoiStateOnly,
    "towel_fold": TowelStateOnly,
}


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
    env: LiftEnv,
    seed: int,
    act: Callable[[LiftEnv, dict], np.ndarray | None],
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
    env = LiftEnv(task, obs_type="state")
    result = Result(task, controller)
    for seed in seeds:
        if controller == "state_only":
            policy = STATE_ONLY[task]()
            act = lambda _env, obs, p=policy: p.act(obs)  # noqa: E731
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
        description="Is force necessary? Force-using vs force-blind vs state-only."
    )
    parser.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), choices=TASK_NAMES)
    parser.add_argument(
        "--seeds", type=int, default=20, help="episodes per task and controller (seeds 0..n-1)"
    )
    parser.add_argument("--stall_steps", type=int, default=STALL_STEPS)
    args = parser.parse_args(argv)
    from lerobot_lift.threads import pin_threads

    pin_threads()
    results = []
    for task in args.tasks:
        for controller in CONTROLLERS:
            results.append(evaluate(task, controller, range(args.seeds), args.stall_steps))
            print(format_table(results[-1:]).splitlines()[-1], flush=True)
    print()
    print(format_table(results))


if __name__ == "__main__":
    main()
