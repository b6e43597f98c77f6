"""What LIFT tells LeRobot 0.7's inference stack: RTC, chunk serving, queued actions, unsupported pi0.5 options."""

import pytest
import torch
from lerobot.policies.chunk import ExecutionMode
from lerobot.policies.rtc.configuration_rtc import RTCConfig

from lerobot_lift import LIFTPolicy
from lerobot_lift.policy.tiny import random_batch, tiny_lift_config


@pytest.fixture(scope="module")
def policies():
    torch.manual_seed(0)
    return {
        mode: LIFTPolicy(tiny_lift_config(force_mode=mode))
        for mode in ("reactive", "newest_frame", "single_frame", "none")
    }


def _step(policy, batch, t: int) -> torch.Tensor:
    step = dict(batch)
    if policy.config.uses_force:
        step["observation.wrench"] = batch["observation.wrench"][:, t]
    return policy.select_action(step)


def test_only_the_vision_only_mode_advertises_rtc(policies):
    assert [policies[m].supports_rtc() for m in ("reactive", "single_frame", "none")] == [False, False, True]


def test_a_refreshing_mode_is_served_one_refreshed_action_per_request_and_the_others_by_chunk(policies):
    for mode in ("reactive", "newest_frame"):  # both refresh every action inside select_action
        spec = policies[mode].chunk_inference_spec()
        assert (spec.execution_steps, spec.prediction_steps, spec.modes) == (1, 10, (ExecutionMode.CHUNK,))
        assert spec.retains_session_state and policies[mode].serves_steps
    single = policies["single_frame"].chunk_inference_spec()
    assert single.modes == (ExecutionMode.CHUNK,) and single.prediction_steps == 10
    assert not policies["single_frame"].serves_steps
    none = policies["none"].chunk_inference_spec()
    assert ExecutionMode.RTC_GUIDED in none.modes


def test_a_served_step_is_select_actions_action_and_the_served_state_may_carry_the_wrench(policies):
    """``serve_step`` is the next refreshed action (the chunk repeats it); a served state named with the wrench's
    components is admitted and split before the preprocessor, as the sim robot and a robot report it."""
    from lerobot.inference import FeatureSpec

    policy = policies["reactive"]
    batch = random_batch(policy.config, 1)
    step = {**batch, "observation.wrench": batch["observation.wrench"][:, 0]}
    policy.reset()
    torch.manual_seed(3)
    served = policy.serve_step(step)
    policy.reset()
    torch.manual_seed(3)
    assert served.shape == (1, 10, 7) and torch.equal(served[:, 0], policy.select_action(step))
    assert torch.equal(served[:, 0], served[:, -1])

    state_dim = policy.config.input_features["observation.state"].shape[0]
    names = (*(f"j{i}" for i in range(state_dim)), "fx", "fy", "fz", "tx", "ty", "tz")

    def spec(name, ft):
        if ft.type.value == "VISUAL":  # served channel last, as a camera gives it
            return FeatureSpec(name, (*ft.shape[1:], ft.shape[0]), "uint8", kind="rgb", semantics="t")
        return FeatureSpec(name, tuple(ft.shape), "float32", semantics="t")

    cameras = [
        spec(n, ft) for n, ft in policy.config.input_features.items() if n.startswith("observation.images")
    ]
    features = (
        *cameras,
        FeatureSpec("observation.state", (len(names),), "float32", names=names, semantics="t"),
    )
    policy.validate_chunk_input_features(features)
    wire = {"observation.state": torch.arange(len(names), dtype=torch.float32)[None]}
    split = policy.served_batch(wire)
    assert torch.equal(split["observation.state"], wire["observation.state"][:, :state_dim])
    assert torch.equal(split["observation.wrench"], wire["observation.state"][:, state_dim:])
    with pytest.raises(ValueError, match="must exactly match policy input_features"):
        policy.validate_chunk_input_features(features[:-1])  # no state at all: LeRobot's own refusal


@pytest.mark.parametrize("mode", ["reactive", "single_frame"])
def test_rtc_arguments_are_an_error_where_they_would_be_ignored(policies, mode):
    policy = policies[mode]
    batch = random_batch(policy.config, 1)
    with pytest.raises(ValueError, match=r"\['inference_delay', 'prev_chunk_left_over'\]"):
        policy.predict_action_chunk(batch, inference_delay=2, prev_chunk_left_over=torch.zeros(1, 5, 7))
    assert policy.predict_action_chunk(batch, inference_delay=None).shape == (1, 10, 7)  # unset is fine


@pytest.mark.parametrize("mode", ["reactive", "newest_frame"])
def test_queued_actions_count_and_drop_the_reactive_chunk(policies, mode):
    policy = policies[mode]
    policy.reset()
    batch = random_batch(policy.config, 2)
    assert policy.count_queued_actions() == 0
    for t in range(3):
        _step(policy, batch, t)
    assert policy.count_queued_actions() == 10 - 3
    started = policy.runtime.chunks_started
    policy.drop_queued_actions()
    assert policy.count_queued_actions() == 0
    _step(policy, batch, 0)
    assert policy.runtime.chunks_started == started + 1  # a fresh chunk, not the dropped one's step 3
    assert policy.count_queued_actions() == 9
    policy.reset(env_indices=[1])  # one env starts a new chunk next step: no step left to serve from this one
    assert policy.count_queued_actions() == 0


@pytest.mark.parametrize("mode", ["single_frame", "none"])
def test_queued_actions_of_the_chunked_modes_are_pi05s_queue(policies, mode):
    policy = policies[mode]
    policy.reset()
    batch = random_batch(policy.config, 2)
    _step(policy, batch, 0)
    assert policy.count_queued_actions() == 9
    policy.drop_queued_actions()
    assert policy.count_queued_actions() == 0


@pytest.mark.parametrize(
    ("field", "value"),
    [("use_visual_memory", True), ("use_proprioceptive_memory", True), ("rtc_training_max_delay", 2)],
)
def test_pi05_options_lift_does_not_implement_are_refused_by_name(field, value):
    with pytest.raises(ValueError, match=rf"LIFT does not support pi0\.5's {field}="):
        tiny_lift_config(**{field: value})


def test_rtc_config_is_refused_with_force_and_accepted_vision_only():
    with pytest.raises(ValueError, match=r"rtc_config\.enabled"):
        tiny_lift_config(rtc_config=RTCConfig(enabled=True))
    assert tiny_lift_config(force_mode="none", rtc_config=RTCConfig(enabled=True)).rtc_config.enabled


def test_old_tokenizer_name_still_sets_the_tokenizer():
    config = tiny_lift_config(tokenizer_name="some/tokenizer")
    assert config.text_tokenizer_name == "some/tokenizer" and config.tokenizer_name is None


def test_fused_adamw_follows_pi05s_option():
    assert tiny_lift_config(optimizer_fused=True).get_optimizer_preset().fused is True
