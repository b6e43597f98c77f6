"""The decision in each task that the wrist image leaves ambiguous and the wrench resolves, recorded and plotted.

- ``towel_fold``: touch-down. The pads reach the few-millimetre-thick towel; the image barely changes while the
  normal force steps up. The expert closes the jaws on that force (a grasp only holds when pressed down).
- ``book_insertion``: bottoming out. The book's bottom edge, hidden deep in the slot, meets the shelf board; the
  expert releases on the force step (pushing on builds force until the safety stop).
- ``hanoi_ring``: the ring landing on the pole's top instead of sliding over it (here with a deliberate 3 mm
  aiming error). It looks the same as a ring starting down the pole; the force says it is blocked, and the
  expert backs off and re-centres.

``python -m lerobot_lift.sim.force_events --out docs/figures`` writes ``force_event_<task>.png`` for all three.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lerobot_lift.sim.registration import make_env

IMAGE_SIZE = 96


@dataclass
class EventTrace:
    """Per-step record of one expert episode around its force event."""

    task: str
    label: str  # what the event is
    time: list[float] = field(default_factory=list)  # s
    force: list[np.ndarray] = field(default_factory=list)  # observed wrench force (N), EE frame
    truth: list[float] = field(default_factory=list)  # privileged contact force of the event (N)
    height: list[float] = field(default_factory=list)  # the task's relevant height (m)
    height_label: str = ""
    images: list[np.ndarray] = field(default_factory=list)  # wrist frames
    event_step: int = -1  # first step with the event's contact
    decision_step: int = -1  # step at which the expert acted on it (closed / released / backed off)
    decision_label: str = ""
    score: float = 0.0

    def image_change(self, step: int) -> float:
        """Mean absolute change of the wrist image from step-1 to ``step``, as a fraction of full scale."""
        a, b = self.images[step - 1].astype(float), self.images[step].astype(float)
        return float(np.abs(b - a).mean() / 255.0)


def record(task: str, seed: int = 0, max_steps: int = 300) -> EventTrace:
    """Run the task's expert and record the wrench, the privileged contact and the wrist image."""
    from lerobot_lift.sim.experts import HanoiExpert, make_expert

    env = make_env(task, image_size=IMAGE_SIZE, wrench_noise_std=0.05)
    expert = HanoiExpert(approach_error=(0.003, 0.0)) if task == "hanoi_ring" else make_expert(task)
    obs, _ = env.reset(seed=seed)
    expert.reset()
    lift = env.unwrapped
    t = lift.lift_task
    probe = _PROBES[task](t)
    trace = EventTrace(
        task, probe.label, height_label=probe.height_label, decision_label=probe.decision_label
    )
    for step in range(max_steps):
        trace.time.append(step / 10.0)
        trace.force.append(np.asarray(obs["wrench"][:3], float))
        trace.truth.append(probe.truth())
        trace.height.append(probe.height())
        trace.images.append(obs["pixels"]["wrist"])
        if trace.event_step < 0 and trace.truth[-1] > 0.0:
            trace.event_step = step
        action = expert.act(env)
        if trace.event_step >= 0 and trace.decision_step < 0 and probe.decided(action, expert):
            trace.decision_step = step
        obs, _, terminated, truncated, info = env.step(action)
        trace.score = info["score"]
        if terminated or truncated or (trace.decision_step >= 0 and step > trace.decision_step + probe.tail):
            break
    env.close()
    return trace


class _TowelProbe:
    label = "touch-down on the towel"
    height_label = "fingertips above the table (mm)"
    decision_label = "jaws close"
    tail = 8

    def __init__(self, task) -> None:
        self.t = task
        self.pads = task.pad_geoms

    def truth(self) -> float:
        return self.t._pad_cloth_force()

    def height(self) -> float:
        return float(self.t.sim.robot.tcp_pos[2])

    def decided(self, action: np.ndarray, expert) -> bool:
        return action[6] > 0.5


