"""LIFT's DAgger through LeRobot's ``lerobot-rollout``: the ``lift_dagger`` strategy and the sim's operator.

Importing this package registers ``--strategy.type=lift_dagger`` and ``--teleop.type=lift_sim_operator``;
LeRobot's plugin discovery imports it through the ``lerobot_policy_lift`` module (see ``docs/online.md``).
"""

from lerobot_lift.rollout.corrections import CorrectionDataset
from lerobot_lift.rollout.sim_operator import LIFTSimOperator, LIFTSimOperatorConfig
from lerobot_lift.rollout.strategy import LIFTDAggerStrategy, LIFTDAggerStrategyConfig

__all__ = [
    "CorrectionDataset",
    "LIFTDAggerStrategy",
    "LIFTDAggerStrategyConfig",
    "LIFTSimOperator",
    "LIFTSimOperatorConfig",
]
