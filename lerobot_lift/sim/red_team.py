"""Red team: state-only scripts written to win each task without force.

Each script reads nothing but ``agent_pos`` (the arm's measured pose and opening), its own past commands and the
step count; no wrench, no image, no privileged state. They try different ways around force:

* ``drop``: release early and let gravity finish (the book dropped into its slot, the ring dropped over the pole,
  the towel pinched at the nominal table height);
* ``blind_push``: a compliant blind push: drive to past the farthest the contact can be, so that the servo's
  spring presses with a bounded force wherever it is, then release;
* ``stall_search``: find contact from the arm stalling against its command (measured progress far below the
  commanded step), i.e. a force sensor made of proprioception and the servo's lag; on Hanoi a spiral search
  on the pole top;
* ``mean_demo``: open-loop replay of the mean of the force-using expert's demonstrations on other seeds.

All assume the nominal world (the centre of every randomised range) where they need a number they cannot
observe. ``python -m lerobot_lift.sim.necessity`` runs them beside the experts.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np

from lerobot_lift.keys import ENV_AGENT_POS
from lerobot_lift.sim.robot import MAX_OPENING, ActionScaling
from lerobot_lift.sim.tasks import book, hanoi, towel

STEP = ActionScaling().translation  # m of TCP motion per unit action per step
Program = Iterator[np.ndarray]  # yields actions; reads the latest observation from the script


def down_action(delta: np.ndarray, opening: float, max_step: float) -> np.ndarray:
    """Relative action with the hand pointing down (TCP frame = world x, -y, -z) and an absolute gripper."""
    norm = float(np.linalg.norm(delta))
    if norm > max_step:
        delta = delta * (max_step / norm)
    move = np.array([delta[0], -delta[1], -delta[2]]) / STEP
    move /= max(1.0, float(np.abs(move).max()))
    grip = 1.0 - 2.0 * float(np.clip(opening, 0.0, MAX_OPENING)) / MAX_OPENING
    return np.concatenate([move, np.zeros(3), [grip]]).astype(np.float32)


class Script:
    """A state-only program: ``act(obs)`` returns the next action, or None once the program ends."""

    name = "script"

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.obs: dict | None = None
        self.program: Program | None = None

    @property
    def pos(self) -> np.ndarray:
        return np.asarray(self.obs[ENV_AGENT_POS][:3], float)

    def act(self, obs: dict) -> np.ndarray | None:
        self.obs = obs
        if self.program is None:
            self.program = self.run(self.pos.copy())
        try:
            return next(self.program)
        except StopIteration:
            return None

    def run(self, start: np.ndarray) -> Program:
        raise NotImplementedError

    # ----- building blocks ---------------------------------------------------------------------------
    def go(
        self, goal, opening: float, max_step: float = 0.01, tol: float = 1.5e-3, limit: int = 400
    ) -> Program:
        """Move the TCP to ``goal`` (from the measured pose, so a contact is pushed through)."""
        goal = np.asarray(goal, float)
        for _ in range(limit):
            delta = goal - self.pos
            if float(np.linalg.norm(delta)) <= tol:
                return
            yield down_action(delta, opening, max_step)

    def hold(self, opening: float, steps: int) -> Program:
        for _ in range(steps):
            yield down_action(np.zeros(3), opening, 0.01)

    def press(self, direction, opening: float, step: float, limit: int, stall_ratio: float = 0.35) -> Program:
        """Step along ``direction`` until the arm stalls (it moves less than ``stall_ratio`` of the commanded
        step, twice in a row); returns whether it stalled."""
        direction = np.asarray(direction, float) / np.linalg.norm(direction)
        stalled = 0
        for _ in range(limit):
            before = self.pos.copy()
            yield down_action(direction * step, opening, step)
            progress = float((self.pos - before) @ direction)
            stalled = stalled + 1 if progress < stall_ratio * step else 0
            if stalled >= 2:
                return True
        return False

    def drive_target(
        self, axis: int, sign: float, travel: float, opening: float, step: float = 0.004
    ) -> Program:
        """Move the commanded target (not the measured pose: a position controller's blind push) ``travel``
        along world ``axis`` in ``sign``'s direction, ``step`` at a time; a contact on the way is pressed by
        the servo's spring."""
        done = 0.0
        while done < travel:
            d = min(step, travel - done)
            done += d
            move = np.zeros(3)
            move[axis] = sign * d
            yield down_action(move, opening, d)

    def press_lag(self, direction, opening: float, step: float, limit: int, lag: float) -> Program:
        """Step along ``direction`` until the commanded travel runs more than ``lag`` ahead of the measured
        travel (the servo pressing with about ``TRANS_KP * lag`` more than at the start); returns whether it
        did. The actions are relative to the commanded pose, so the commanded travel is their sum."""
        direction = np.asarray(direction, float) / np.linalg.norm(direction)
        start, commanded = self.pos.copy(), 0.0
        for _ in range(limit):
            if commanded - float((self.pos - start) @ direction) > lag:
                return True
            commanded += step
            yield down_action(direction * step, opening, step)
        return False


class ReplayScript(Script):
    """Replays a fixed action sequence (set by :func:`mean_demo`)."""

    name = "mean_demo"

    def __init__(self, actions: np.ndarray) -> None:
        self.actions = np.asarray(actions, np.float32)
        super().__init__()

    def run(self, start: np.ndarray) -> Program:
        yield from self.actions


# ----- book insertion ---------------------------------------------------------------------------------
def _book_nominal():
    w = book.BookWorld.nominal()
    hz = 2 * book.BOOK_HALF[2]
    return w, hz


class BookDrop(Script):
    """Straight down from the start to just above the highest board the world can have, release (the book drops
    into the slot), then tap the spine home in small steps that stay safe against the stop."""

    name = "drop"

    def run(self, start: np.ndarray) -> Program:
        w, hz = _book_nominal()
        release_z = book.FLOOR_Z[1] + hz - w.grip_depth + 0.01
        open_ = 2 * book.BOOK_HALF[1] + 0.03
        yield from self.go([start[0], start[1], release_z], 0.0)
        yield from self.hold(open_, 3)
        yield from _book_tap_home(self, start, book.FLOOR_Z[1])


def _book_clear_and_behind(script: Script, floor: float, spine0: float, y: float, open_: float) -> Program:
    """From a release: lift the open fingers clear of the book, close them, and go behind the spine at push
    height (the palm above the book)."""
    hz = 2 * book.BOOK_HALF[2]
    above = floor + hz + 0.04
    yield from script.go([script.pos[0], y, above], open_, 0.015)
    yield from script.hold(0.0, 2)
    yield from script.go([spine0 - 0.03, y, above], 0.0, 0.015)
    yield from script.go([spine0 - 0.03, y, floor + 0.16], 0.0, 0.015)


def _book_tap_home(script: Script, start: np.ndarray, floor_z: float) -> Program:
    """Behind the spine at push height, then taps of 4 mm forward and back to past the deepest stop."""
    hz = 2 * book.BOOK_HALF[2]
    spine0 = start[0] - book.BOOK_HALF[0]
    push_z = floor_z + 0.16
    y = start[1]
    yield from script.go([script.pos[0], y, floor_z + hz + 0.04], 0.0, 0.015)
    yield from script.go([spine0 - 0.03, y, floor_z + hz + 0.04], 0.0, 0.015)
    yield from script.go([spine0 - 0.03, y, push_z], 0.0, 0.015)
    deepest = book.FRONT_X[1] + book.DEPTH[1] - 2 * book.BOOK_HALF[0]
    x = spine0 - 0.012
    while x < deepest:
        x += 0.002
        yield from script.go([x + 0.004, y, push_z], 0.0, 0.004, limit=2)
        yield from script.go([x - 0.004, y, push_z], 0.0, 0.004, limit=2)
    yield from script.go([script.pos[0] - 0.05, y, push_z + 0.05], 0.0, 0.02)


class BookBlindPush(Script):
    """Lower until the servo's target is 4 mm below the lowest board the world can have (the spring presses the
    book down with a bounded force wherever the board is), release; push the spine the same way to 4 mm past
    the deepest stop, let off, withdraw."""

    name = "blind_push"

    def run(self, start: np.ndarray) -> Program:
        w, hz = _book_nominal()
        lowest = book.FLOOR_Z[0] + hz - w.grip_depth - 0.004
        open_ = 2 * book.BOOK_HALF[1] + 0.03
        yield from self.drive_target(2, -1.0, start[2] - lowest, 0.0)
        yield from self.hold(0.0, 5)
        yield from self.hold(open_, 3)
        floor = self.pos[2] - (hz - w.grip_depth)  # where the board held the book
        hz_top = floor + hz
        y = start[1]
        spine0 = start[0] - book.BOOK_HALF[0]
        push_z = floor + 0.16
        yield from self.go([self.pos[0], y, hz_top + 0.04], 0.0, 0.015)
        yield from self.go([spine0 - 0.03, y, hz_top + 0.04], 0.0, 0.015)
        yield from self.go([spine0 - 0.03, y, push_z], 0.0, 0.015)
        deepest = book.FRONT_X[1] + book.DEPTH[1] - 2 * book.BOOK_HALF[0]
        yield from self.drive_target(0, 1.0, deepest - 0.009 - self.pos[0], 0.0)
        yield from self.hold(0.0, 3)
        yield from self.go([self.pos[0] - 0.05, y, push_z + 0.05], 0.0, 0.02)


class BookStallSearch(Script):
    """Lower in 2 mm steps until the arm stalls (the book is on the board, or on a neighbour), release; then push
    the spine in 2 mm steps until it stalls (the stop), let off, withdraw."""

    name = "stall_search"
    lag = 0.0055  # m of lag that counts as a stall (about 3.7 of the joint friction's stds: tuned to win)
    step = 0.0015

    def run(self, start: np.ndarray) -> Program:
        w, hz = _book_nominal()
        open_ = 2 * book.BOOK_HALF[1] + 0.03
        yield from self.press_lag([0, 0, -1], 0.0, self.step, 300, self.lag)
        yield from self.hold(open_, 3)
        floor = self.pos[2] - (hz - w.grip_depth)
        y = start[1]
        spine0 = start[0] - book.BOOK_HALF[0]
        push_z = floor + 0.16
        yield from _book_clear_and_behind(self, floor, spine0, y, open_)
        yield from self.press_lag([1, 0, 0], 0.0, self.step, 200, self.lag)
        yield from self.hold(0.0, 1)
        yield from self.go([self.pos[0] - 0.003, y, push_z], 0.0, 0.003, limit=3)
        yield from self.hold(0.0, 4)
        yield from self.go([self.pos[0] - 0.05, y, push_z + 0.05], 0.0, 0.02)


# ----- Hanoi ring --------------------------------------------------------------------------------------
class HanoiDrop(Script):
    """Release the ring where it starts (over the pole, 2-4 cm above its top) and let it fall."""

    name = "drop"

    def run(self, start: np.ndarray) -> Program:
        yield from self.hold(0.0, 2)
        yield from self.hold(2 * hanoi.RING_R_OUT + 0.02, 5)
        yield from self.go(self.pos + np.array([0, 0, 0.04]), 2 * hanoi.RING_R_OUT + 0.02, 0.01)


class HanoiBlindPush(Script):
    """Straight down from the start until the target is 4 mm below the lowest base the world can have (the
    spring presses the ring down with a bounded force), release, rise."""

    name = "blind_push"

    def run(self, start: np.ndarray) -> Program:
        lowest = hanoi.PEDESTAL[0] + 2 * hanoi.BASE_HALF_H + hanoi.RING_BELOW_TIPS[0] - 0.004
        yield from self.drive_target(2, -1.0, start[2] - lowest, 0.0)
        yield from self.hold(0.0, 3)
        yield from self.hold(2 * hanoi.RING_R_OUT + 0.02, 3)
        yield from self.go(self.pos + np.array([0, 0, 0.04]), 2 * hanoi.RING_R_OUT + 0.02, 0.01)


class HanoiStallSearch(Script):
    """Lower until the arm stalls (the ring on the pole top, or on the base), then search the pole top in a
    spiral of 1 mm pitch while pressing lightly: where the ring drops (the measured height falls) it has found
    the pole; lower to the base (stall), release, rise. A stall far below the start with no pole found: give
    up there."""

    name = "stall_search"

    def run(self, start: np.ndarray) -> Program:
        open_ = 2 * hanoi.RING_R_OUT + 0.02
        yield from self.press([0, 0, -1], 0.0, 0.002, 200)
        touch = self.pos.copy()
        found = False
        for k in range(1, 500):  # Archimedean spiral around the touch point, 1 mm between turns
            angle = 0.35 * k
            radius = 0.001 * angle / (2 * np.pi)
            if radius > hanoi.START_OFFSET + 0.005:
                break
            goal = touch + np.array([radius * np.cos(angle), radius * np.sin(angle), -0.002])  # pressing ~4 N
            yield down_action(goal - self.pos, 0.0, 0.002)
            if self.pos[2] < touch[2] - 0.004:  # the ring slid down the pole
                found = True
                break
        if found:
            yield from self.press([0, 0, -1], 0.0, 0.002, 200)
        yield from self.hold(open_, 3)
        yield from self.go(self.pos + np.array([0, 0, 0.04]), open_, 0.01)


# ----- towel ----------------------------------------------------------------------------------------------
def _towel_fold_plan(a: np.ndarray, table_z: float) -> list[tuple[np.ndarray, float, float]]:
    """The two folds from corner ``a`` of the nominal (unturned) towel, as (goal, opening, max step)."""
    side = towel.SIZE
    along_x = np.array([side, 0.0])
    b, s = a + along_x, a + np.array([0.0, side])
    t = s + along_x
    touch = table_z + towel.RADIUS * 2 + 0.001
    lay = table_z + 0.012
    plan = []
    for src, dst in ((a, b), (s, t)):
        if src is not a:
            plan += [
                (np.array([*src, touch + 0.05]), 0.035, 0.02),
                (np.array([*src, touch]), 0.035, 0.01),
                (np.array([*src, touch]), 0.0, 0.01),
            ]
        mid = (src + dst) / 2
        plan += [
            (np.array([*(src + 0.25 * (dst - src)), table_z + 0.10]), 0.0, 0.025),
            (np.array([*mid, table_z + 0.13]), 0.0, 0.025),
            (np.array([*(src + 0.75 * (dst - src)), table_z + 0.10]), 0.0, 0.025),
            (np.array([*dst, lay]), 0.0, 0.025),
            (np.array([*dst, lay]), MAX_OPENING, 0.01),
            (np.array([*dst, lay + 0.05]), MAX_OPENING, 0.02),
        ]
    plan.append((np.array([*t, table_z + 0.16]), MAX_OPENING, 0.02))
    return plan


class _TowelScript(Script):
    def grasp(self, start: np.ndarray) -> Program:
        """Pinch the first corner; returns the table height it assumes from then on."""
        raise NotImplementedError

    def run(self, start: np.ndarray) -> Program:
        table_z = yield from self.grasp(start)
        for goal, opening, step in _towel_fold_plan(start[:2].copy(), table_z):
            yield from self.go(goal, opening, step)
            if opening in (0.0, MAX_OPENING):
                yield from self.hold(opening, 1)
        yield from self.hold(MAX_OPENING, 25)


class TowelDrop(_TowelScript):
    """Close on the corner at the nominal table height (no contact sought), fold with the nominal towel."""

    name = "drop"

    def grasp(self, start: np.ndarray) -> Program:
        table_z = towel.NOMINAL_TABLE_Z
        touch = table_z + towel.RADIUS * 2 + 0.001
        yield from self.go([start[0], start[1], touch], 0.035)
        yield from self.hold(0.0, 2)
        return table_z


class TowelBlindPush(_TowelScript):
    """Lower until the target is 4 mm below the lowest table the world can have (the fingertips press the
    cloth onto the table with a bounded force wherever it is), close, fold from there."""

    name = "blind_push"

    def grasp(self, start: np.ndarray) -> Program:
        lowest = towel.TABLE_Z[0] + towel.RADIUS * 2 - 0.004
        yield from self.drive_target(2, -1.0, start[2] - lowest, 0.035)
        yield from self.hold(0.0, 3)
        return float(self.pos[2] - towel.RADIUS * 2 - 0.001)


class TowelStallSearch(_TowelScript):
    """Lower in 2 mm steps until the arm stalls on the table through the cloth, close, fold from there."""

    name = "stall_search"

    def grasp(self, start: np.ndarray) -> Program:
        yield from self.press([0, 0, -1], 0.035, 0.002, 200)
        yield from self.hold(0.0, 2)
        return float(self.pos[2] - towel.RADIUS * 2 - 0.001)


# ----- the mean demonstration -------------------------------------------------------------------------------
def mean_demo(task: str, seeds: range | list[int], max_steps: int = 1200) -> np.ndarray:
    """The force-using expert's actions on ``seeds``, averaged step by step (an episode that has ended counts
    as a still hand with the gripper as it left it), cut at the median episode length."""
    from lerobot_lift.sim.env import LIFTEnv
    from lerobot_lift.sim.experts import make_expert

    env = LIFTEnv(task, obs_type="state")
    runs = []
    for seed in seeds:
        env.reset(seed=seed)
        expert = make_expert(task, use_force=True)
        actions = []
        for _ in range(max_steps):
            action = expert.act(env)
            actions.append(action)
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
        runs.append(np.asarray(actions))
    env.close()
    length = int(np.median([len(r) for r in runs]))
    padded = []
    for r in runs:
        tail = np.zeros((max(0, length - len(r)), r.shape[1]), np.float32)
        if len(r):
            tail[:, 6] = r[-1, 6]
        padded.append(np.concatenate([r[:length], tail]))
    return np.mean(padded, axis=0).astype(np.float32)


SCRIPTS: dict[str, dict[str, Callable[[], Script]]] = {
    "book_insertion": {
        "drop": BookDrop,
        "blind_push": BookBlindPush,
        "stall_search": BookStallSearch,
    },
    "hanoi_ring": {"drop": HanoiDrop, "blind_push": HanoiBlindPush, "stall_search": HanoiStallSearch},
    "towel_fold": {"drop": TowelDrop, "blind_push": TowelBlindPush, "stall_search": TowelStallSearch},
}
RED_TEAM = ("drop", "blind_push", "stall_search", "mean_demo")
PROPRIOCEPTIVE = ("stall_search",)  # senses contact through the arm's lag: a force sensor of its own
DEMO_SEEDS = range(900, 910)  # the mean demonstration's episodes, apart from every evaluated seed
