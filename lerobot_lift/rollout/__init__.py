"""LIFT on real robots through LeRobot's ``lerobot-rollout``: the ``lift_dagger`` strategy.

Importing this package registers ``--strategy.type=lift_dagger``; LeRobot's plugin discovery imports it
through the ``lerobot_policy_lift`` module (see ``docs/online.md``).
"""

from lerobot_lift.rollout.corrections import CorrectionDataset
from lerobot_lift.rollout.strategy import LIFTDAggerStrategy, LIFTDAggerStrategyConfig

__all__ = ["CorrectionDataset", "LIFTDAggerStrategy", "LIFTDAggerStrategyConfig"]
