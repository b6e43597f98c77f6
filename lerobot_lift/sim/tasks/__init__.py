"""The paper's three tasks, by name."""

from lerobot_lift.sim.tasks.base import LIFTTask, TaskStatus
from lerobot_lift.sim.tasks.book import BookInsertion
from lerobot_lift.sim.tasks.hanoi import HanoiRing
from lerobot_lift.sim.tasks.towel import TowelFold

TASKS: dict[str, type[LIFTTask]] = {cls.name: cls for cls in (TowelFold, BookInsertion, HanoiRing)}

__all__ = ["TASKS", "BookInsertion", "HanoiRing", "LIFTTask", "TaskStatus", "TowelFold"]
