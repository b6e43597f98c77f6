"""Scripted expert for ``book_insertion``: align over the slot, lower until the wrench says the book bottomed out,
release, then push the spine until the wrench says the book is home."""

from __future__ import annotations

import numpy as np

from lerobot_lift.sim.env import LiftEnv
from lerobot_lift.sim.experts.base import CLOSED, Expert, down_rotation
from lerobot_lift.sim.robot import FINGER_HALF
from lerobot_lift.sim.tasks.book import BOOK_HALF, BookInsertion

ALIGN_TOL = 0.0015  # m, lateral error allowed before lowering into the slot (clearance 6 mm a side)
YAW_TOL = 0.01  # rad
CLEARANCE = 0.012  # m, book bottom above the neighbours while aligning
BOTTOM_FORCE = 3.0  # N of push-back along the approach axis: the book has bottomed out -> release
HOME_FORCE = 4.0  # N of push-back on the spine: the book is home -> stop pushing
PUSH_HEIGHT = 0.16  # m, TCP above the board while pushing (the palm, 75 mm up, clears the book top)
SAFE_ABOVE_TOP = 0.03  # m, TCP above the book top when moving over it with open fingers
RELEASE_OPENING = 2 * BOOK_HALF[1] + 0.03


class BookExpert(Expert):
    task = "book_insertion"

    def reset(self) -> None:
        super().reset()
        self.bottomed = False  # remembered so the release is not undone if the force fades as fingers open

    def _plan(self, env: LiftEnv) -> np.ndarray:
        task: BookInsertion = env.lift_task
        if task.book_held() and not task.placed:
            return self._insert(env, task)
        return self._push(env, task)

    def _insert(self, env: LiftEnv, task: BookInsertion) -> np.ndarray:
        robot = env.robot
        tcp = robot.tcp_pos
        pos, rot = task.book_pose()
        book_yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
        # Rotate the hand by the book's yaw error so the book's faces end up parallel to the slot walls.
        rot_des = down_rotation(robot.rpy[2] - book_yaw)
        lateral = task.slot_y - pos[1]
        bottom = task.book_bottom()
        resisting = -env.wrench[2]
        inside = bottom < task.neighbour_top + 0.002
        low = bottom - task.floor_z < 0.01
        if low and (self.bottomed or resisting > BOTTOM_FORCE):
            self.bottomed = True  # force says: on the board. Open, do not push on.
            return robot.action_towards(tcp, rot_des, RELEASE_OPENING)
        aligned = abs(lateral) < ALIGN_TOL and abs(book_yaw) < YAW_TOL
        if not aligned:
            if inside and abs(lateral) > 0.004:
                # Misaligned inside the slot: lift out before correcting sideways.
                return robot.action_towards(tcp + np.array([0, 0, 0.01]), rot_des, CLOSED, 0.01)
            up = max(0.0, task.neighbour_top + CLEARANCE - bottom) if not inside else 0.0
            return robot.action_towards(tcp + np.array([0, lateral, up]), rot_des, CLOSED, 0.01)
        step = 0.012 if bottom - task.floor_z > 0.03 else 0.004
        return robot.action_towards(tcp + np.array([0.0, lateral, -step]), rot_des, CLOSED, step)

    def _push(self, env: LiftEnv, task: BookInsertion) -> np.ndarray:
        robot = env.robot
        tcp = robot.tcp_pos
        pos, _ = task.book_pose()
        rot_des = down_rotation(0.0)
        spine = task.spine_x()
        safe_z = task.book_bottom() + 2 * BOOK_HALF[2] + SAFE_ABOVE_TOP
        push_z = task.floor_z + PUSH_HEIGHT
        contact_x = spine - FINGER_HALF[0] - 0.002  # TCP x with the fingers just touching the spine
        ready_x = contact_x - 0.02
        over_book = tcp[0] > spine - FINGER_HALF[0] + 0.004 and abs(tcp[1] - pos[1]) < 0.05
        if robot.opening > 0.01:
            # Just released: lift the open fingers clear of the book, then close them.
            opening = CLOSED if tcp[2] > safe_z - 0.015 else RELEASE_OPENING
            return robot.action_towards(
                np.array([tcp[0], tcp[1], max(tcp[2], safe_z)]), rot_des, opening, 0.015
            )
        if over_book:
            if tcp[2] < safe_z - 0.01:
                return robot.action_towards(np.array([tcp[0], tcp[1], safe_z]), rot_des, CLOSED, 0.015)
            return robot.action_towards(np.array([ready_x, pos[1], tcp[2]]), rot_des, CLOSED, 0.015)
        if tcp[2] > push_z + 0.003:
            if tcp[0] > ready_x + 0.01:
                return robot.action_towards(np.array([ready_x, pos[1], tcp[2]]), rot_des, CLOSED, 0.015)
            return robot.action_towards(np.array([ready_x, pos[1], push_z]), rot_des, CLOSED, 0.02)
        resisting = -env.wrench[0]  # pushing along +x: the spine pushes back along -x
        if resisting > HOME_FORCE and spine > task.shelf_front - 0.01:
            return robot.action_towards(tcp, rot_des, CLOSED)  # home: the back wall pushes back; stop
        step = 0.01 if spine < task.shelf_front - 0.015 else 0.004
        return robot.action_towards(np.array([tcp[0] + step, pos[1], push_z]), rot_des, CLOSED, step)
