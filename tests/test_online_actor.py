"""The policy bundle the sim evaluation runs: config overrides checked by name, common random numbers, the
image size of the env checked against the policy's (the actor's checkpoint swap: test_rollout_follow.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerobot_lift.online.bundle import ImageSizeMismatchError, PolicyBundle
from lerobot_lift.sim import make_env


@pytest.fixture(scope="module")
def checkpoints(book_stage_one):
    return (book_stage_one["stage1"],)


def test_overrides_are_checked_like_policy_flags_and_named_when_wrong(checkpoints):
    (a,) = checkpoints
    bundle = PolicyBundle.load(a, 0, overrides={"force_mode": "none"})
    assert bundle.policy.config.force_mode == "none" and bundle.saved_config.force_mode == "reactive"
    with pytest.raises(ValueError, match="forcemode"):  # misspelled: not a new attribute
        PolicyBundle.load(a, 0, overrides={"forcemode": "none"})
    with pytest.raises(ValueError, match=r"latency_offset L=99 must be in \[0, chunk_size="):
        PolicyBundle.load(a, 0, overrides={"latency_offset": 99})


def test_evaluation_repeats_exactly_and_leaves_the_global_rng_alone(checkpoints):
    """Common random numbers: the same checkpoint acts and scores the same, rollout for rollout."""
    from lerobot_lift.online.evaluate import evaluate_policy

    bundle = PolicyBundle.load(checkpoints[0], 0)
    actions: list[list] = []
    act = bundle.act
    bundle.act = lambda obs, task: actions[-1].append(act(obs, task)) or actions[-1][-1]
    torch.manual_seed(123)
    state = torch.random.get_rng_state()
    runs = []
    for _ in range(2):
        actions.append([])
        runs.append(evaluate_policy(bundle, "book_insertion", {"image_size": 32}, n_rollouts=2, max_steps=15))
    assert torch.equal(torch.random.get_rng_state(), state)
    assert len(actions[0]) == len(actions[1]) == sum(runs[0].steps)
    assert all(np.array_equal(x, y) for x, y in zip(actions[0], actions[1], strict=True))
    assert runs[0].steps == runs[1].steps and runs[0].scores == runs[1].scores
    assert not np.array_equal(actions[0][0], actions[0][runs[0].steps[0]])  # rollouts differ (seed + i)


def test_an_env_at_another_image_size_is_refused_naming_both_sizes(checkpoints):
    """A policy trained on 32 px images, evaluated on a 48 px env: an error, not a silent resize."""
    from lerobot_lift.online.evaluate import evaluate_policy

    bundle = PolicyBundle.load(checkpoints[0], 0)
    with pytest.raises(
        ImageSizeMismatchError, match=r"trained on 32x32 'wrist' images but the env renders 48x48"
    ):
        evaluate_policy(bundle, "book_insertion", {"image_size": 48}, n_rollouts=1, max_steps=2)
    bundle.check_env(make_env("book_insertion", image_size=32))  # the policy's own size passes
    bundle.check_env(make_env("book_insertion", obs_type="state"))  # no cameras, nothing to compare
