"""LIFTPolicy (placeholder while the policy is being written)."""

from lerobot.policies.pretrained import PreTrainedPolicy

from lerobot_lift.policy.configuration_lift import LIFTConfig


class LIFTPolicy(PreTrainedPolicy):
    config_class = LIFTConfig
    name = "lift"