class _BookProbe:
    label = "the book bottoms out"
    height_label = "book bottom above the board (mm)"
    decision_label = "release"
    tail = 6

    def __init__(self, task) -> None:
        self.t = task

    def truth(self) -> float:
        return self.t.contact_force(self.t.book_geom, self.t.floor_geom)

    def height(self) -> float:
        return self.t.book_bottom() - self.t.floor_z

    def decided(self, action: np.ndarray, expert) -> bool:
        return action[6] < 0.5


class _HanoiProbe:
    label = "the ring lands on the pole top"
    height_label = "ring bottom above the pole top (mm)"
    decision_label = "back off, re-centre"
    tail = 25

    def __init__(self, task) -> None:
        self.t = task

    def truth(self) -> float:
        return self.t.contact_force(self.t.ring_geoms, self.t.pole_geom)

    def height(self) -> float:
        return self.t.ring_bottom() - self.t.pole_top

    def decided(self, action: np.ndarray, expert) -> bool:
        return expert.backoffs > 0


_PROBES = {"towel_fold": _TowelProbe, "book_insertion": _BookProbe, "hanoi_ring": _HanoiProbe}


def plot(trace: EventTrace, path: str | Path) -> Path:
    """Save the wrench trace around the event, with the wrist frames just before it and at the decision."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k, d = trace.event_step, max(trace.decision_step, trace.event_step)
    lo = max(0, k - 15)
    t = np.array(trace.time[lo:])
    force = np.array(trace.force)
    fig = plt.figure(figsize=(11, 5.2))
    grid = fig.add_gridspec(2, 3, width_ratios=[2.2, 1, 1], height_ratios=[1.4, 1])
    ax = fig.add_subplot(grid[0, 0])
    for i, (name, width) in enumerate((("fx", 0.9), ("fy", 0.9), ("fz", 2.0))):
        ax.plot(t, force[lo:, i], lw=width, label=f"{name} (observed)")
    ax.plot(t, trace.truth[lo:], "k:", lw=1.2, label="privileged contact force")
    ax.axvline(trace.time[k], color="r", ls="--", lw=1, label=f"contact: {trace.label}")
    ax.axvline(trace.time[d], color="g", ls="--", lw=1, label=f"expert decides: {trace.decision_label}")
    ax.set_ylabel("force (N), end-effector frame")
    ax.legend(fontsize=7, loc="best")
    ax.set_title(f"{trace.task}: {trace.label}", fontsize=10)
    ax2 = fig.add_subplot(grid[1, 0], sharex=ax)
    ax2.plot(t, 1e3 * np.array(trace.height[lo:]), color="tab:purple")
    ax2.axvline(trace.time[k], color="r", ls="--", lw=1)
    ax2.axvline(trace.time[d], color="g", ls="--", lw=1)
    ax2.set_ylabel(trace.height_label, fontsize=8)
    ax2.set_xlabel("time (s)")
    before = k - 1
    for col, step, title in ((1, before, "wrist, before contact"), (2, d, "wrist, at the decision")):
        axi = fig.add_subplot(grid[:, col])
        axi.imshow(trace.images[step])
        axi.set_title(f"{title} (t = {trace.time[step]:.1f} s)\nfz = {force[step, 2]:+.1f} N", fontsize=9)
        axi.axis("off")
    change = float(np.abs(trace.images[d].astype(float) - trace.images[before].astype(float)).mean() / 255.0)
    typical = float(np.median([trace.image_change(s) for s in range(max(1, k - 10), k)]))
    fig.suptitle(
        f"wrist image change {100 * change:.1f}% (a typical approach step: {100 * typical:.1f}%) while fz goes "
        f"{force[before, 2]:+.1f} -> {force[d, 2]:+.1f} N; episode score {trace.score}",
        fontsize=9,
    )
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/figures", help="output directory for force_event_<task>.png")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for task in _PROBES:
        trace = record(task, seed=args.seed)
        path = plot(trace, Path(args.out) / f"force_event_{task}.png")
        print(
            f"{task}: event at step {trace.event_step}, decision at {trace.decision_step}, score {trace.score}: {path}"
        )


if __name__ == "__main__":
    main()
