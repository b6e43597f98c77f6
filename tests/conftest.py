import os

# Headless rendering and no hub: set before mujoco / huggingface are imported by any test.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")

import pytest


@pytest.fixture(scope="session")
def book_stage_one(tmp_path_factory):
    """Shared by the suite: D_v (3 scripted handheld book episodes, 32 px) and an untrained tiny LIFT
    normalised by its stats, saved as a stage-one checkpoint. Read-only: copy before changing either."""
    from lift_test_utils import sim_dataset, untrained_stage_one

    root = tmp_path_factory.mktemp("book_stage_one")
    dv = sim_dataset(root / "dv", embodiment="handheld", episodes=3)
    return {"dv": dv, "stage1": untrained_stage_one(root / "stage1", dv)}
