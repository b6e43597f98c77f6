"""``towel_fold``: fold a square towel through a two-corner sequence.

Protocol (paper appendix "Per-task protocols"), the towel folded in half corner by corner: 0.25 first corner
grasped, 0.5 first fold (that corner laid onto a neighbouring corner), 0.75 second corner grasped (the other corner on
the folded side), 1.0 second fold (laid onto its neighbour across the fold line, which completes the half fold). The
robot starts above the towel corner nearest to it. Each fold lays a single layer onto a single layer: a diagonal
fold followed by a fold of the doubled triangle would ask more of a 9 x 9 sheet than it can hold without springing
open.

The towel is a 9 x 9 vertex flex sheet (30 cm, 80 g, inextensible edges, bending stiffness, self-collision). The
world changes every episode (:class:`TowelWorld`): the table's height, where the towel lies and how it is turned,
and how high above its corner the hand starts. The towel is a 6 mm sheet on a plain table: from the wrist camera,
looking down along its own axis, the last millimetres before touching it look alike. The wrench shows the touch.

Grasping cloth. Real fingers pinch a thin towel only by pressing it against the table while they close; MuJoCo's
contact model cannot resolve that pinch at this resolution, so the pinch is a rule evaluated when the jaws close:
if, at the end of the closing step, the finger pads press on the towel or the table with at least ``PINCH_FORCE``,
the jaws really closed (to ``PINCH_CLOSED``) and a towel vertex lies between them, that vertex is welded just
below the fingertips (an equality constraint) until the jaws open again. Closing in the air is an empty grasp;
so is closing while pressing down hard, which the physics decides: the towel task's gentle grip
(``grip_force``) cannot slide the pads together against the friction of a heavy press. While the weld holds,
and after it lets go until the pads are clear of the cloth, the pads do not collide with the towel (the weld
replaces that contact; otherwise the thin sheet threads onto the box-shaped fingers).

Scoring the fold. A fold counts where the jaws let go (the carried corner low and within ``FOLD_TOL`` of its
target) or at any later step the corner lies there. The full score, 1.0, is given only for the **final
geometry**: both folds' corners within ``FOLD_TOL`` of their targets after the cloth has settled for
``SETTLE_STEPS`` with the hand clear of it; a fold that springs open on the way is not scored.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_lift.sim.mjcf import section, sub
from lerobot_lift.sim.robot import FINGER_HALF, MAX_OPENING, Workspace
from lerobot_lift.sim.tasks.base import LIFTTask, Sim, TaskStatus

GRID = 9  # vertices per side ("about 10 x 10": 9 x 9 keeps the fold at >= 2x real time on one core)
SIZE = 0.30  # m, side of the towel
MASS = 0.08  # kg
RADIUS = 0.003  # m, half the cloth thickness (flex collision radius)
CENTER = (0.42, 0.0)
PARK_Z = RADIUS + 1e-4

# Randomised world (uniform).
TABLE_Z = (0.0, 0.05)  # table top height
START_SHIFT = 0.02  # m, offset of the towel centre in x and y
START_YAW = np.deg2rad(15.0)  # towel rotation
START_ABOVE = (0.03, 0.08)  # m, TCP above the starting corner (paper: 5 cm)
START_GRIPPER_YAW = 0.1  # rad
NOMINAL_TABLE_Z = 0.025

PINCH_FORCE = 1.0  # N of pad contact (cloth or table) needed for a pinch to hold
PINCH_CLOSED = 2 * RADIUS + 0.004  # m, the jaws must have closed to this on the cloth
PINCH_REACH = (FINGER_HALF[0] + 0.01, 0.015)  # m, |x| beyond the pad edge and |z| around the TCP
PINCH_POINT = (0.0, 0.0, RADIUS + 0.001)  # TCP frame: just past the fingertips, clear of the pads
PAD_CLEARANCE = 0.01  # m, the pads' cloth contact comes back once no vertex is this close to a pad
PAD_BITS, PAD_BITS_NO_CLOTH = 3, 4  # contype/conaffinity of the pads with and without towel contact
CLOSE_CMD = 0.02  # m, commanded opening below which the jaws count as closing
FOLD_TOL = 0.05  # m, corner laid within this of its target (horizontal)
FOLD_HEIGHT = 0.03  # m, a laid corner rests below this
CORNER_REACH = 1  # grid steps from the corner vertex that still count as "the corner"
# Bending (Kirchhoff plate, D = E t^3 / 12 (1 - nu^2) ~ 3.5e-4 N m): without it the inextensible sheet crumples
# into a saw-tooth and the crease curls into a tube.
BEND_YOUNG = 1e5  # Pa
BEND_THICKNESS = 0.002  # m
BEND_DAMPING = 0.01  # s, Rayleigh
SETTLE_STEPS = 20  # control steps (2 s) the cloth settles, hand clear, before the final fold is judged
HAND_CLEAR = 0.02  # m, TCP above every towel vertex for the hand to count as clear of the cloth


@dataclass(frozen=True)
class TowelWorld:
    """This episode's table and towel pose (the truth the grader and the experts' estimates start from)."""

    table_z: float
    shift: tuple[float, float]
    yaw: float
    start_above: float

    @classmethod
    def sample(cls, rng: np.random.Generator) -> TowelWorld:
        shift = rng.uniform(-START_SHIFT, START_SHIFT, 2)
        return cls(
            table_z=float(rng.uniform(*TABLE_Z)),
            shift=(float(shift[0]), float(shift[1])),
            yaw=float(rng.uniform(-START_YAW, START_YAW)),
            start_above=float(rng.uniform(*START_ABOVE)),
        )

    @classmethod
    def nominal(cls) -> TowelWorld:
        return cls(NOMINAL_TABLE_Z, (0.0, 0.0), 0.0, sum(START_ABOVE) / 2)


class TowelFold(LIFTTask):
    name = "towel_fold"
    description = "fold the towel corner to corner, twice"
    # z may go below the table so that pressing down builds force.
    workspace = Workspace(low=(0.1, -0.3, -0.03), high=(0.75, 0.3, 0.45))
    front_target = (0.42, 0.0, 0.0)
    world_type = TowelWorld
    settle_steps = 50
    # A gentle grip: pressed down too hard, the pads cannot slide together on the table.
    grip_force = 6.0
    # The cloth's self-contacts make its physics the costliest: 4 ms steps (integrated implicitly by
    # `discrete`) keep the fold at >= 2x real time on one core.
    timestep = 0.004

    def build(self, root: ET.Element) -> None:
        rgba = (0.20, 0.36, 0.78, 1) if self.flags.blue_towel else (0.90, 0.88, 0.82, 1)
        world = section(root, "worldbody")
        spacing = SIZE / (GRID - 1)
        towel = sub(
            world,
            "flexcomp",
            name="towel",
            type="grid",
            count=(GRID, GRID, 1),
            spacing=(spacing, spacing, spacing),
            pos=(*CENTER, PARK_Z),
            radius=RADIUS,
            dim=2,
            mass=MASS,
            rgba=rgba,
        )
        # Light cloth: priority and a stiff solref; friction keeps it in place on the table while folding.
        sub(
            towel,
            "contact",
            selfcollide="auto",
            condim=3,
            priority=2,
            solref=(0.004, 1),
            friction=(1.0, 0.005, 0.0001),
        )
        # Inextensible edges (constraints) plus a bending energy (integrated implicitly by `discrete`).
        sub(towel, "edge", equality=True, solref=(0.004, 1))
        sub(
            towel,
            "elasticity",
            young=BEND_YOUNG,
            poisson=0.2,
            thickness=BEND_THICKNESS,
            damping=BEND_DAMPING,
            elastic2d="bend",
        )
        equality = section(root, "equality")
        sub(
            equality,
            "connect",
            name="pinch",
            body1="towel_0",
            body2="hand",
            anchor=(0, 0, 0),
            active=False,
            solref=(0.004, 1),
        )

    def bind(self, sim: Sim) -> None:
        super().bind(sim)
        m = sim.model
        self.flex = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_FLEX, "towel")
        self.vert_adr = int(m.flex_vertadr[self.flex])
        n = int(m.flex_vertnum[self.flex])
        self.vert_body = m.flex_vertbodyid[self.vert_adr : self.vert_adr + n].copy()
        self.pinch_eq = m.equality("pinch").id
        self.hand = m.body("hand").id
        # Each vertex body has three world-axis slides; their qpos are displacements from the body's rest point.
        self.vert_qpos = np.array([m.jnt_qposadr[m.body_jntadr[b]] for b in self.vert_body])
        self.rest = m.body_pos[self.vert_body].copy()
        ij = np.rint((self.rest[:, :2] - self.rest[:, :2].min(0)) / (SIZE / (GRID - 1))).astype(int)
        self.grid_ij = ij
        # Corners in order around the square: (min, min), (max, min), (max, max), (min, max) in (x, y).
        last = GRID - 1
        self.corners = np.array(
            [self._vertex_at(i, j) for i, j in ((0, 0), (last, 0), (last, last), (0, last))]
        )
        self.table_geom = m.geom("table").id
        self.table_body = m.body("table_body").id
        self.world = TowelWorld.nominal()
        self.pad_geoms = set(sim.robot.pad_geoms)

    def _vertex_at(self, i: int, j: int) -> int:
        return int(np.flatnonzero((self.grid_ij[:, 0] == i) & (self.grid_ij[:, 1] == j))[0])

    # ----- reset --------------------------------------------------------------------------------------
    def start_pose(
        self, rng: np.random.Generator, world: TowelWorld | None = None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        sampled = TowelWorld.sample(
            rng
        )  # drawn even when ``world`` is given, so the start's draws stay the same
        w = self.world = world if world is not None else sampled
        self.sim.model.body_pos[self.table_body, 2] = w.table_z
        pts = self._towel_points(np.array(w.shift), w.yaw)
        start_corner = int(self.corners[np.argmin(pts[self.corners, 0])])  # nearest the robot
        self.grasped = -1  # vertex welded to the hand, -1 if none
        self.closing_armed = True  # a new close command may attempt a pinch
        self.fold_corner = -1  # corner (0..3, around the square) being folded
        self.laid_at_release = -1  # the target it lay on where the jaws let go, or -1
        self.first_fold: tuple[int, int] | None = None  # (corner, target) of the completed first fold
        self.settled_steps = 0
        self.stage = 0.0
        self.last_close: dict[str, float] = {}  # what the last close attempt met (diagnostics)
        tcp = pts[start_corner] + np.array([0.0, 0.0, w.start_above])
        return tcp, np.array([0.0, 0.0, rng.uniform(-START_GRIPPER_YAW, START_GRIPPER_YAW)]), MAX_OPENING

    def _towel_points(self, shift: np.ndarray, yaw: float) -> np.ndarray:
        c, s = np.cos(yaw), np.sin(yaw)
        rel = self.rest[:, :2] - np.array(CENTER)
        xy = rel @ np.array([[c, s], [-s, c]]) + np.array(CENTER) + shift
        return np.column_stack([xy, self.rest[:, 2] + self.world.table_z])

    def place_objects(self) -> None:
        pts = self._towel_points(np.array(self.world.shift), self.world.yaw)
        q = self.sim.data.qpos
        for k in range(3):
            q[self.vert_qpos + k] = pts[:, k] - self.rest[:, k]
        self.sim.data.eq_active[self.pinch_eq] = 0
        self._set_pad_cloth_contact(True)

    # ----- grasp rule ---------------------------------------------------------------------------------
    def before_physics(self, action: np.ndarray) -> None:
        opening_cmd = self.sim.robot.target.opening
        if opening_cmd >= CLOSE_CMD:
            self.closing_armed = True
            if self.grasped >= 0:
                # Judge the lay where the jaws let go: without plasticity the sim's crease springs back a few
                # cm afterwards, which a real towel's does not.
                self.laid_at_release = self._lies_on(self.fold_corner) if self.fold_corner >= 0 else -1
                self.sim.data.eq_active[self.pinch_eq] = 0  # opening the jaws lets go
                self.grasped = -1

    def after_physics(self) -> None:
        robot = self.sim.robot
        if self.pads_masked and self.grasped < 0 and self._pads_clear_of_cloth():
            self._set_pad_cloth_contact(True)
        if self.grasped >= 0 or not self.closing_armed or robot.target.opening >= CLOSE_CMD:
            return
        self.closing_armed = False  # one attempt per close command: re-open to try again
        pressing = self.contact_force(self.pad_geoms, {self.table_geom}) + self._pad_cloth_force()
        vertex = self._vertex_between_jaws()
        self.last_close = {"pressing": pressing, "opening": robot.opening, "vertex": float(vertex)}
        if pressing < PINCH_FORCE or robot.opening > PINCH_CLOSED:
            return  # closed in the air (or hovering), or the jaws could not close: an empty grasp
        if vertex >= 0:
            self._weld(vertex)

    def _pad_cloth_force(self) -> float:
        data, model = self.sim.data, self.sim.model
        total = 0.0
        wrench = np.zeros(6)
        for i in range(data.ncon):
            con = data.contact[i]
            if self.flex in (con.flex[0], con.flex[1]) and (
                con.geom[0] in self.pad_geoms or con.geom[1] in self.pad_geoms
            ):
                mujoco.mj_contactForce(model, data, i, wrench)
                total += abs(wrench[0])
        return total

    def _vertex_between_jaws(self) -> int:
        robot = self.sim.robot
        rel = (self.vertices() - robot.tcp_pos) @ robot.tcp_rot  # in the TCP frame
        inside = (
            (np.abs(rel[:, 0]) < PINCH_REACH[0])
            & (np.abs(rel[:, 1]) < MAX_OPENING / 2)
            & (np.abs(rel[:, 2]) < PINCH_REACH[1])
        )
        if not inside.any():
            return -1
        idx = np.flatnonzero(inside)
        # The nearest in 3D: on a stack of layers the jaws take the top one, which the fingertips press on.
        return int(idx[np.argmin(np.linalg.norm(rel[idx], axis=1))])

    def _set_pad_cloth_contact(self, enabled: bool) -> None:
        # Bit 1 meets the towel and the table; bit 4 only the table (see the scene's table geom).
        bits = PAD_BITS if enabled else PAD_BITS_NO_CLOTH
        for g in self.pad_geoms:
            self.sim.model.geom_contype[g] = bits
            self.sim.model.geom_conaffinity[g] = bits
        self.pads_masked = not enabled

    def _pads_clear_of_cloth(self) -> bool:
        data = self.sim.data
        verts = self.vertices()
        for g in self.pad_geoms:
            local = (verts - data.geom_xpos[g]) @ data.geom_xmat[g].reshape(3, 3)
            if (np.abs(local) < np.array(FINGER_HALF) + PAD_CLEARANCE).all(axis=1).any():
                return False
        return True

    def _weld(self, vertex: int) -> None:
        """Hold ``vertex`` just below the fingertip ends (the jaws gather the pinched cloth there)."""
        model, data = self.sim.model, self.sim.data
        model.eq_obj1id[self.pinch_eq] = self.vert_body[vertex]
        model.eq_data[self.pinch_eq, 0:3] = 0.0
        model.eq_data[self.pinch_eq, 3:6] = PINCH_POINT  # hand frame = TCP frame
        data.eq_active[self.pinch_eq] = 1
        self.grasped = vertex
        self._set_pad_cloth_contact(False)

    # ----- privileged state ---------------------------------------------------------------------------
    def vertices(self) -> np.ndarray:
        return self.sim.data.flexvert_xpos[self.vert_adr : self.vert_adr + len(self.vert_body)].copy()

    def corner_positions(self) -> np.ndarray:
        return self.vertices()[self.corners]

    def grasped_corner(self) -> int:
        """Index (0..3) of the corner held by the pinch, or -1."""
        if self.grasped < 0:
            return -1
        gi = self.grid_ij[self.grasped]
        for k, v in enumerate(self.corners):
            if np.abs(self.grid_ij[v] - gi).max() <= CORNER_REACH:
                return k
        return -1

    def _laid_on(self, corner: int, target: int) -> bool:
        pts = self.corner_positions()
        near = np.linalg.norm(pts[corner, :2] - pts[target, :2]) < FOLD_TOL
        return bool(near and pts[corner, 2] < self.world.table_z + FOLD_HEIGHT)

    def fold_targets(self, corner: int) -> list[int]:
        """Corners ``corner`` may be laid onto: a neighbour for the first fold, then the second fold's target."""
        if self.first_fold is None:
            return [(corner + 1) % 4, (corner + 3) % 4]
        a, b = self.first_fold
        return [(2 * b - a) % 4] if corner == (2 * a - b) % 4 else []

    def _lies_on(self, corner: int) -> int:
        """The fold target ``corner`` lies on now, or -1."""
        return next((t for t in self.fold_targets(corner) if self._laid_on(corner, t)), -1)

    def _fold_done(self) -> int:
        """The target the folded corner is down on (where released, or lying there still), or -1."""
        if self.grasped >= 0 or self.fold_corner < 0:
            return -1
        return self.laid_at_release if self.laid_at_release >= 0 else self._lies_on(self.fold_corner)

    def folded(self) -> bool:
        """The final geometry: both folds' corners lie on their targets (the task's 5 cm criterion)."""
        if self.first_fold is None:
            return False
        a, b = self.first_fold
        return self._laid_on(a, b) and self._laid_on((2 * a - b) % 4, (2 * b - a) % 4)

    def hand_clear(self) -> bool:
        return self.grasped < 0 and bool(self.sim.robot.tcp_pos[2] > self.vertices()[:, 2].max() + HAND_CLEAR)

    def evaluate(self) -> TaskStatus:
        held = self.grasped_corner()
        if self.stage < 0.5:
            if held >= 0:  # any corner may start the first fold
                self.fold_corner = held
                self.stage = 0.25
            elif (target := self._fold_done()) >= 0:
                self.first_fold, self.fold_corner = (self.fold_corner, target), -1
                self.stage = 0.5
        elif held >= 0 and held in self.fold_start_corners():
            self.stage = max(self.stage, 0.75)
        self.laid_at_release = -1
        # The towel is folded once both corners lie on their targets after the cloth has settled with the hand
        # away (the second may already lie there if the first fold pulled it along).
        settling = self.first_fold is not None and self.hand_clear() and self.folded()
        self.settled_steps = self.settled_steps + 1 if settling else 0
        if self.settled_steps >= SETTLE_STEPS:
            self.stage = 1.0
        return TaskStatus(self.stage, success=self.stage >= 1.0)

    def fold_start_corners(self) -> list[int]:
        """Corners (0..3) the next fold may start from: any before the first fold, then the other corner on the
        folded side."""
        if self.first_fold is None:
            return [0, 1, 2, 3]
        a, b = self.first_fold
        return [(2 * a - b) % 4]
