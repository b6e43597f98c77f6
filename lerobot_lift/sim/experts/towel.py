"""Scripted expert for ``towel_fold``: touch down on a corner (felt through the wrench), pinch, arc it over onto
the opposite corner, release; then the same for a crease corner."""

from __future__ import annotations

import numpy as np

from lerobot_lift.sim.env import LiftEnv
from lerobot_lift.sim.experts.base import CLOSED, OPEN, Expert, down_rotation
from lerobot_lift.sim.tasks.towel import SIZE, TowelFold

TOUCH_FORCE = 1.5  # N of push-back along the approach axis: the fingertips are on the cloth -> close
HOVER = 0.04  # m above a corner before descending onto it
FOLD_RADIUS = SIZE * np.sqrt(2) / 2  # both folds swing a corner across a full diagonal, hinged at its middle
# The carried corner follows a slightly flattened half circle about the hinge (a little slack in the cloth).
ARC_FLATTEN = 0.85
CARRY_STEP = 0.015  # m per step along the arc
LAY_HEIGHT = 0.012  # m, TCP height at which a carried corner is released
RELEASE_CLEARANCE = 0.04  # m to rise with open jaws after laying a corner
APPROACH_OPENING = 0.035  # m, jaws just wider than the pinch: the open fingers stay clear of the cloth
BACK_OFF_STEPS = 2  # steps to rise with open jaws after a close, before approaching again


class TowelExpert(Expert):
    task = "towel_fold"

    def reset(self) -> None:
        super().reset()
        self.closes = 0  # grasp attempts this episode (diagnostics)
        self.wait_open = 0  # steps left to back off with open jaws after a close
        self.clear_to = -1.0  # after letting go: rise, jaws wide open, to this height before anything else

    def _plan(self, env: LiftEnv) -> np.ndarray:
        task: TowelFold = env.lift_task
        robot = env.robot
        tcp = robot.tcp_pos
        rot = down_rotation(0.0)
        corners = task.corner_positions()
        starts = task.fold_start_corners()

        if task.grasped >= 0:
            held = task.grasped_corner()
            if held < 0 or held not in starts:
                return robot.action_towards(tcp + np.array([0, 0, 0.01]), rot, OPEN)  # wrong grip: let go
            target = corners[(held + 2) % 4]
            offset = corners[held] - tcp  # the held vertex hangs a little off the TCP
            goal_xy = target[:2] - offset[:2]
            to_go = goal_xy - tcp[:2]
            dist = float(np.linalg.norm(to_go))
            if dist < 0.012 and tcp[2] < LAY_HEIGHT + 0.01:
                self.clear_to = tcp[2] + RELEASE_CLEARANCE
                return robot.action_towards(tcp, rot, OPEN)  # laid on the target corner: release
            nxt = tcp[:2] + to_go * min(1.0, CARRY_STEP / max(dist, 1e-9))
            z_des = LAY_HEIGHT + _arc_height(float(np.linalg.norm(goal_xy - nxt)))
            if tcp[2] < z_des - 0.03:  # well below the arc: lift first
                return robot.action_towards(np.array([tcp[0], tcp[1], z_des]), rot, CLOSED, 0.02)
            return robot.action_towards(np.array([nxt[0], nxt[1], z_des]), rot, CLOSED, 0.025)

        if tcp[2] < self.clear_to:
            # Just let go: back straight off the cloth with the jaws wide, so they cannot pinch it again.
            return robot.action_towards(np.array([tcp[0], tcp[1], self.clear_to + 0.005]), rot, OPEN, 0.02)
        self.clear_to = -1.0
        # Nothing held: pick the start corner nearest the gripper and come down on it.
        pick = min(starts, key=lambda k: np.linalg.norm(corners[k, :2] - tcp[:2]))
        corner = corners[pick]
        lateral = float(np.linalg.norm(corner[:2] - tcp[:2]))
        if self.wait_open > 0 or robot.target.opening < APPROACH_OPENING - 1e-6:
            # Jaws closed (e.g. after an empty grasp or a fold): open and back up before the next try.
            self.wait_open = max(0, self.wait_open - 1)
            return robot.action_towards(
                np.array([tcp[0], tcp[1], max(tcp[2], corner[2] + 0.02)]), rot, APPROACH_OPENING
            )
        if lateral > 0.004:
            above = np.array(
                [corner[0], corner[1], max(corner[2] + HOVER, min(tcp[2], corner[2] + HOVER + 0.05))]
            )
            if tcp[2] < corner[2] + 0.02 and lateral > 0.02:
                above[:2] = tcp[:2]  # rise before moving across the cloth
            return robot.action_towards(above, rot, APPROACH_OPENING, 0.02)
        resisting = -env.wrench[2]
        if resisting > TOUCH_FORCE:
            # The wrench says the pads are on the cloth: close. If that grasp comes up empty, open and retry.
            self.closes += 1
            self.wait_open = BACK_OFF_STEPS
            return robot.action_towards(tcp + np.array([0, 0, -0.002]), rot, CLOSED)
        step = 0.01 if tcp[2] > corner[2] + 0.025 else 0.003
        return robot.action_towards(
            np.array([corner[0], corner[1], tcp[2] - step]), rot, APPROACH_OPENING, step
        )


def _arc_height(dist: float) -> float:
    """Height of the folding arc when the carried corner is ``dist`` (horizontal) from its target corner."""
    r = FOLD_RADIUS
    return ARC_FLATTEN * float(np.sqrt(max(0.0, dist * (2 * r - dist)))) if dist < 2 * r else 0.0
