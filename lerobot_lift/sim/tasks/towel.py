"""``towel_fold``: fold a square towel through a two-corner sequence.

Protocol (paper appendix "Per-task protocols"): 0.25 first corner grasped, 0.5 first fold (that corner laid onto
the opposite corner: a diagonal fold), 0.75 second corner grasped (one of the two corners on the crease), 1.0 second
fold (laid onto the other crease corner). The robot starts 5 cm above the towel corner nearest to it.

The towel is a 9 x 9 vertex flex sheet (30 cm, 80 g, inextensible edges, bending stiffness, self-collision).

Grasping cloth. Real fingers pinch a thin towel only by pressing it against the table while they close; MuJoCo's
contact model cannot resolve that pinch at this resolution, so the pinch is a rule evaluated when the jaws close:
if, at the end of the closing step, the finger pads press on the towel or the table with at least ``PINCH_FORCE``
and a towel vertex lies between the jaws, that vertex is welded just below the fingertips (an equality constraint)
until the jaws open again. Closing in the air, or without touching down, is an empty grasp. While the weld holds,
and after it lets go until the pads are clear of the cloth, the pads do not collide with the towel (the weld
replaces that contact; otherwise the thin sheet threads onto the box-shaped fingers). Whether the pads touch the cloth
is hard to see from the wrist camera (the towel is a few mm thick); the wrench shows it.

A fold is judged where the jaws let go (the carried corner low and within ``FOLD_TOL`` of its target), or at any
later step the corner lies there: the sheet's bending is elastic, so a crease springs back a few cm after release,
which a real towel's does not.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from lerobot_lift.sim.mjcf import section, sub
from lerobot_lift.sim.robot import FINGER_HALF, MAX_OPENING, Workspace
from lerobot_lift.sim.tasks.base import LiftTask, Sim, TaskStatus

GRID = 9  # vertices per side ("about 10 x 10": 9 x 9 keeps the fold at >= 2x real time on one core)
SIZE = 0.30  # m, side of the towel
MASS = 0.08  # kg
RADIUS = 0.003  # m, half the cloth thickness (flex collision radius)
CENTER = (0.42, 0.0)
PARK_Z = RADIUS + 1e-4

START_SHIFT = 0.02  # m, uniform offset of the towel centre in x and y
START_YAW = np.deg2rad(15.0)  # towel rotation
START_ABOVE = 0.05  # m, TCP above the starting corner (paper: 5 cm)
START_GRIPPER_YAW = 0.1  # rad

PINCH_FORCE = 1.0  # N of pad contact (cloth or table) needed for a pinch to hold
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
BEND_YOUNG = 5e5  # Pa
BEND_THICKNESS = 0.002  # m
BEND_DAMPING = 0.01  # s, Rayleigh


class TowelFold(LiftTask):
    name = "towel_fold"
    description = "fold the towel corner to corner, twice"
    # z may go below the table so that pressing down builds force (up to TRANS_KP * 0.03 = 60 N).
    workspace = Workspace(low=(0.1, -0.3, -0.03), high=(0.75, 0.3, 0.4))
    front_target = (0.42, 0.0, 0.0)
    settle_steps = 50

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
        self.pad_geoms = set(sim.robot.pad_geoms)

    def _vertex_at(self, i: int, j: int) -> int:
        return int(np.flatnonzero((self.grid_ij[:, 0] == i) & (self.grid_ij[:, 1] == j))[0])

    # ----------------------------------------------------------------- reset
    def start_pose(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
        self.shift = rng.uniform(-START_SHIFT, START_SHIFT, 2)
        self.yaw = rng.uniform(-START_YAW, START_YAW)
        pts = self._towel_points(self.shift, self.yaw)
        start_corner = int(self.corners[np.argmin(pts[self.corners, 0])])  # nearest the robot
        self.grasped = -1  # vertex welded to the hand, -1 if none
        self.closing_armed = True  # a new close command may attempt a pinch
        self.fold_corner = -1  # corner (0..3, around the square) being folded onto its opposite
        self.laid_at_release = False
        self.first_corner = -1  # the corner of the completed first fold
        self.stage = 0.0
        tcp = pts[start_corner] + np.array([0.0, 0.0, START_ABOVE])
        return tcp, np.array([0.0, 0.0, rng.uniform(-START_GRIPPER_YAW, START_GRIPPER_YAW)]), MAX_OPENING

    def _towel_points(self, shift: np.ndarray, yaw: float) -> np.ndarray:
        c, s = np.cos(yaw), np.sin(yaw)
        rel = self.rest[:, :2] - np.array(CENTER)
        xy = rel @ np.array([[c, s], [-s, c]]) + np.array(CENTER) + shift
        return np.column_stack([xy, self.rest[:, 2]])

    def place_objects(self) -> None:
        pts = self._towel_points(self.shift, self.yaw)
        q = self.sim.data.qpos
        for k in range(3):
            q[self.vert_qpos + k] = pts[:, k] - self.rest[:, k]
        self.sim.data.eq_active[self.pinch_eq] = 0
        self._set_pad_cloth_contact(True)

    # ----------------------------------------------------------------- grasp rule
    def before_physics(self, action: np.ndarray) -> None:
        opening_cmd = self.sim.robot.target.opening
        if opening_cmd >= CLOSE_CMD:
            self.closing_armed = True
            if self.grasped >= 0:
                # Judge the lay where the jaws let go: without plasticity the sim's crease springs back a few
                # cm afterwards, which a real towel's does not.
                corner = self.fold_corner
                self.laid_at_release = corner >= 0 and self._laid_on(corner, (corner + 2) % 4)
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
        if pressing < PINCH_FORCE:
            return  # closed in the air or hovering: an empty grasp
        vertex = self._vertex_between_jaws()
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

    # ----------------------------------------------------------------- privileged state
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
        return bool(near and pts[corner, 2] < FOLD_HEIGHT)

    def _fold_done(self) -> bool:
        """The corner being folded is down on its opposite corner (when released, or still lying there)."""
        if self.grasped >= 0 or self.fold_corner < 0:
            return False
        return self.laid_at_release or self._laid_on(self.fold_corner, (self.fold_corner + 2) % 4)

    def evaluate(self) -> TaskStatus:
        held = self.grasped_corner()
        if self.stage < 0.5:
            if held >= 0:  # any corner may start the first (diagonal) fold
                self.fold_corner = held
                self.stage = 0.25
            elif self._fold_done():
                self.first_corner, self.fold_corner = self.fold_corner, -1
                self.stage = 0.5
        elif self.stage < 1.0:
            if held >= 0 and held % 2 != self.first_corner % 2:  # one of the two corners on the crease
                self.fold_corner = held
                self.stage = 0.75
            elif self._fold_done():
                self.stage = 1.0
        self.laid_at_release = False
        return TaskStatus(self.stage, success=self.stage >= 1.0)

    def fold_start_corners(self) -> list[int]:
        """Corners (0..3) the next fold may start from: any before the first fold, then the crease corners."""
        if self.stage < 0.5:
            return [0, 1, 2, 3]
        return [(self.first_corner + 1) % 4, (self.first_corner + 3) % 4]
