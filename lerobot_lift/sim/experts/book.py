"""Scripted expert for ``book_insertion``: align over the slot, lower until the board pushes back, release, then
push the spine until the stop pushes back.

The operator sees the slot and the book well sideways and badly in depth: it estimates the slot's lateral
position to a few millimetres, the board height, the grip depth and the slot's depth to a centimetre or more.
With force it lowers slowly through its uncertainty and releases when the board pushes back (and so learns
where the board is), slides off a neighbour it brushes, and stops pushing when the stop pushes back. Blind, it
releases where it believes the board is and pushes to where it believes the stop is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_lift.sim.env import LIFTEnv
from lerobot_lift.sim.experts.base import CLOSED, Expert, down_rotation
from lerobot_lift.sim.robot import FINGER_HALF
from lerobot_lift.sim.tasks.book import BOOK_HALF, BOOK_MASS, START_PROTRUSION, BookInsertion

# Perception noise (std): sideways the camera resolves millimetres, along its axis about a centimetre.
LATERAL_STD = 0.002  # slot y
DEPTH_STD = 0.012  # board height, slot depth
GRIP_STD = 0.004  # grip depth (the book's top edge is near the fingers)
NEIGHBOUR_TOP_STD = 0.005

ALIGN_TOL = 0.0015  # m, lateral error allowed before lowering into the slot (clearance 6 mm a side)
YAW_TOL = 0.01  # rad
CLEARANCE = 0.012  # m, book bottom above the neighbours while aligning
SLOW_ZONE = 3.0  # estimate stds: approach a contact slowly from this far
FAST_STEP, SLOW_STEP = 0.012, 0.002  # m per step
BOTTOM_FORCE = 3.0  # N of push-back beyond the book's weight: the book has bottomed out -> release
BRUSH_FORCE = 1.0  # N sideways: the book touches a neighbour -> slide off it
BRUSH_SHIFT = 0.0015  # m per step away from a brushed neighbour
HOME_FORCE = 4.0  # N of push-back on the spine: the book is home -> stop pushing
HOLD_STEPS = 3  # steps to hold a finished push before backing off
PUSH_HEIGHT = 0.16  # m, TCP above the board while pushing (the palm, 75 mm up, clears the book top)
SAFE_ABOVE_TOP = 0.03  # m, TCP above the book top when moving over it with open fingers
RELEASE_OPENING = 2 * BOOK_HALF[1] + 0.03
BOOK_HEIGHT = 2 * BOOK_HALF[2]


@dataclass
class BookBelief:
    slot_y: float
    floor_z: float
    stop_x: float
    grip_depth: float
    neighbour_top: float
    front_x: float


class BookExpert(Expert):
    task = "book_insertion"

    def perceive(self, env: LIFTEnv, rng: np.random.Generator, scale: float) -> BookBelief:
        w = env.lift_task.world
        n = rng.normal(size=6) * scale
        return BookBelief(
            slot_y=w.slot_y + LATERAL_STD * n[0],
            floor_z=w.floor_z + DEPTH_STD * n[1],
            stop_x=w.stop_x + DEPTH_STD * n[2],
            grip_depth=w.grip_depth + GRIP_STD * n[3],
            neighbour_top=w.neighbour_top + NEIGHBOUR_TOP_STD * n[4],
            front_x=w.front_x + LATERAL_STD * n[5],  # the shelf's front edge, seen as sharply as the slot
        )

    def new_episode(self, env: LIFTEnv) -> None:
        self.side_shift = 0.0  # accumulated slide-off from brushed neighbours
        self.bottomed = False  # remembered so the release is not undone if the force fades as fingers open
        self.released_at: float | None = None  # TCP height at the release (then the board height is known)
        self.home_steps = 0  # steps holding a finished push
        self.brushes = 0

    def _plan(self, env: LIFTEnv) -> np.ndarray:
        task: BookInsertion = env.lift_task
        if task.book_held() and not task.placed and not self.bottomed:
            return self._insert(env, task)
        return self._push(env, task)

    def _bottom(self, tcp_z: float) -> float:
        """Believed height of the book's bottom for the TCP at ``tcp_z``."""
        return tcp_z - (BOOK_HEIGHT - self.belief.grip_depth)

    def _insert(self, env: LIFTEnv, task: BookInsertion) -> np.ndarray:
        b = self.belief
        robot = env.robot
        tcp = self.tcp(env)
        pos, rot = task.book_pose()
        book_yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
        # Rotate the hand by the book's yaw error so the book's faces end up parallel to the slot walls.
        rot_des = down_rotation(robot.rpy[2] - book_yaw)
        force = self.world_force(env)
        bottom = self._bottom(tcp[2])
        inside = bottom < b.neighbour_top + 0.002
        if inside and abs(force[1]) > BRUSH_FORCE:
            # Pressing on a neighbour: it pushes the book back towards the slot's middle. Follow the push.
            self.side_shift += np.sign(force[1]) * BRUSH_SHIFT
            self.brushes += 1
        lateral = b.slot_y + self.side_shift - pos[1]
        push_back = force[2] + BOOK_MASS * 9.81  # upward push on the hand beyond the hanging book's weight
        if self.use_force:
            bottomed = push_back > BOTTOM_FORCE
        else:
            bottomed = bottom <= b.floor_z
        if bottomed:
            self.bottomed = True
            self.released_at = float(tcp[2])
            return self.towards(env, tcp, rot_des, RELEASE_OPENING)
        # Protruding from the shelf as at the start: a book another policy drove out of the shelf would be set
        # on the board's edge and tip off it, one driven in over the stop would come down on the stop.
        depth_error = b.front_x + BOOK_HALF[0] - float(np.mean(START_PROTRUSION)) - pos[0]
        forward = depth_error if abs(depth_error) > 0.5 * np.ptp(START_PROTRUSION) + 0.002 else 0.0
        aligned = abs(lateral) < ALIGN_TOL and abs(book_yaw) < YAW_TOL and forward == 0.0
        if not aligned and not inside:
            up = max(0.0, b.neighbour_top + CLEARANCE - bottom)
            move = np.array([forward, lateral, up])
            return self.towards(env, tcp + move, rot_des, CLOSED, 0.01)
        slow = bottom - b.floor_z < SLOW_ZONE * DEPTH_STD + 0.01
        step = SLOW_STEP if slow else FAST_STEP
        if not self.use_force:
            step = min(step, max(bottom - b.floor_z, 0.0))  # stop where the board is believed to be
        return self.towards(env, tcp + np.array([0.0, lateral, -step]), rot_des, CLOSED, max(step, 1e-4))

    def _push(self, env: LIFTEnv, task: BookInsertion) -> np.ndarray:
        b = self.belief
        robot = env.robot
        tcp = self.tcp(env)
        pos, _ = task.book_pose()
        rot_des = down_rotation(0.0)
        spine = task.spine_x()
        floor = b.floor_z
        if self.use_force and self.released_at is not None:
            floor = self.released_at - (
                BOOK_HEIGHT - b.grip_depth
            )  # the board is where the book bottomed out
        top = floor + BOOK_HEIGHT
        safe_z = top + SAFE_ABOVE_TOP
        push_z = floor + PUSH_HEIGHT
        contact_x = spine - FINGER_HALF[0] - 0.002  # TCP x with the fingers just touching the spine
        ready_x = contact_x - 0.02
        over_book = tcp[0] > spine - FINGER_HALF[0] + 0.004 and abs(tcp[1] - pos[1]) < 0.05
        if self.home_steps >= HOLD_STEPS:
            return self.towards(env, np.array([ready_x - 0.03, tcp[1], push_z + 0.05]), rot_des, CLOSED, 0.02)
        if robot.opening > 0.01:
            # Just released: lift the open fingers clear of the book, then close them.
            opening = CLOSED if tcp[2] > safe_z - 0.015 else RELEASE_OPENING
            return self.towards(env, np.array([tcp[0], tcp[1], max(tcp[2], safe_z)]), rot_des, opening, 0.015)
        if over_book:
            if tcp[2] < safe_z - 0.01:
                return self.towards(env, np.array([tcp[0], tcp[1], safe_z]), rot_des, CLOSED, 0.015)
            return self.towards(env, np.array([ready_x, pos[1], tcp[2]]), rot_des, CLOSED, 0.015)
        if tcp[2] > push_z + 0.003:
            if tcp[0] > ready_x + 0.01:
                return self.towards(env, np.array([ready_x, pos[1], tcp[2]]), rot_des, CLOSED, 0.015)
            return self.towards(env, np.array([ready_x, pos[1], push_z]), rot_des, CLOSED, 0.02)
        home_x = b.stop_x - 2 * BOOK_HALF[0]  # believed spine x once the book meets the stop
        resisting = -self.world_force(env)[0]  # pushing along +x: the spine pushes back along -x
        if self.use_force:
            home = resisting > HOME_FORCE and spine > home_x - SLOW_ZONE * DEPTH_STD - 0.01
        else:
            home = spine >= home_x - 1e-3
        if home or self.home_steps > 0:
            self.home_steps += 1  # hold where the push ended (force-blind: against what it does not feel)
            hold = tcp if self.use_force else np.array([tcp[0] + max(0.0, home_x - spine), pos[1], push_z])
            return self.towards(env, hold, rot_des, CLOSED, SLOW_STEP)
        slow = spine > home_x - SLOW_ZONE * DEPTH_STD - 0.01
        step = SLOW_STEP if slow else 0.01
        if not self.use_force:
            step = min(step, max(home_x - spine, 1e-4))
        return self.towards(env, np.array([tcp[0] + step, pos[1], push_z]), rot_des, CLOSED, step)
