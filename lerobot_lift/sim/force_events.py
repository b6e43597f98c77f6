"""Per task, the contact decision that the wrist image leaves ambiguous and the wrench resolves, as a pair.

Two worlds that differ only in the hidden quantity the decision hinges on, driven through the same actions (the
force-using expert's, recorded in the first world): at the moment the expert decides, their wrist images look
alike, while the wrench of one shows the contact and the other's does not.

- ``book_insertion``: the board 1 cm lower (and the neighbours 1 cm taller, so their tops stay put). In the
  first world the book has just bottomed out and the expert releases; in the second it still hangs 1 cm above the
  board, where releasing drops it and pushing on is what the first world punishes.
- ``hanoi_ring``: the ring 3 mm off the pole's axis or right over it (the same world, the second run without the
  first's aiming error). The ring hides the pole's top: in one run it lands on the top (blocked: lift and shift),
  in the other it slides down.
- ``towel_fold``: the table 5 mm lower. The fingertips touch the 6 mm sheet (close the jaws now) or still hover
  above it (closing would be an empty grasp).

``python -m lerobot_lift.sim.force_events --out docs/figures`` writes ``force_pair_<task>.png`` for all three.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from lerobot_lift.keys import ENV_PIXELS, ENV_WRENCH
from lerobot_lift.sim.env import LIFTEnv
from lerobot_lift.threads import pin_threads

IMAGE_SIZE = 96


@dataclass
class Run:
    """Per-step record of one world driven through the pair's actions."""

    label: str
    force: list[np.ndarray] = field(default_factory=list)  # observed wrench force (N), end-effector frame
    images: list[np.ndarray] = field(default_factory=list)  # wrist frames
    contact: list[float] = field(default_factory=list)  # privileged: the world pushes on the hand (N)


@dataclass
class ForcePair:
    task: str
    event: str  # what the contact is
    decision: str  # what the expert does on feeling it
    step: int  # the step of the decision (in both runs)
    touching: Run
    free: Run

    def image_difference(self) -> float:
        """Mean absolute difference of the two worlds' wrist images at the decision, fraction of full scale."""
        a, b = self.touching.images[self.step], self.free.images[self.step]
        return float(np.abs(a.astype(float) - b.astype(float)).mean() / 255.0)

    def typical_step_change(self) -> float:
        """Median change of the touching world's wrist image per step over the approach, same units."""
        imgs = self.touching.images
        lo = max(1, self.step - 10)
        return float(
            np.median(
                [
                    np.abs(imgs[s].astype(float) - imgs[s - 1].astype(float)).mean() / 255.0
                    for s in range(lo, self.step)
                ]
            )
        )

    def force_difference(self) -> float:
        """Norm of the difference of the two observed forces at the decision (N)."""
        return float(np.linalg.norm(self.touching.force[self.step] - self.free.force[self.step]))


def _shifted_world(task: str, world):
    """The world with the hidden quantity shifted away from contact and everything in view kept in place."""
    if task == "book_insertion":
        return replace(
            world,
            floor_z=world.floor_z - 0.01,
            neighbour_heights=tuple(h + 0.01 for h in world.neighbour_heights),
        )
    if task == "towel_fold":
        return replace(world, table_z=world.table_z - 0.005, start_above=world.start_above + 0.005)
    raise ValueError(task)


def _decided(task: str, action: np.ndarray, expert) -> bool:
    if task == "book_insertion":
        return action[6] < 0.5  # release
    if task == "towel_fold":
        return action[6] > 0.5  # close
    return expert.landings > 0  # felt the pole top


