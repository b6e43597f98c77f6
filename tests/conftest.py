import os
from pathlib import Path

# Headless rendering and no hub: set before mujoco / huggingface are imported by any test.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")

import pytest


def pytest_xdist_auto_num_workers(config) -> int:
    """``-n logical`` / ``-n auto``: the cores this process may run on, counted by the thread rule's
    ``given_cores`` (the affinity and a container's CPU quota; psutil's count sees neither), at most 4."""
    import importlib.util

    # threads.py alone (a bottom module): importing the package would cost this process seconds.
    path = Path(__file__).resolve().parents[1] / "lerobot_lift" / "threads.py"
    spec = importlib.util.spec_from_file_location("_lift_thread_rule", path)
    rule = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rule)
    return max(1, min(rule.given_cores(), 4))


# Under pytest-xdist each worker is one of N processes on this machine: its torch and the processes its tests
# start get their share of the cores (lerobot_lift.threads, rule 2), or their OpenMP threads spin against
# each other's (a training step several times slower). The caller's OMP_NUM_THREADS still wins.
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))


@pytest.hookimpl(trylast=True)
def pytest_sessionstart(session) -> None:
    # At session start, not at this file's import: pytest-cov starts measuring a worker here, and importing
    # lerobot_lift before it would leave every module-level line of the package unmeasured.
    if _WORKERS > 1 and "OMP_NUM_THREADS" not in os.environ:
        from lerobot_lift import threads

        threads.apply_threads(threads.decide(share=_WORKERS, use_load=False))


@pytest.fixture(scope="session")
def book_stage_one(tmp_path_factory):
    """Shared by the suite: D_v (3 scripted handheld book episodes, 32 px) and an untrained tiny LIFT
    normalised by its stats, saved as a stage-one checkpoint. Read-only: copy before changing either."""
    from lift_test_utils import sim_dataset, untrained_stage_one

    root = tmp_path_factory.mktemp("book_stage_one")
    dv = sim_dataset(root / "dv", embodiment="handheld", episodes=3)
    return {"dv": dv, "stage1": untrained_stage_one(root / "stage1", dv)}


@pytest.fixture(scope="session")
def trivial_policy(tmp_path_factory) -> Path:
    """A tiny randomly initialised ACT policy (no pretrained backbone, nothing downloaded) for the lift env at
    64 px, saved to disk. Deterministic: the same observations give the same actions."""
    from lift_test_utils import tiny_act_policy

    return tiny_act_policy(tmp_path_factory.mktemp("act_policy"), task="hanoi_ring", image_size=64)


@pytest.fixture(autouse=True)
def _thread_state_restored():
    """An entry point's ``main()`` run in process pins this process's torch threads and sets
    ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` (``lerobot_lift.threads``): put back after each test, so that
    no test (nor a subprocess it starts) runs at the count another test left."""
    import sys

    saved = {var: os.environ.get(var) for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch is not None else None
    yield
    for var, value in saved.items():
        if value is None:
            os.environ.pop(var, None)
        else:
            os.environ[var] = value
    rule = sys.modules.get("lerobot_lift.threads")
    if rule is not None and rule._pinned is not None:
        rule._pinned = None
        if before is not None:
            torch.set_num_threads(before)
