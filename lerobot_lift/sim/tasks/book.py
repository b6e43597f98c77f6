"""``book_insertion``: lower a held hardcover book into a shelf slot, release it, push it home on the spine.

Protocol (paper appendix "Per-task protocols"): 0.5 for placing the book into the slot without colliding with the
neighbouring books, 1.0 once the spine has been pushed until the book is fully inserted.

Layout: the shelf board's top is ``FLOOR_Z``; the slot (44 mm for a 32 mm book, 6 mm clearance a side) opens towards
the robot (-x) between two rows of static neighbour books whose spines are flush at ``SHELF_FRONT``; the back wall
stops a fully inserted book flush with them. The robot starts holding the book by its top edge above the slot,
protruding ``START_PROTRUSION`` from the shelf front.

Failure modes (appendix "Extended failure-mode analysis"): ``side_collision`` (the held book presses on a neighbour
or a side wall), ``released_midair`` (opened more than ``RELEASE_HEIGHT`` above the shelf board: the book flips
out), ``book_fell`` (knocked over), and pushing on after bottoming out or after the book is home, which the safety
stop ends (``safety_wrench``). Bottoming out is not visible from the wrist camera (the book's bottom is deep in
the slot); the wrench shows it.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from lerobot_lift.sim.mjcf import section, sub
from lerobot_lift.sim.robot import Workspace
from lerobot_lift.sim.rotations import tilt_angle
from lerobot_lift.sim.tasks.base import LiftTask, Sim, TaskStatus

BOOK_HALF = (0.075, 0.016, 0.11)  # depth (spine to fore-edge), thickness, height
BOOK_MASS = 0.45
FLOOR_Z = 0.03  # top of the shelf board
SHELF_FRONT, SHELF_BACK = 0.40, 0.40 + 2 * BOOK_HALF[0]  # spines of the shelved books / the back wall
SLOT_Y, SLOT_HALF_WIDTH = 0.0, 0.022
SHELF_HALF_Y = 0.25
GRIP_DEPTH = 0.03  # the fingertips are this far below the book's top edge
# The neighbour books, outward from the slot: (thickness, height, rgba). Fixed, as in the paper.
NEIGHBOURS = (
    (0.030, 0.195, (0.16, 0.30, 0.55, 1)),
    (0.036, 0.180, (0.55, 0.42, 0.20, 1)),
    (0.026, 0.200, (0.20, 0.45, 0.30, 1)),
    (0.040, 0.170, (0.45, 0.15, 0.18, 1)),
    (0.032, 0.190, (0.70, 0.62, 0.45, 1)),
    (0.028, 0.185, (0.25, 0.25, 0.35, 1)),
    (0.034, 0.175, (0.50, 0.30, 0.45, 1)),
)

# Randomised start (uniform): book bottom above the board, lateral offset from the slot axis, protrusion, yaw.
START_BOTTOM = (0.215, 0.235)  # m above FLOOR_Z (the tallest neighbour is 0.20)
START_LATERAL = 0.015  # m
START_PROTRUSION = (0.04, 0.06)  # m of book in front of the shelf
START_YAW = 0.03  # rad

SIDE_FORCE = 1.0  # N between the held book and a neighbour that counts as a collision
RELEASE_HEIGHT = 0.01  # m, releasing higher above the board than this is a mid-air release
PLACED_HEIGHT = 0.004  # m, book bottom above the board for "standing on the shelf"
PLACED_TILT = np.deg2rad(8.0)
FELL_TILT = np.deg2rad(25.0)
HOME_TOL = 0.005  # m, spine behind the shelf front minus this means fully inserted
PARK = (2.0, 1.0, 0.5)


class BookInsertion(LiftTask):
    name = "book_insertion"
    description = "insert the book into the shelf slot"
    workspace = Workspace(low=(0.2, -0.25, 0.05), high=(0.6, 0.25, 0.55))
    front_target = (0.45, 0.0, 0.18)
    settle_steps = 60

    def build(self, root: ET.Element) -> None:
        asset = section(root, "asset")
        sub(asset, "material", name="shelf_wood", rgba=(0.62, 0.45, 0.28, 1), specular=0.1)
        cover = (0.50, 0.50, 0.52, 1) if self.flags.grey_book else (0.60, 0.10, 0.12, 1)
        sub(asset, "material", name="book_cover", rgba=cover, specular=0.2)
        sub(asset, "material", name="book_pages", rgba=(0.95, 0.93, 0.85, 1))
        world = section(root, "worldbody")

        shelf = sub(world, "body", name="shelf", pos=(0, 0, 0))
        depth_c, depth_h = (SHELF_FRONT + SHELF_BACK) / 2, (SHELF_BACK - SHELF_FRONT) / 2
        # Priority 3 (above the book's 2): the shelf's own friction governs its contacts with the book.
        static = dict(material="shelf_wood", priority=3, solref=(0.004, 1))
        # Low board friction: a book pushed on its spine slides rather than tips over.
        sub(
            shelf,
            "geom",
            name="shelf_board",
            type="box",
            size=(depth_h + 0.03, SHELF_HALF_Y + 0.015, FLOOR_Z / 2),
            pos=(depth_c + 0.015, 0, FLOOR_Z / 2),
            friction=(0.2, 0.005, 0.0001),
            **static,
        )
        sub(
            shelf,
            "geom",
            name="shelf_back",
            type="box",
            size=(0.01, SHELF_HALF_Y + 0.015, 0.14),
            pos=(SHELF_BACK + 0.01, 0, FLOOR_Z + 0.14),
            **static,
        )
        for side in (1, -1):
            sub(
                shelf,
                "geom",
                name=f"shelf_side{'L' if side > 0 else 'R'}",
                type="box",
                size=(depth_h + 0.03, 0.008, 0.14),
                pos=(depth_c + 0.015, side * (SHELF_HALF_Y + 0.007), FLOOR_Z + 0.14),
                **static,
            )
            y = SLOT_Y + side * SLOT_HALF_WIDTH
            for k, (thick, height, rgba) in enumerate(NEIGHBOURS):
                if abs(y + side * thick) > SHELF_HALF_Y:
                    break
                sub(
                    shelf,
                    "geom",
                    name=f"neighbour{'L' if side > 0 else 'R'}{k}",
                    type="box",
                    size=(depth_h, thick / 2 - 5e-4, height / 2),
                    pos=(depth_c, y + side * thick / 2, FLOOR_Z + height / 2),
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
        jnt = m.joint("book_free")
        self.book_qpos = slice(jnt.qposadr[0], jnt.qposadr[0] + 7)
        self.book_qvel = slice(jnt.dofadr[0], jnt.dofadr[0] + 6)
        self.book_geom = {m.geom("book").id}
        self.pad_geoms = set(sim.robot.pad_geoms)
        self.floor_geom = {m.geom("shelf_board").id}
        self.side_geoms = {
            g for g in range(m.ngeom) if m.geom(g).name.startswith(("neighbour", "shelf_side"))
        }
        self.neighbour_top = FLOOR_Z + max(h for _, h, _ in NEIGHBOURS)
        self.slot_y, self.shelf_front, self.floor_z = SLOT_Y, SHELF_FRONT, FLOOR_Z

    # ----------------------------------------------------------------- reset
    def start_pose(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
        bottom = FLOOR_Z + rng.uniform(*START_BOTTOM)
        y = SLOT_Y + rng.uniform(-START_LATERAL, START_LATERAL)
        x = SHELF_FRONT + BOOK_HALF[0] - rng.uniform(*START_PROTRUSION)
        yaw = rng.uniform(-START_YAW, START_YAW)
        self.side_collision = False
        self.placed = False
        self.last_held_bottom = bottom
        tcp = np.array([x, y, bottom + 2 * BOOK_HALF[2] - GRIP_DEPTH])
        return tcp, np.array([0.0, 0.0, yaw]), 2 * BOOK_HALF[1] + 0.004

    def place_objects(self) -> None:
        robot = self.sim.robot
        mujoco.mj_kinematics(self.sim.model, self.sim.data)
        # Book frame = world-aligned at the hand's yaw; its centre sits below the top edge held by the pads.
        yaw = robot.rpy[2]
        center = robot.tcp_pos + np.array([0.0, 0.0, GRIP_DEPTH - BOOK_HALF[2]])
        quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        self.sim.data.qpos[self.book_qpos] = np.concatenate([center, quat])
        self.sim.data.qvel[self.book_qvel] = 0.0
        self.sim.data.qpos[robot.finger_qpos] = BOOK_HALF[1] - 2e-4
        robot.command_opening(0.0)

    # ----------------------------------------------------------------- privileged state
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

    def book_held(self) -> bool:
        return self.pinched(self.book_geom, 2 * BOOK_HALF[1])

    def on_board(self) -> bool:
        return self.contact_force(self.book_geom, self.floor_geom) > 0.05

    def evaluate(self) -> TaskStatus:
        pos, rot = self.book_pose()
        tilt = tilt_angle(rot)
        if tilt > FELL_TILT:
            return TaskStatus(0.5 if self.placed else 0.0, failure="book_fell")
        held = self.book_held()
        bottom = self.book_bottom()
        if not self.placed:
            if held:
                if self.contact_force(self.book_geom, self.side_geoms) > SIDE_FORCE:
                    return TaskStatus(0.0, failure="side_collision")
                self.last_held_bottom = bottom
            elif self.last_held_bottom - FLOOR_Z > RELEASE_HEIGHT:
                return TaskStatus(0.0, failure="released_midair")
            else:
                in_slot = abs(pos[1] - SLOT_Y) < SLOT_HALF_WIDTH and pos[0] > SHELF_FRONT - BOOK_HALF[0] * 0.5
                self.placed = in_slot and bottom - FLOOR_Z < PLACED_HEIGHT and tilt < PLACED_TILT
        if not self.placed:
            return TaskStatus(0.0)
        home = self.spine_x() > SHELF_FRONT - HOME_TOL and tilt < PLACED_TILT
        return TaskStatus(1.0, success=True) if home else TaskStatus(0.5)
