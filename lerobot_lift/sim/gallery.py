"""The two embodiments' wrist views of each task, side by side: ``python -m lerobot_lift.sim.gallery --out docs/figures``.

The stage-one handheld device and the stage-two robot see the same episode through different cameras (pose, lens,
no arm in view): the embodiment gap that stage-two post-training has to bridge.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from lerobot_lift.keys import ENV_PIXELS
from lerobot_lift.sim.env import LIFTEnv
from lerobot_lift.sim.layout import EMBODIMENTS
from lerobot_lift.sim.registration import TASK_NAMES
from lerobot_lift.threads import pin_threads


def embodiment_views(size: int = 96, seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """``{task: {embodiment: wrist image at reset}}`` for the same seed (the same world and start)."""
    views: dict[str, dict[str, np.ndarray]] = {}
    for task in TASK_NAMES:
        views[task] = {}
        for embodiment in EMBODIMENTS:
            env = LIFTEnv(task, image_size=size, embodiment=embodiment)
            obs, _ = env.reset(seed=seed)
            views[task][embodiment] = obs[ENV_PIXELS]["wrist"]
            env.close()
    return views


def save_grid(views: dict[str, dict[str, np.ndarray]], path: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(EMBODIMENTS), len(views), figsize=(3 * len(views), 3.2 * len(EMBODIMENTS)))
    for col, (task, by_embodiment) in enumerate(views.items()):
        for row, embodiment in enumerate(EMBODIMENTS):
            ax = axes[row, col]
            ax.imshow(by_embodiment[embodiment])
            ax.set_title(f"{task}, {embodiment}", fontsize=9)
            ax.axis("off")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/figures")
    parser.add_argument("--size", type=int, default=96)
    args = parser.parse_args()
    pin_threads()
    print(save_grid(embodiment_views(args.size), Path(args.out) / "embodiments.png"))


if __name__ == "__main__":
    main()
