"""LIFT: Late Reactive Injection of Force for VLA post-training, as a LeRobot plugin.

Importing this package registers, with LeRobot's registries:
- the ``lift`` policy type (``LIFTConfig`` / ``LIFTPolicy``, wrapping LeRobot's pi0.5) and its
  processor steps (needed when a saved pipeline is loaded);
- the ``lift`` env type (the MuJoCo towel / book / Hanoi tasks) and the gymnasium ids;

It changes no name of LeRobot's: the few patches (:mod:`lerobot_lift.compat`) apply where LIFT runs.
"""

from lerobot_lift import wrench_state as _wrench_state  # noqa: F401  # registers lift_wrench_from_state
from lerobot_lift.policy import processor_lift as _processor_lift  # noqa: F401  # registers processor steps
from lerobot_lift.policy.configuration_lift import LIFTConfig
from lerobot_lift.policy.modeling_lift import LIFTPolicy
from lerobot_lift.sim import lerobot_env as _lerobot_env  # noqa: F401  # registers env type "lift"

__all__ = ["LIFTConfig", "LIFTPolicy"]
__version__ = "0.1.0"
