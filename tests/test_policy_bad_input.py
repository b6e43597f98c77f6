"""Issue 2, test 6: bad force input is a clear error naming the key and the expected shape."""

import pytest
import torch

from lerobot_lift import LIFTPolicy
from lerobot_lift.policy.inputs import ForceInputError
from lerobot_lift.policy.processor_lift import make_lift_pre_post_processors
from lerobot_lift.policy.tiny import random_batch, tiny_lift_config


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return LIFTPolicy(tiny_lift_config())


@pytest.fixture
def batch(policy):
    return random_batch(policy.config, batch_size=2)


def test_missing_force_key_names_key_and_shape(policy, batch):
    del batch["observation.wrench"]
    for call in (lambda: policy.forward(batch), lambda: policy.predict_action_chunk(batch)):
        with pytest.raises(ForceInputError, match=r"'observation\.wrench'.*\(B, 10, 6\)"):
            call()
    policy.reset()
    with pytest.raises(ForceInputError, match=r"'observation\.wrench'.*\(B, 6\)"):
        policy.select_action(batch)


def test_missing_force_is_fine_when_force_mode_is_none(batch):
    policy = LIFTPolicy(tiny_lift_config(force_mode="none"))
    del batch["observation.wrench"]
    loss, info = policy.forward(batch)
    assert torch.isfinite(loss) and "loss_reactive" not in info
    assert policy.predict_action_chunk(batch).shape == (2, 10, 7)


@pytest.mark.parametrize("shape", [(2, 10, 3), (2, 10, 7), (2, 4, 6), (2, 6), (2, 10, 6, 1)])
def test_wrong_wrench_shape_for_training_names_expected_shape(policy, batch, shape):
    batch["observation.wrench"] = torch.zeros(shape)
    with pytest.raises(ForceInputError, match=r"'observation\.wrench' has shape .*expected \(B, 10, 6\)"):
        policy.forward(batch)


def test_wrong_wrench_width_at_a_control_step(policy, batch):
    batch["observation.wrench"] = torch.zeros(2, 3)
    policy.reset()
    with pytest.raises(ForceInputError, match=r"'observation\.wrench' has shape \(2, 3\); expected \(B, 6\)"):
        policy.select_action(batch)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_wrench_is_rejected_where_force_is_claimed(policy, batch, bad):
    batch["observation.wrench"][1, 4, 2] = bad
    with pytest.raises(ForceInputError, match=r"'observation\.wrench' has NaN or Inf in 1 frame.*sample 1"):
        policy.forward(batch)
    # A vision-only sample's placeholder is never read, so it is not an error there.
    batch["has_force"] = torch.tensor([1.0, 0.0])
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)


def test_processor_rejects_bad_wrench_before_normalisation(policy):
    pre, _ = make_lift_pre_post_processors(policy.config, dataset_stats=None)
    obs = {
        "observation.images.wrist": torch.rand(3, 32, 32),
        "observation.state": torch.zeros(8),
        "observation.wrench": torch.zeros(5),
        "task": "insert the book",
    }
    with pytest.raises(ForceInputError, match=r"'observation\.wrench' has shape \(1, 5\)"):
        pre(obs)
    del obs["observation.wrench"]
    with pytest.raises(ForceInputError, match=r"needs 'observation\.wrench'"):
        pre(obs)


def _meta(root, with_wrench: bool):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    features = {
        "observation.images.wrist": {"dtype": "image", "shape": (32, 32, 3), "names": ["h", "w", "c"]},
        "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
    }
    if with_wrench:
        features["observation.wrench"] = {"dtype": "float32", "shape": (6,), "names": None}
    return LeRobotDatasetMetadata.create(
        "local/vision", fps=10, root=root, use_videos=False, features=features
    )


