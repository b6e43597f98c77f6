"""``book_insertion``: lower a held hardcover book into a shelf slot, release it, push it home on the spine.

Protocol (paper appendix "Per-task protocols"): 0.5 for placing the book into the slot without colliding with the
neighbouring books, 1.0 once the spine has been pushed until the book is fully inserted.

The world changes every episode (:class:`BookWorld`): where the shelf stands and how high its board is, where
the slot is, how deep it is (a stop at its back, hidden behind the books), the neighbours' heights and how far
their spines stick out, and how far down the book is gripped. The two decisions of the task are made in
contact, along the wrist camera's depth axis, where a monocular image is weakest:

* **bottoming out**: the book's bottom meets the board deep in the slot, hidden by the neighbours and the book
  itself. The board height is only seen at the board's front edge, where height and distance trade off along
  the camera ray. Release too early and the book drops (physics decides how it lands); push on and the force
  builds up (the board pushes back through the book, a plain signal in the wrench).
* **home**: the spine is pushed until the book meets the hidden stop. Stop short and it is not inserted; push
  on and the force builds up against the stop.

Failure modes (appendix "Extended failure-mode analysis"), all physical quantities, none a hair trigger:

* ``side_collision``: the held book presses on a neighbour or a side wall with more than ``SIDE_FORCE_FAIL``,
  or with more than ``SIDE_FORCE_TOUCH`` for ``SIDE_PERSIST`` steps (a brush can be corrected);
* ``excessive_force``: pressing on with more than ``CRUSH_FORCE`` for ``CRUSH_STEPS`` steps (the paper's "large
  damaging contact forces" after bottoming out or after the book is home; home scores only once the push has
  let off, below ``LET_OFF``);
* ``book_dropped``: released with its bottom more than ``DROP_HEIGHT`` above the board (the paper's "release the
  book in midair, causing it to flip out of the shelf"): a book is set down, not dropped, so where the board is
  must be found in contact before the fingers open;
* ``book_fell``: tilted past ``FELL_TILT`` (knocked over).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_lift.sim.mjcf import section, sub
from lerobot_lift.sim.robot import Workspace
from lerobot_lift.sim.rotations import tilt_angle
from lerobot_lift.sim.scene import CONTROL_HZ
from lerobot_lift.sim.tasks.base import LIFTTask, Sim, TaskStatus

BOOK_HALF = (0.075, 0.016, 0.11)  # depth (spine to fore-edge), thickness, height
BOOK_MASS = 0.45
SLOT_HALF_WIDTH = 0.022  # 44 mm slot for a 32 mm book: 6 mm clearance a side
SHELF_HALF_Y = 0.25
SHELF_DEPTH = 0.26  # board depth, front to back
BOARD_THICK = 0.02
NEIGHBOUR_DEPTH = 0.15
NEIGHBOUR_BOX_HEIGHT = 0.24  # neighbour boxes reach below the board top by however much they are shorter
# Nominal world (the centre of each range below): what a policy that ignores the scene would assume.
NOMINAL_FLOOR_Z = 0.05
NOMINAL_FRONT_X = 0.40
NOMINAL_SLOT_Y = 0.0
NOMINAL_DEPTH = 0.165  # slot depth: shelf front to the stop
NOMINAL_GRIP = 0.03
# The neighbour books, outward from the slot: (thickness, rgba).
NEIGHBOURS = (
    (0.030, (0.16, 0.30, 0.55, 1)),
    (0.036, (0.55, 0.42, 0.20, 1)),
    (0.026, (0.20, 0.45, 0.30, 1)),
    (0.040, (0.45, 0.15, 0.18, 1)),
    (0.032, (0.70, 0.62, 0.45, 1)),
    (0.028, (0.25, 0.25, 0.35, 1)),
)

# Randomised world (uniform).
FLOOR_Z = (0.015, 0.085)  # board top above the table
FRONT_X = (0.385, 0.415)  # shelf front (the board's front edge is 1 cm in front of it)
SLOT_Y = (-0.03, 0.03)
DEPTH = (0.13, 0.20)  # the stop at the slot's back, behind the shelf front
NEIGHBOUR_HEIGHT = (0.14, 0.175)  # below the fingertips of the deepest grip, so the fingers clear them
NEIGHBOUR_SPINE = 0.012  # +- m, how far each neighbour's spine sits from the shelf front
GRIP_DEPTH = (0.02, 0.04)  # fingertips below the book's top edge
# Randomised start (uniform): book bottom above the tallest neighbour, lateral offset, protrusion, yaw.
START_ABOVE = (0.01, 0.04)
START_LATERAL = 0.004  # the paper starts from a fixed pre-grasp pose; the 6 mm clearance absorbs this much
START_PROTRUSION = (0.05, 0.07)  # m of book in front of the shelf front
START_YAW = 0.03

SIDE_FORCE_TOUCH = 1.5  # N: a brush
SIDE_FORCE_FAIL = 6.0  # N: a collision
SIDE_PERSIST = 8  # steps of brushing that count as a collision
CRUSH_FORCE = 10.0  # N along the push
CRUSH_STEPS = 3
PLACED_HEIGHT = 0.004  # m, book bottom above the board for "standing on the shelf"
# The arm's joint-side friction and cable forces: a slowly varying force on the TCP's slides that the servo
# resists, so the arm's tracking error moves with it, upstream of the wrist sensor, which does not see it. It is
# why an arm's own tracking is a poorer force sensor than a wrist F/T sensor (a real arm's external-force
# estimate from its joints is off by a few N).
JOINT_FRICTION_STD = 3.0  # N per axis, stationary std
JOINT_FRICTION_TAU = 0.3  # s, correlation time (an Ornstein-Uhlenbeck process)
_FRICTION_KEEP = float(np.exp(-1.0 / (CONTROL_HZ * JOINT_FRICTION_TAU)))  # one control period's decay
_FRICTION_INNOVATION = float(np.sqrt(1.0 - _FRICTION_KEEP**2))  # keeps the std stationary
DROP_HEIGHT = 0.006  # m, book bottom above the board at the release beyond which it was dropped, not set down
PLACED_TILT = np.deg2rad(8.0)
FELL_TILT = np.deg2rad(25.0)
HOME_TOL = 0.005  # m, the book's back within this of the stop means fully inserted
LET_OFF = 5.0  # N: the push has ended (home is scored once the hand no longer presses the book in...)
HOME_STEPS = 3  # ...for this many steps in a row
PARK = (2.0, 1.0, 0.5)


@dataclass(frozen=True)
class BookWorld:
    """This episode's shelf and grip (the privileged truth the grader and the experts' estimates start from)."""

    floor_z: float  # board top
    front_x: float  # shelf front
    slot_y: float
    depth: float  # shelf front to the stop
    grip_depth: float  # fingertips below the book's top edge
    neighbour_heights: tuple[float, ...]  # per side, outward: left then right
    neighbour_spines: tuple[float, ...]

    @property
    def stop_x(self) -> float:
        return self.front_x + self.depth

    @property
    def neighbour_top(self) -> float:
        return self.floor_z + max(self.neighbour_heights)

    @classmethod
    def sample(cls, rng: np.random.Generator) -> BookWorld:
        n = 2 * len(NEIGHBOURS)
        return cls(
            floor_z=float(rng.uniform(*FLOOR_Z)),
            front_x=float(rng.uniform(*FRONT_X)),
            slot_y=float(rng.uniform(*SLOT_Y)),
            depth=float(rng.uniform(*DEPTH)),
            grip_depth=float(rng.uniform(*GRIP_DEPTH)),
            neighbour_heights=tuple(float(h) for h in rng.uniform(*NEIGHBOUR_HEIGHT, n)),
            neighbour_spines=tuple(float(s) for s in rng.uniform(-NEIGHBOUR_SPINE, NEIGHBOUR_SPINE, n)),
        )

    @classmethod
    def nominal(cls) -> BookWorld:
        n = 2 * len(NEIGHBOURS)
        h = sum(NEIGHBOUR_HEIGHT) / 2
        return cls(
            NOMINAL_FLOOR_Z,
            NOMINAL_FRONT_X,
            NOMINAL_SLOT_Y,
            NOMINAL_DEPTH,
            NOMINAL_GRIP,
            (h,) * n,
            (0.0,) * n,
        )


class BookInsertion(LIFTTask):
    name = "book_insertion"
    description = "insert the book into the shelf slot"
    workspace = Workspace(low=(0.2, -0.25, 0.05), high=(0.65, 0.25, 0.6))
    front_target = (0.45, 0.0, 0.18)
    world_type = BookWorld
    settle_steps = 60

    def build(self, root: ET.Element) -> None:
        asset = section(root, "asset")
        sub(asset, "material", name="shelf_wood", rgba=(0.62, 0.45, 0.28, 1), specular=0.1)
        cover = (0.50, 0.50, 0.52, 1) if self.flags.grey_book else (0.60, 0.10, 0.12, 1)
        sub(asset, "material", name="book_cover", rgba=cover, specular=0.2)
        sub(asset, "material", name="book_pages", rgba=(0.95, 0.93, 0.85, 1))
        world = section(root, "worldbody")

        # The shelf body sits at (front_x, slot_y, floor_z): its geoms are placed relative to the slot, and the
        # stop and the neighbours move within it every episode (`_place_shelf`).
        shelf = sub(world, "body", name="shelf", pos=(NOMINAL_FRONT_X, NOMINAL_SLOT_Y, NOMINAL_FLOOR_Z))
        # Priority 3 (above the book's 2): the shelf's own friction governs its contacts with the book.
        static = dict(material="shelf_wood", priority=3, solref=(0.004, 1))
        # Low board friction: a book pushed on its spine slides rather than tips over. The board's front edge
        # is 1 cm in front of the shelf front; it reaches down to the table whatever its height.
        sub(
            shelf,
            "geom",
            name="shelf_board",
            type="box",
            size=(SHELF_DEPTH / 2, SHELF_HALF_Y + 0.015, 0.06),
            pos=(SHELF_DEPTH / 2 - 0.01, 0, -0.06),
            friction=(0.2, 0.005, 0.0001),
            **static,
        )
        for side in (1, -1):
            sub(
                shelf,
                "geom",
                name=f"shelf_side{'L' if side > 0 else 'R'}",
                type="box",
                size=(SHELF_DEPTH / 2, 0.008, 0.14),
                pos=(SHELF_DEPTH / 2 - 0.01, side * (SHELF_HALF_Y + 0.007), 0.14),
                **static,
            )
        # The stop at the back of the slot (a low block, hidden behind the book and the neighbours) and each
        # neighbour are bodies of their own: they move within the shelf every episode, and a geom moved within
        # its body would escape MuJoCo's precomputed per-body bounding volumes (and so its collisions).
        stop = sub(shelf, "body", name="slot_stop_body", pos=(NOMINAL_DEPTH, 0, 0))
        sub(
            stop,
            "geom",
            name="slot_stop",
            type="box",
            size=(0.01, SLOT_HALF_WIDTH, 0.05),
            pos=(0.01, 0, 0.05),
            **static,
        )
        for side in (1, -1):
            y = side * SLOT_HALF_WIDTH
            for k, (thick, rgba) in enumerate(NEIGHBOURS):
                name = f"neighbour{'L' if side > 0 else 'R'}{k}"
                body = sub(shelf, "body", name=f"{name}_body", pos=(0, y + side * thick / 2, 0))
                sub(
                    body,
                    "geom",
                    name=name,
                    type="box",
                    size=(NEIGHBOUR_DEPTH / 2, thick / 2 - 5e-4, NEIGHBOUR_BOX_HEIGHT / 2),
                    pos=(
                        NEIGHBOUR_DEPTH / 2,
                        0,
                        -NEIGHBOUR_BOX_HEIGHT / 2,
                    ),  # body origin: the spine's top edge
                    rgba=rgba,
                    priority=3,
                    solref=(0.004, 1),
                    friction=(0.4, 0.005, 0.0001),
                )
                y += side * thick

        book = sub(world, "body", name="book", pos=PARK)
        sub(book, "freejoint", name="book_free")
        hx, hy, hz = BOOK_HALF
        inertia = [BOOK_MASS / 3 * (b * b + c * c) for b, c in ((hy, hz), (hx, hz), (hx, hy))]
        sub(book, "inertial", pos=(0, 0, 0), mass=BOOK_MASS, diaginertia=inertia)
        # Light relative to the arm: priority and a stiff solref keep its contacts from going soft.
        sub(
            book,
            "geom",
            name="book",
            type="box",
            size=BOOK_HALF,
            material="book_pages",
            priority=2,
            solref=(0.004, 1),
            friction=(0.8, 0.005, 0.0001),
        )
        visual = dict(type="box", contype=0, conaffinity=0, group=1, mass=0, material="book_cover")
        for side in (1, -1):  # covers
            sub(
                book,
                "geom",
                size=(hx + 0.002, 0.0015, hz + 0.002),
                pos=(0, side * (hy + 0.0005), 0),
                **visual,
            )
        sub(book, "geom", size=(0.0015, hy + 0.0015, hz + 0.002), pos=(-hx - 0.0005, 0, 0), **visual)  # spine

    def bind(self, sim: Sim) -> None:
        super().bind(sim)
        m = sim.model
        self.book_body = m.body("book").id
        self.shelf_body = m.body("shelf").id
        jnt = m.joint("book_free")
        self.book_qpos = slice(jnt.qposadr[0], jnt.qposadr[0] + 7)
        self.book_qvel = slice(jnt.dofadr[0], jnt.dofadr[0] + 6)
        self.book_geom = {m.geom("book").id}
        self.pad_geoms = set(sim.robot.pad_geoms)
        self.floor_geom = {m.geom("shelf_board").id}
        self.stop_body = m.body("slot_stop_body").id
        self.neighbour_bodies = [
            m.body(f"neighbour{s}{k}_body").id for s in "LR" for k in range(len(NEIGHBOURS))
        ]
        self._neighbour_pos0 = m.body_pos[self.neighbour_bodies].copy()
        self.side_geoms = {
            g for g in range(m.ngeom) if m.geom(g).name.startswith(("neighbour", "shelf_side"))
        }
        self.world = BookWorld.nominal()

    # ----- reset --------------------------------------------------------------------------------------
    def start_pose(
        self, rng: np.random.Generator, world: BookWorld | None = None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        sampled = BookWorld.sample(
            rng
        )  # drawn even when ``world`` is given, so the start's draws stay the same
        w = self.world = world if world is not None else sampled
        self._place_shelf(w)
        bottom = w.neighbour_top + rng.uniform(*START_ABOVE)
        y = w.slot_y + rng.uniform(-START_LATERAL, START_LATERAL)
        x = w.front_x + BOOK_HALF[0] - rng.uniform(*START_PROTRUSION)
        yaw = rng.uniform(-START_YAW, START_YAW)
        self.side_collision = False
        self.placed = False
        self._held_before = True  # the episode starts with the book in the hand
        self._held_height = np.inf  # book bottom above the board at the last step it was held
        self._side_steps = 0
        self._crush_steps = 0
        self._home_steps = 0
        self._friction_rng = np.random.default_rng(int(rng.integers(2**63)))
        self._friction = JOINT_FRICTION_STD * self._friction_rng.standard_normal(
            3
        )  # stationary from the start
        self._slide_dofs = self.sim.robot.dof_adr[:3]
        tcp = np.array([x, y, bottom + 2 * BOOK_HALF[2] - w.grip_depth])
        return tcp, np.array([0.0, 0.0, yaw]), 2 * BOOK_HALF[1] + 0.004

    def _place_shelf(self, w: BookWorld) -> None:
        m = self.sim.model
        m.body_pos[self.shelf_body] = (w.front_x, w.slot_y, w.floor_z)
        m.body_pos[self.stop_body, 0] = w.depth
        pos = self._neighbour_pos0.copy()
        pos[:, 0] = np.array(w.neighbour_spines)
        pos[:, 2] = np.array(w.neighbour_heights)
        m.body_pos[self.neighbour_bodies] = pos

    def place_objects(self) -> None:
        robot = self.sim.robot
        mujoco.mj_kinematics(self.sim.model, self.sim.data)
        # Book frame = world-aligned at the hand's yaw; its centre sits below the top edge held by the pads.
        yaw = robot.rpy[2]
        center = robot.tcp_pos + np.array([0.0, 0.0, self.world.grip_depth - BOOK_HALF[2]])
        quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        self.sim.data.qpos[self.book_qpos] = np.concatenate([center, quat])
        self.sim.data.qvel[self.book_qvel] = 0.0
        self.sim.data.qpos[robot.finger_qpos] = BOOK_HALF[1] - 2e-4
        robot.command_opening(0.0)

    # ----- privileged state ---------------------------------------------------------------------------
    @property
    def slot_y(self) -> float:
        return self.world.slot_y

    @property
    def floor_z(self) -> float:
        return self.world.floor_z

    @property
    def shelf_front(self) -> float:
        return self.world.front_x

    @property
    def neighbour_top(self) -> float:
        return self.world.neighbour_top

    def book_pose(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.sim.data
        return d.xpos[self.book_body].copy(), d.xmat[self.book_body].reshape(3, 3).copy()

    def book_corners(self) -> np.ndarray:
        pos, rot = self.book_pose()
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
        return pos + (signs * np.array(BOOK_HALF)) @ rot.T

    def book_bottom(self) -> float:
        return float(self.book_corners()[:, 2].min())

    def spine_x(self) -> float:
        """x of the book's spine face (its -x face) at its centre."""
        pos, rot = self.book_pose()
        return float(pos[0] - BOOK_HALF[0] * abs(rot[0, 0]))

    def back_x(self) -> float:
        """x of the book's back (fore-edge) face, the one that meets the stop."""
        return self.spine_x() + 2 * BOOK_HALF[0]

    def book_held(self) -> bool:
        return self.pinched(self.book_geom, 2 * BOOK_HALF[1])

    def held_geoms(self) -> set[int]:
        return self.book_geom if self.book_held() else set()

    def on_board(self) -> bool:
        return self.contact_force(self.book_geom, self.floor_geom) > 0.05

    def in_slot(self) -> bool:
        pos, _ = self.book_pose()
        return abs(pos[1] - self.slot_y) < SLOT_HALF_WIDTH and pos[0] > self.shelf_front

    def evaluate(self) -> TaskStatus:
        _, rot = self.book_pose()
        tilt = tilt_angle(rot)
        if tilt > FELL_TILT:
            return TaskStatus(0.5 if self.placed else 0.0, failure="book_fell")
        held = self.book_held()
        released, self._held_before = self._held_before and not held, held
        if released and not self.placed and self._dropped():
            return TaskStatus(0.0, failure="book_dropped")
        if held:
            self._held_height = self.book_bottom() - self.floor_z
        if self._crushed(held):
            return TaskStatus(0.5 if self.placed else 0.0, failure="excessive_force")
        if not self.placed:
            if held and self._side_collided():
                return TaskStatus(0.0, failure="side_collision")
            if not held:
                self.placed = (
                    self.in_slot()
                    and self.book_bottom() - self.floor_z < PLACED_HEIGHT
                    and tilt < PLACED_TILT
                )
        if not self.placed:
            return TaskStatus(0.0)
        home = self.world.stop_x - self.back_x() < HOME_TOL and tilt < PLACED_TILT
        # Fully inserted, and the push has ended: a push that goes on against the stop is the paper's damaging
        # force (``_crushed``), not a success.
        let_off = home and self.pushing_force(BOOK_MASS if held else 0.0) < LET_OFF
        self._home_steps = self._home_steps + 1 if let_off else 0
        return TaskStatus(1.0, success=True) if self._home_steps >= HOME_STEPS else TaskStatus(0.5)

    def before_physics(self, action: np.ndarray) -> None:
        """The joint friction's next value, held over the control period (``JOINT_FRICTION_STD``)."""
        self._friction *= _FRICTION_KEEP
        self._friction += (JOINT_FRICTION_STD * _FRICTION_INNOVATION) * self._friction_rng.standard_normal(3)
        self.sim.data.qfrc_applied[self._slide_dofs] = self._friction

    def _dropped(self) -> bool:
        """The book has just left the fingers, and at the last step it was held its bottom was more than
        ``DROP_HEIGHT`` above the board (a book falls 5 cm in one 0.1 s step, so where it ends the step says
        nothing). However the grasp was let go (fingers opened, or eased until the book slips): a book is set
        down, so one the board pushes out of the grasp is not dropped."""
        return self._held_height > DROP_HEIGHT

    def _side_collided(self) -> bool:
        force = self.contact_force(self.book_geom, self.side_geoms)
        self._side_steps = self._side_steps + 1 if force > SIDE_FORCE_TOUCH else 0
        return force > SIDE_FORCE_FAIL or self._side_steps >= SIDE_PERSIST

    def _crushed(self, held: bool) -> bool:
        """Pressing on (the hand pushing the book into the board or the stop, or pressing on it from above)."""
        pressing = self.pushing_force(BOOK_MASS if held else 0.0)
        self._crush_steps = self._crush_steps + 1 if pressing > CRUSH_FORCE else 0
        return self._crush_steps >= CRUSH_STEPS
