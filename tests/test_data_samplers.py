"""Test groups 1 and 2: the symmetric and adaptive samplers, plus resume, sharding and the loss feed."""

import itertools
import math

import numpy as np
import pytest
import torch
from accelerate.data_loader import BatchSamplerShard

from lerobot_lift.data import feedback
from lerobot_lift.data.growing import GrowingLeRobotDataset
from lerobot_lift.data.mixing import LIFTMixedDataset
from lerobot_lift.data.recorder import ForceEpisodeRecorder
from lerobot_lift.data.samplers import (
    AdaptiveMixSampler,
    SourceLossWindows,
    SymmetricMixSampler,
    adaptive_online_weight,
)
from lerobot_lift.data.synthetic import make_force_dataset, make_vision_dataset, record_force_episode

CAMS = {"wrist": (8, 8, 3)}
DV_LENGTHS = (30, 25, 20)
DF_LENGTHS = (10, 12)


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    root = tmp_path_factory.mktemp("samplers")
    dv = make_vision_dataset(root / "dv", DV_LENGTHS, cameras=CAMS)
    make_force_dataset(root / "df", DF_LENGTHS, cameras=CAMS)
    return LIFTMixedDataset(dv, GrowingLeRobotDataset("synthetic/d_f", root / "df", video_backend="pyav"))


def batches(sampler, batch_size, n):
    it = iter(sampler)
    return [list(itertools.islice(it, batch_size)) for _ in range(n)]


def is_online(mixed, indices):
    return np.asarray(indices) >= mixed.online_offset


# ----- 1. Symmetric -----------------------------------------------------------------------------------