def test_a_dataset_without_a_wrench_is_refused_when_the_policy_is_made(tmp_path):
    """`--policy.type=lift` on a vision-only dataset: an error at make_policy naming the fix, not at forward."""
    from lerobot.policies.factory import make_policy

    from lerobot_lift import LIFTConfig
    from lerobot_lift.policy.tiny import TINY_SETTINGS

    meta = _meta(tmp_path / "vision", with_wrench=False)
    with pytest.raises(
        ForceInputError, match=r"force_mode='reactive'.*'observation\.wrench'.*lift-convert-vision"
    ):
        make_policy(LIFTConfig(**TINY_SETTINGS), ds_meta=meta)
    with pytest.raises(ForceInputError, match="force_mode=none"):
        make_policy(LIFTConfig(**TINY_SETTINGS, force_mode="single_frame"), ds_meta=meta)
    assert not make_policy(LIFTConfig(**TINY_SETTINGS, force_mode="none"), ds_meta=meta).config.uses_force
    with_wrench = make_policy(
        LIFTConfig(**TINY_SETTINGS), ds_meta=_meta(tmp_path / "force", with_wrench=True)
    )
    assert "observation.wrench" in with_wrench.config.input_features


@pytest.mark.parametrize("bad", [0.7, 2.0, -1.0, float("nan")])
def test_has_force_other_than_0_or_1_is_refused_by_name(policy, batch, bad):
    # Not thresholded: NaN would otherwise count as "no force" and 0.7 as force.
    batch["has_force"] = torch.tensor([1.0, bad])
    with pytest.raises(ForceInputError, match=r"'has_force' must be 0 or 1, found .* \(first at sample 1\)"):
        policy.forward(batch)
    batch["has_force"] = torch.tensor([True, False])  # a bool mask is fine
    assert torch.isfinite(policy.forward(batch)[0])


@pytest.mark.parametrize("with_has_force", [True, False])
def test_wrench_batch_size_differing_from_the_action_batch_blames_the_wrench(policy, batch, with_has_force):
    # A wrench batch of 1 must not be broadcast to every sample, nor the error blame has_force.
    batch["observation.wrench"] = batch["observation.wrench"][:1]
    if not with_has_force:
        del batch["has_force"]
    with pytest.raises(
        ForceInputError, match=r"'observation\.wrench' has batch size 1 .* but 'action' has batch size 2"
    ):
        policy.forward(batch)
    del batch["action"]
    with pytest.raises(
        ForceInputError, match=r"'observation\.wrench' has batch size 1 .* 'observation\.state'"
    ):
        policy.predict_action_chunk(batch)


@pytest.mark.parametrize("value, dtype", [(1e300, torch.float64), (1e36, torch.float32)])
def test_a_wrench_beyond_any_sensors_range_is_refused(policy, batch, value, dtype):
    # 1e300 is finite in float64 but Inf in the float32 model; 1e36 is finite in float32 but NaN in the loss.
    batch["observation.wrench"] = batch["observation.wrench"].to(dtype)
    batch["observation.wrench"][1, 3, 0] = value
    with pytest.raises(
        ForceInputError, match=r"'observation\.wrench' has values beyond any sensor's range.*sample 1"
    ):
        policy.forward(batch)
    batch["has_force"] = torch.tensor([1.0, 0.0])  # never read where no force is claimed
    assert torch.isfinite(policy.forward(batch)[0])


@pytest.mark.parametrize("dtype", [torch.bool, torch.complex64])
def test_a_wrench_of_bool_or_complex_dtype_is_refused(policy, batch, dtype):
    batch["observation.wrench"] = batch["observation.wrench"].to(dtype)
    with pytest.raises(ForceInputError, match=rf"'observation\.wrench' has dtype {dtype}"):
        policy.forward(batch)


def test_a_fractional_pad_mask_and_an_unknown_source_are_refused(policy, batch):
    batch["observation.wrench_is_pad"] = torch.full(batch["observation.wrench"].shape[:2], 0.5)
    with pytest.raises(ForceInputError, match=r"'observation\.wrench_is_pad' must be boolean.*0\.5"):
        policy.forward(batch)
    del batch["observation.wrench_is_pad"]
    batch["source"] = torch.tensor([0, 7])  # counted in neither per-source loss
    with pytest.raises(ForceInputError, match=r"'source' must be 0 \(D_v\) or 1 \(D_f\), found 7"):
        policy.forward(batch)


def test_zero_force_frames_are_refused_by_name(policy, batch):
    batch["observation.wrench"] = torch.zeros(2, 0, 6)
    with pytest.raises(
        ForceInputError, match=r"'observation\.wrench' has shape \(2, 0, 6\): no force frames"
    ):
        policy.predict_action_chunk(batch)