def record_pair(task: str, seed: int = 0, max_steps: int = 200) -> ForcePair:
    """Run the expert in the episode's world until its contact decision, then the same actions in the other world."""
    from lerobot_lift.sim.experts import HanoiExpert, make_expert

    env = LIFTEnv(task, image_size=IMAGE_SIZE, wrench_noise_std=0.05)
    if task == "hanoi_ring":
        # Perfect perception plus a deliberate 3 mm aiming error: the first descent lands on the pole top.
        expert = HanoiExpert(approach_error=(0.003, 0.0), perception_scale=0.0)
    else:
        expert = make_expert(task, perception_scale=0.0)
    obs, _ = env.reset(seed=seed)
    world = env.lift_task.world
    touching, actions, step = Run("A"), [], -1
    for k in range(max_steps):
        _append(touching, env, obs)
        action = expert.act(env)
        if _decided(task, action, expert):
            step = k
            break
        actions.append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    if step < 0:
        raise RuntimeError(f"{task}: the expert never made its contact decision in {max_steps} steps")
    free = Run("B")
    if task == "hanoi_ring":
        # The same world and start, the same expert without the aiming error: over the pole, it slides down.
        aligned = HanoiExpert(perception_scale=0.0)
        obs, _ = env.reset(seed=seed)
        for _ in range(step):
            _append(free, env, obs)
            obs = env.step(aligned.act(env))[0]
    else:
        obs, _ = env.reset(seed=seed, options={"world": _shifted_world(task, world)})
        for action in actions:
            _append(free, env, obs)
            obs = env.step(action)[0]
    _append(free, env, obs)
    env.close()
    labels = {
        "book_insertion": ("the book bottoms out", "release"),
        "hanoi_ring": ("the ring lands on the pole top", "lift, shift towards the pole"),
        "towel_fold": ("the fingertips touch the towel", "close the jaws"),
    }
    return ForcePair(task, *labels[task], step, touching, free)


def _append(run: Run, env: LIFTEnv, obs: dict) -> None:
    run.force.append(np.asarray(obs[ENV_WRENCH][:3], float))
    run.images.append(obs[ENV_PIXELS]["wrist"])
    run.contact.append(env.lift_task.hand_contact_force())


def plot(pair: ForcePair, path: str | Path) -> Path:
    """Save the pair: the two wrist images at the decision and the two worlds' force traces."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(11, 4.6))
    grid = fig.add_gridspec(1, 3, width_ratios=[1, 1, 2.2])
    k = pair.step
    for col, run in enumerate((pair.touching, pair.free)):
        ax = fig.add_subplot(grid[0, col])
        ax.imshow(run.images[k])
        state = "in contact" if run.contact[k] > 0.5 else "no contact"
        ax.set_title(f"world {'AB'[col]}: {state}\n|f| = {np.linalg.norm(run.force[k]):.1f} N", fontsize=9)
        ax.axis("off")
    ax = fig.add_subplot(grid[0, 2])
    t = np.arange(k + 1) / 10.0
    lo = max(0, k - 20)
    for run, style in ((pair.touching, "-"), (pair.free, "--")):
        force = np.array(run.force[: k + 1])
        ax.plot(t[lo:], force[lo:, 2], style, color="tab:blue", lw=1.6, label=f"fz, world {run.label}")
        ax.plot(
            t[lo:],
            np.linalg.norm(force[lo:], axis=1),
            style,
            color="tab:red",
            lw=1.0,
            label=f"|f|, world {run.label}",
        )
    ax.axvline(t[k], color="g", ls=":", lw=1.2, label=f"expert: {pair.decision}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("observed force (N), end-effector frame")
    ax.legend(fontsize=7, loc="best")
    ax.set_title(f"{pair.task}: {pair.event}", fontsize=10)
    fig.suptitle(
        f"the two wrist images differ by {100 * pair.image_difference():.1f}% (one approach step changes the image "
        f"{100 * pair.typical_step_change():.1f}%); their forces by {pair.force_difference():.1f} N",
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
    parser.add_argument("--out", default="docs/figures", help="output directory for force_pair_<task>.png")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    pin_threads()
    for task in ("towel_fold", "book_insertion", "hanoi_ring"):
        pair = record_pair(task, seed=args.seed)
        path = plot(pair, Path(args.out) / f"force_pair_{task}.png")
        print(
            f"{task}: decision at step {pair.step}; images differ {100 * pair.image_difference():.1f}% "
            f"(typical step {100 * pair.typical_step_change():.1f}%), forces {pair.force_difference():.1f} N: {path}"
        )


if __name__ == "__main__":
    main()
