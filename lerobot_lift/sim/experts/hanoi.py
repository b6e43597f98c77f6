"""Scripted expert for ``hanoi_ring``: level the ring, centre it over the pole, slide it down, back off jams."""

from __future__ import annotations

import numpy as np

from lerobot_lift.sim.env import LiftEnv
from lerobot_lift.sim.experts.base import CLOSED, Expert, rotation_aligning
from lerobot_lift.sim.rotations import tilt_angle
from lerobot_lift.sim.tasks.hanoi import (
    RING_BELOW_TIPS,
    RING_HALF_H,
    RING_R_IN,
    RING_R_OUT,
    HanoiRing,
)

ALIGN_TOL = 4e-4  # m, lateral error under which the ring may descend onto the pole (clearance is 1 mm)
TILT_TOL = np.deg2rad(1.5)
HOVER = 0.008  # m, ring bottom above the pole top while aligning
JAM_FORCE = 3.0  # N, resisting force along the approach axis that means "blocked" before the ring is seated
CONTACT_FORCE = 8.0  # N in any direction: something (the pole, the base) is in the way
BACKOFF = 0.012  # m, how far to lift off a jam before re-aligning
GRASP_OPENING = 2 * RING_R_OUT + 0.02


class HanoiExpert(Expert):
    """Privileged expert for the ring task.

    Args:
        approach_error: a deliberate lateral aiming error (m, world x/y) kept until the first jam is felt; used to
            demonstrate the force event (the expert then re-localises the pole and succeeds).
    """

    task = "hanoi_ring"

    def __init__(self, approach_error: tuple[float, float] = (0.0, 0.0)) -> None:
        self.approach_error = np.asarray(approach_error, dtype=float)
        super().__init__()

    def reset(self) -> None:
        super().reset()
        self.aim_error = self.approach_error.copy()
        self.lift_to: float | None = None  # ring-bottom height to back off to after a jam
        self.backoffs = 0

    def _plan(self, env: LiftEnv) -> np.ndarray:
        task: HanoiRing = env.lift_task
        robot = env.robot
        if not task.ring_in_hand():
            return self._regrasp(env)
        tcp, rot = robot.tcp_pos, robot.tcp_rot
        ring_pos, ring_rot = task.ring_pose()
        axis = ring_rot[:, 2] if ring_rot[2, 2] < 0 else -ring_rot[:, 2]  # the ring axis, pointing down
        rot_des = rotation_aligning(axis, np.array([0.0, 0.0, -1.0])) @ rot
        lateral = task.pole_xy + self.aim_error - ring_pos[:2]
        bottom = task.ring_bottom()
        radial = float(np.linalg.norm(ring_pos[:2] - task.pole_xy))
        engaged = radial < RING_R_IN + 1e-3 and bottom < task.pole_top - 0.002
        resisting = -env.wrench[2]  # the approach axis is +z: a push back on the tool reads negative fz

        blocked = resisting > JAM_FORCE or float(np.linalg.norm(env.wrench[:3])) > CONTACT_FORCE
        if blocked and engaged and bottom < task.base_top + 0.01:
            # Around the pole and just above the base, but the fingertips are blocked (the ring slipped up in
            # the grasp): let go, the ring drops the last millimetres onto the base.
            return robot.action_towards(tcp, rot_des, GRASP_OPENING)
        if blocked and bottom > task.base_top + 0.004 and self.lift_to is None:
            # Blocked before the seat: on the pole top (lateral error) or wedged (tilt). Back off, re-localise.
            self.lift_to = bottom + BACKOFF
            self.aim_error = np.zeros(2)
            self.backoffs += 1
        if self.lift_to is not None:
            if bottom >= self.lift_to - 1e-3:
                self.lift_to = None
            else:
                return robot.action_towards(
                    tcp + np.array([0, 0, self.lift_to - bottom]), rot_des, CLOSED, 0.01
                )

        aligned = np.linalg.norm(lateral) < ALIGN_TOL and tilt_angle(ring_rot) < TILT_TOL
        if not engaged and bottom < task.pole_top - 0.001:
            # Below the pole top without the pole through the hole, i.e. beside the pole: rise before moving.
            return robot.action_towards(
                tcp + np.array([0, 0, task.pole_top + HOVER - bottom]), rot_des, CLOSED, 0.01
            )
        if engaged:
            bottom_des = task.base_top - 0.002  # slide down and press lightly onto the base
            step = 0.008
        elif aligned:
            bottom_des, step = bottom - 0.006, 0.006
        else:
            bottom_des, step = max(task.pole_top + HOVER, bottom - 0.01), 0.01
        delta = np.array([lateral[0], lateral[1], bottom_des - bottom])
        return robot.action_towards(tcp + delta, rot_des, CLOSED, step)

    def _regrasp(self, env: LiftEnv) -> np.ndarray:
        """The ring is not held (dropped, or released on the pole): open, come down around it, close."""
        task: HanoiRing = env.lift_task
        robot = env.robot
        tcp, rot = robot.tcp_pos, robot.tcp_rot
        ring_pos, ring_rot = task.ring_pose()
        axis = ring_rot[:, 2] if ring_rot[2, 2] < 0 else -ring_rot[:, 2]
        rot_des = rotation_aligning(rot[:, 2], axis) @ rot
        grasp = ring_pos - axis * (RING_BELOW_TIPS - RING_HALF_H)  # the reset grasp, seen from the ring
        lateral = np.linalg.norm((grasp - tcp)[:2])
        if robot.opening < GRASP_OPENING - 0.005 and lateral > 0.003:  # open while clearing away
            return robot.action_towards(tcp + np.array([0, 0, 0.01]), rot_des, GRASP_OPENING)
        if lateral > 0.003:
            above = np.array([grasp[0], grasp[1], max(grasp[2] + 0.03, tcp[2])])
            return robot.action_towards(above, rot_des, GRASP_OPENING)
        if np.linalg.norm(grasp - tcp) > 0.0015:
            return robot.action_towards(grasp, rot_des, GRASP_OPENING, 0.01)
        return robot.action_towards(grasp, rot_des, CLOSED)