def test_symmetric_10000_draws_fraction_and_exact_16_16_batches(mixed):
    sampler = SymmetricMixSampler(mixed, 32, seed=0)
    draws = list(itertools.islice(iter(sampler), 10_000))
    offline_fraction = 1.0 - is_online(mixed, draws).mean()
    assert abs(offline_fraction - 0.5) <= 0.02
    full_batches = np.asarray(draws[: (10_000 // 32) * 32]).reshape(-1, 32)
    online_per_batch = is_online(mixed, full_batches).sum(axis=1)
    assert (online_per_batch == 16).all()


@pytest.mark.parametrize(
    ("ratio", "batch_size", "expected"),
    [(0.25, 8, [2, 2, 2, 2]), (0.0, 4, [0, 0, 0, 0]), (1.0, 4, [4, 4, 4, 4]), (0.5, 7, [3, 4, 3, 4])],
)
def test_symmetric_configurable_ratio(mixed, ratio, batch_size, expected):
    # 0.5 of 7 is 3.5: floor((g+1)*3.5) - floor(g*3.5) gives 3, 4, 3, 4 (14 of 28 over four batches).
    sampler = SymmetricMixSampler(mixed, batch_size, online_ratio=ratio, seed=3)
    counts = [int(is_online(mixed, b).sum()) for b in batches(sampler, batch_size, 4)]
    assert counts == expected


def test_samplers_are_episode_aware(mixed):
    drop = 3
    sampler = SymmetricMixSampler(mixed, 16, seed=1, drop_n_last_frames=drop)
    draws = np.asarray(list(itertools.islice(iter(sampler), 4000)))
    offline, online = draws[~is_online(mixed, draws)], draws[is_online(mixed, draws)] - mixed.online_offset

    def valid(lengths):
        ends = np.cumsum(lengths)
        return {int(f) for start, end in zip(ends - lengths, ends) for f in range(start, end - drop)}

    assert set(offline.tolist()) == valid(np.asarray(DV_LENGTHS))
    assert set(online.tolist()) <= valid(np.asarray(DF_LENGTHS))
    # The offline stream is LeRobot's shuffled epochs: each valid frame exactly once per epoch.
    n_valid = len(valid(np.asarray(DV_LENGTHS)))
    assert sorted(offline[:n_valid].tolist()) == sorted(valid(np.asarray(DV_LENGTHS)))


# ----- 2. Adaptive ------------------------------------------------------------------------------------

# Worked by hand from w_on = exp(a*l_on) / (exp(a*l_on) + exp(l_off)), a = 1.5:
#   equal losses 1, 1:     e^1.5 / (e^1.5 + e^1)   = 4.481689 / 7.199971 = 0.622459
#   online higher .5, 1:   e^1.5 / (e^1.5 + e^0.5) = 4.481689 / 6.130410 = 0.731059
#   clip high .1, 2:       e^3 / (e^3 + e^0.1)     = 20.08554 / 21.19071 = 0.947846 -> 0.8
#   clip low 2, .1:        e^0.15 / (e^0.15 + e^2) = 1.161834 / 8.550890 = 0.135873 -> 0.2
EQUAL = 0.622459331
ONLINE_HIGHER = 0.731058579


@pytest.mark.parametrize(
    ("l_off", "l_on", "expected"),
    [(1.0, 1.0, EQUAL), (0.5, 1.0, ONLINE_HIGHER), (0.1, 2.0, 0.8), (2.0, 0.1, 0.2)],
    ids=["equal", "online_higher", "clip_high", "clip_low"],
)
def test_adaptive_formula_by_hand(l_off, l_on, expected):
    assert adaptive_online_weight(l_off, l_on) == pytest.approx(expected, abs=1e-8)


def test_adaptive_formula_does_not_overflow():
    assert adaptive_online_weight(1e6, 0.0) == 0.2
    assert adaptive_online_weight(0.0, 1e6) == 0.8


def publish_steps(sampler, n, l_off, l_on):
    """n learner steps: losses published through the feed, then the next batch drawn (one commit each)."""
    it = iter(sampler)
    for _ in range(n):
        feedback.publish_source_losses({"loss_offline": l_off, "loss_online": l_on})
        list(itertools.islice(it, sampler.batch_size))


def test_adaptive_sampler_ratio_from_published_losses(mixed):
    sampler = AdaptiveMixSampler(mixed, 16, seed=0)
    try:
        assert sampler.current_w_on() == 0.5  # no loss yet: initial_w_on
        publish_steps(sampler, 5, 1.0, 1.0)
        assert sampler.current_w_on() == pytest.approx(EQUAL, abs=1e-8)
        publish_steps(sampler, 200, 0.5, 1.0)
        assert sampler.current_w_on() == pytest.approx(ONLINE_HIGHER, abs=1e-8)
        publish_steps(sampler, 200, 0.1, 2.0)
        assert sampler.current_w_on() == 0.8
        publish_steps(sampler, 200, 2.0, 0.1)
        assert sampler.current_w_on() == 0.2
    finally:
        sampler.close()


def test_adaptive_window_forgets_after_200_steps(mixed):
    sampler = AdaptiveMixSampler(mixed, 4, seed=0)
    try:
        publish_steps(sampler, 200, 0.5, 1.0)
        assert sampler.current_w_on() == pytest.approx(ONLINE_HIGHER, abs=1e-8)
        publish_steps(sampler, 199, 1.0, 1.0)
        # One old step left in the window: l_off = (0.5 + 199 * 1.0) / 200 = 0.9975, l_on = 1.0
        #   e^1.5 / (e^1.5 + e^0.9975) = 4.481689 / (4.481689 + 2.711493) = 0.623047
        assert sampler.window_means() == pytest.approx((0.9975, 1.0))
        assert sampler.current_w_on() == pytest.approx(0.623046660, abs=1e-8)
        publish_steps(sampler, 1, 1.0, 1.0)
        assert sampler.window_means() == pytest.approx((1.0, 1.0))
        assert sampler.current_w_on() == pytest.approx(EQUAL, abs=1e-8)
    finally:
        sampler.close()


def test_adaptive_realised_fraction_follows_w_on(mixed):
    sampler = AdaptiveMixSampler(mixed, 32, seed=5, subscribe=False)
    sampler.record_losses(0.5, 1.0)
    draws = list(itertools.islice(iter(sampler), 10_000))
    # Each sample is online with probability w_on = 0.731059 (std of the mean over 10k draws: 0.0044).
    assert abs(is_online(mixed, draws).mean() - ONLINE_HIGHER) <= 0.02


def test_loss_window_counts_a_step_once_and_keeps_gaps():
    windows = SourceLossWindows(window=3)
    windows.publish({"loss_offline": 9.0})
    windows.publish({"loss_offline": 1.0, "loss_online": 2.0})  # same step published twice: last wins
    assert windows.commit() and not windows.commit()
    windows.publish({"loss_offline": 3.0})  # a step without online samples
    windows.commit()
    assert windows.mean("loss_offline") == 2.0 and windows.mean("loss_online") == 2.0
    for _ in range(3):
        windows.publish({"loss_offline": 5.0})
        windows.commit()
    assert windows.mean("loss_online") is None and windows.mean("loss_offline") == 5.0


def test_feed_publish_subscribe_unsubscribe():
    seen = []
    unsubscribe = feedback.subscribe(seen.append)
    feedback.publish_source_losses(
        {"loss_offline": torch.tensor(0.25), "loss_online": float("nan"), "loss": 7}
    )
    unsubscribe()
    unsubscribe()  # idempotent
    feedback.publish_source_losses({"loss_offline": 1.0})
    assert seen == [{"loss_offline": 0.25}]


# ----- Resume, sharding, empty D_f --------------------------------------------------------------------


def run_prefetched(sampler, steps, lookahead, losses=None, start=0):
    """Consume `steps` batches the way a DataLoader does: `lookahead` batches drawn ahead of training."""
    it = iter(sampler)
    queue = [list(itertools.islice(it, sampler.batch_size)) for _ in range(lookahead + 1)]
    consumed = []
    for step in range(start, start + steps):
        consumed.append((queue.pop(0), sampler.batch_record(step).w_on))
        if losses is not None and isinstance(sampler, AdaptiveMixSampler):
            sampler.record_losses(*losses(step))
        queue.append(list(itertools.islice(it, sampler.batch_size)))
    return consumed


@pytest.mark.parametrize("kind", ["symmetric", "adaptive"])
@pytest.mark.parametrize("lookahead", [0, 3])
def test_resume_is_exact(mixed, kind, lookahead):
    def make():
        if kind == "symmetric":
            return SymmetricMixSampler(mixed, 8, seed=11)
        return AdaptiveMixSampler(mixed, 8, seed=11, window=5, subscribe=False)

    def losses(step):
        return (1.0 + 0.1 * math.sin(step), 0.5 + 0.3 * math.cos(step))

    reference = run_prefetched(make(), 40, lookahead, losses)
    first = make()
    run_prefetched(first, 17, lookahead, losses)
    state = first.state_dict(consumed_batches=17)
    resumed = make()
    resumed.load_state_dict(state)
    assert run_prefetched(resumed, 23, lookahead, losses, start=17) == reference[17:]


def test_sharded_ranks_split_the_global_sequence(mixed):
    world = [SymmetricMixSampler(mixed, 8, seed=2) for _ in range(2)]
    shards = [
        iter(BatchSamplerShard(torch.utils.data.BatchSampler(s, 8, False), num_processes=2, process_index=r))
        for r, s in enumerate(world)
    ]
    per_rank = [[next(shard) for _ in range(10)] for shard in shards]
    reference = batches(SymmetricMixSampler(mixed, 8, seed=2), 8, 20)
    assert per_rank[0] == reference[0::2] and per_rank[1] == reference[1::2]
    assert all(is_online(mixed, b).sum() == 4 for rank in per_rank for b in rank)


def test_empty_online_dataset_then_first_episode(tmp_path):
    dv = make_vision_dataset(tmp_path / "dv", (6,), cameras=CAMS)
    make_force_dataset(tmp_path / "df", (), cameras=CAMS)
    mixed = LIFTMixedDataset(
        dv, GrowingLeRobotDataset("synthetic/d_f", tmp_path / "df", video_backend="pyav")
    )
    sampler = SymmetricMixSampler(mixed, 4, seed=0)
    it = iter(sampler)
    first = list(itertools.islice(it, 4))
    assert not is_online(mixed, first).any()  # nothing online to draw yet
    with ForceEpisodeRecorder.open(tmp_path / "df") as rec:
        record_force_episode(rec, 0, 5, cameras=CAMS)
    second = list(itertools.islice(it, 4))
    assert is_online(mixed, second).sum() == 2
    assert mixed[second[int(np.flatnonzero(is_online(mixed, second))[0])]]["source"].item() == 1


def test_state_names_the_offline_epoch_that_lerobot_train_reads_on_resume(mixed):
    sampler = SymmetricMixSampler(mixed, 8, seed=3)
    assert sampler.offline_frames == sum(DV_LENGTHS) == 75
    it = iter(sampler)
    for _ in range(8 * 25):  # 4 offline samples per batch: 100 offline frames, into the second epoch
        next(it)
    state = sampler.state_dict()
    assert state["offline_cursor"] == 100 and state["epoch"] == 1
