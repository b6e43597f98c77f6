"""What a task contributes to the shared env: its objects, its start state, its graded score and its failures."""

from __future__ import annotations

import abc
import math
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import mujoco
import numpy as np

from lerobot_lift.sim.ft_sensor import WristFTSensor
from lerobot_lift.sim.robot import Robot, Workspace
from lerobot_lift.sim.scene import CONTROL_HZ, TIMESTEP, ShiftFlags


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
    """The live simulation a task operates on.

    ``wrench`` is the last control period's clean (noise-free) mean F/T reading, sensor frame; the env updates it.
    """

    model: mujoco.MjModel
    data: mujoco.MjData
    robot: Robot
    ft: WristFTSensor
    wrench: np.ndarray = field(default_factory=lambda: np.zeros(6))


class LIFTTask(abc.ABC):
    """Base class of the three paper tasks. Subclasses are stateless apart from per-episode bookkeeping."""

    name: ClassVar[str]
    description: ClassVar[str]  # the language instruction given to the policy
    workspace: ClassVar[Workspace]
    front_target: ClassVar[tuple[float, float, float]]  # where the third-person camera looks
    world_type: ClassVar[type]  # the dataclass of what is randomised per episode (``self.world``)
    settle_steps: ClassVar[int] = 50  # physics steps run at reset after the objects are placed
    grip_force: ClassVar[float] = 20.0  # N per finger the gripper closes with
    timestep: ClassVar[float] = TIMESTEP  # s, physics step

    def __init__(self, flags: ShiftFlags) -> None:
        self.flags = flags
        self.sim: Sim | None = None

    @classmethod
    def control_substeps(cls) -> int:
        """Physics steps per control step: the length of one period's raw F/T stream."""
        return round(1.0 / (CONTROL_HZ * cls.timestep))

    @abc.abstractmethod
    def build(self, root: ET.Element) -> None:
        """Add the task's assets, bodies and contact settings to the scene."""

    def bind(self, sim: Sim) -> None:
        """Look up the task's names in the compiled model."""
        self.sim = sim
        self._masks: dict[tuple[int, ...], np.ndarray] = {}
        self._wrench = np.zeros(6)
        self._normals = np.zeros(0)
        self._normals_key: tuple[float, int] | None = None

    @abc.abstractmethod
    def start_pose(self, rng: np.random.Generator, world: Any = None) -> tuple[np.ndarray, np.ndarray, float]:
        """Sample the episode's world (or use ``world``, of the task's world type) and the randomised initial
        state; place the static scene; return the robot's (tcp_pos, rpy, opening).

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

    # ----- shared helpers -----------------------------------------------------------------------------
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
        return float(self.normal_forces()[hit].sum())

    def normal_forces(self) -> np.ndarray:
        """Normal force (N) of every active contact, computed once per physics state.

        With the scene's pyramidal friction cones a contact's normal force is the sum of its facets' forces
        (what ``mj_contactForce`` returns in its first component), so it is read straight off ``efc_force``.
        """
        data = self.sim.data
        key = (data.time, data.ncon)
        if self._normals_key != key:
            n = data.ncon
            adr = data.contact.efc_address[:n]
            dim = data.contact.dim[:n]
            facets = np.where(dim > 1, 2 * (dim - 1), 1)
            out = np.zeros(n)
            valid = adr >= 0  # contacts beyond the margin have no constraint rows
            for width in np.unique(facets[valid]):
                sel = np.flatnonzero(valid & (facets == width))
                rows = adr[sel][:, None] + np.arange(width)
                out[sel] = data.efc_force[rows].sum(axis=1)
            self._normals, self._normals_key = out, key
        return self._normals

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
        data = self.sim.data
        n = data.ncon
        if n == 0:
            return False
        pairs = data.contact.geom[:n]
        obj = self._mask(geoms)
        normals = self.normal_forces()
        for pad in robot.pad_geoms:
            hit = ((pairs[:, 0] == pad) & obj[pairs[:, 1]]) | ((pairs[:, 1] == pad) & obj[pairs[:, 0]])
            if normals[hit].sum() <= min_force:
                return False
        return True

    def pushing_force(self, held_mass: float = 0.0) -> float:
        """Norm (N) of the force the surroundings push on the hand with (last period's mean), not counting the
        weight of a held object of ``held_mass``: how hard the hand presses on something, through what it holds."""
        rot = self.sim.data.site_xmat[self.sim.ft.site].reshape(3, 3)
        fx, fy, fz = rot @ self.sim.wrench[:3]
        fz += held_mass * 9.81  # a held object pulls the hand down by its weight
        return math.sqrt(fx * fx + fy * fy + fz * fz)

    def held_geoms(self) -> set[int]:
        """Geoms of the object in the hand right now (empty if none): their contacts count as the hand's."""
        return set()

    def hand_contact_force(self) -> float:
        """Total normal force (N) with which the world touches the hand or the object it holds (the grip
        itself, hand on held object, does not count): the contact a wrist sensor can feel."""
        data = self.sim.data
        n = data.ncon
        if n == 0:
            return 0.0
        mine = self.sim.ft._hand_geom.copy()  # hand subtree, one longer so a flex side (-1) reads False
        held = self.held_geoms()
        if held:
            mine[list(held)] = True
        pairs = data.contact.geom[:n]
        return float(self.normal_forces()[mine[pairs[:, 0]] ^ mine[pairs[:, 1]]].sum())

    def body_geoms(self, body: str) -> set[int]:
        model = self.sim.model
        b = model.body(body).id
        return {g for g in range(model.ngeom) if model.geom_bodyid[g] == b}
