# LeRobot's plugin discovery imports this module by distribution name (``lerobot_policy_*``); it registers
# the ``lift`` policy and env types and, for lerobot-rollout, the ``lift_dagger`` strategy.
import lerobot_lift.rollout  # noqa: F401
