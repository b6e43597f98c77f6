"""What a task contributes to the shared env: its objects, its start state, its graded score and its failures."""

from __future__ import annotations

import abc
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass
from typing import ClassVar

import mujoco
import numpy as np

from lerobot_lift.sim.ft_sensor import WristFTSensor
from lerobot_lift.sim.robot import Robot, Workspace
from lerobot_lift.sim.scene import ShiftFlags


@dataclass(frozen=True)
class TaskStatus:
    """Task progress after a control step.

    ``score`` is the graded protocol score of the current state (the env latches its maximum over the episode);
    ``failure`` names an unrecoverable outcome that ends the episode (e.g. ``"side_collision"``).
    """

    score: float
    success: bool = False
    failure: str | None = None


@dataclass
class Sim:
    """The live simulation a task operates on."""

    model: mujoco.MjModel
    data: mujoco.MjData
    robot: Robot
    ft: WristFTSensor


class LiftTask(abc.ABC):
    """Base class of the three paper tasks. Subclasses are stateless apart from per-episode bookkeeping."""

    name: ClassVar[str]
    description: ClassVar[str]  # the language instruction given to the policy
    workspace: ClassVar[Workspace]
    front_target: ClassVar[tuple[float, float, float]]  # where the third-person camera looks
    settle_steps: ClassVar[int] = 50  # physics steps run at reset after the objects are placed

    def __init__(self, flags: ShiftFlags) -> None:
        self.flags = flags
        self.sim: Sim | None = None

    @abc.abstractmethod
    def build(self, root: ET.Element) -> None:
        """Add the task's assets, bodies and contact settings to the scene."""

    def bind(self, sim: Sim) -> None:
        """Look up the task's names in the compiled model."""
        self.sim = sim
        self._masks: dict[tuple[int, ...], np.ndarray] = {}
        self._wrench = np.zeros(6)

    @abc.abstractmethod
    def start_pose(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
        """Sample the episode's randomised initial state; return the robot's (tcp_pos, rpy, opening).

        Called right after ``mj_resetData``: objects are still at their (parked) compile-time poses, and the
        sensor is tared right after this with the hand empty.
        """

    @abc.abstractmethod
    def place_objects(self) -> None:
        """Put the objects where :meth:`start_pose` decided (e.g. into the gripper) before the settle phase."""

    def before_physics(self, action: np.ndarray) -> None:  # noqa: B027  (optional hook)
        """Hook run after the action is applied and before the physics substeps."""

    def after_physics(self) -> None:  # noqa: B027  (optional hook)
        """Hook run after the physics substeps and before :meth:`evaluate`."""

    @abc.abstractmethod
    def evaluate(self) -> TaskStatus:
        """Score the current state."""

    # ----------------------------------------------------------------- shared helpers
    def contact_force(self, geoms_a: Iterable[int], geoms_b: Iterable[int] | None = None) -> float:
        """Total normal force (N) of the active contacts between geoms in ``geoms_a`` and ``geoms_b``.

        ``geoms_b=None`` matches any geom (or flex element).
        """
        data = self.sim.data
        n = data.ncon
        if n == 0:
            return 0.0
        pairs = data.contact.geom[:n]
        a = self._mask(geoms_a)
        if geoms_b is None:
            hit = a[pairs[:, 0]] | a[pairs[:, 1]]
        else:
            b = self._mask(geoms_b)
            hit = (a[pairs[:, 0]] & b[pairs[:, 1]]) | (a[pairs[:, 1]] & b[pairs[:, 0]])
        total = 0.0
        for i in np.flatnonzero(hit):
            mujoco.mj_contactForce(self.sim.model, data, int(i), self._wrench)
            total += abs(self._wrench[0])
        return total

    def _mask(self, geoms: Iterable[int]) -> np.ndarray:
        """Boolean lookup over geom ids, one longer so that a flex side (geom id -1) reads False."""
        key = tuple(sorted(geoms))
        mask = self._masks.get(key)
        if mask is None:
            mask = np.zeros(self.sim.model.ngeom + 1, dtype=bool)
            mask[list(key)] = True
            self._masks[key] = mask
        return mask

    def pinched(self, geoms: set[int], width: float, min_force: float = 0.2) -> bool:
        """Both finger pads press on ``geoms`` with the jaws about ``width`` apart (a grasp, not a push)."""
        robot = self.sim.robot
        if robot.opening < width - 0.004:
            return False
        left, right = robot.pad_geoms
        return (
            self.contact_force({left}, geoms) > min_force and self.contact_force({right}, geoms) > min_force
        )

    def body_geoms(self, body: str) -> set[int]:
        model = self.sim.model
        b = model.body(body).id
        return {g for g in range(model.ngeom) if model.geom_bodyid[g] == b}
