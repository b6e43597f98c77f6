"""Scripted expert for ``towel_fold``: come down on a corner until the fingertips touch the towel (felt through
the wrench), pinch, arc the corner over onto its neighbour, release; then the same for the other corner on that
side, which folds the towel in half; then stand clear while the cloth settles.

The operator sees the corners well sideways (a few millimetres) and the towel's height badly (a thin plain sheet,
seen along the camera axis): its estimate of the surface is off by about a centimetre, the same way for every
corner of the episode. With force it descends slowly through that uncertainty and closes when the towel pushes
back; the pinch needs the pads on the cloth and not pressed down so hard that the gentle grip cannot close.
Blind, it closes where it believes the surface is, and after an empty grasp tries again from the same belief.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_lift.sim.env import LIFTEnv
from lerobot_lift.sim.experts.base import CLOSED, OPEN, Expert, down_rotation
from lerobot_lift.sim.tasks.towel import RADIUS, TowelFold

# Perception noise (std).
LATERAL_STD = 0.003  # corner positions
DEPTH_STD = 0.008  # the towel surface height (one bias per episode)

TOUCH_FORCE = 1.5  # N of push-back along the approach axis: the fingertips are on the cloth -> close
HOVER = 0.03  # m above the believed surface before descending onto a corner
SLOW_ZONE = 3.0  # depth stds above the believed surface where the descent slows down
SLOW_STEP = 0.0025  # m per step near the surface
# The carried corner follows a slightly flattened half circle about the hinge (a little slack in the cloth).
ARC_FLATTEN = 0.85
CARRY_STEP = 0.015  # m per step along the arc
LAY_HEIGHT = 0.012  # m, TCP height above the table at which a carried corner is released
RELEASE_CLEARANCE = 0.04  # m to rise with open jaws after laying a corner
APPROACH_OPENING = 0.035  # m, jaws just wider than the pinch: the open fingers stay clear of the cloth
BACK_OFF_STEPS = 2  # steps to rise with open jaws after a close, before approaching again
PARK_ABOVE = 0.16  # m above the table to wait at while the final fold settles


@dataclass
class TowelBelief:
    surface_error: float  # believed minus true height of the towel's top surface
    corner_error: np.ndarray  # (4, 2) lateral error of each corner's believed position


class TowelExpert(Expert):
    task = "towel_fold"

    def perceive(self, env: LIFTEnv, rng: np.random.Generator, scale: float) -> TowelBelief:
        n = rng.normal(size=9) * scale
        return TowelBelief(surface_error=DEPTH_STD * n[0], corner_error=LATERAL_STD * n[1:].reshape(4, 2))

    def new_episode(self, env: LIFTEnv) -> None:
        self.closes = 0  # grasp attempts this episode (diagnostics)
        self.wait_open = 0  # steps left to back off with open jaws after a close
        self.clear_to = -1.0  # after letting go: rise, jaws wide open, to this height before anything else
        self.carry_from: np.ndarray | None = None  # where the carried corner was picked up (the arc's start)

    def _plan(self, env: LIFTEnv) -> np.ndarray:
        task: TowelFold = env.lift_task
        robot = env.robot
        tcp = self.tcp(env)
        rot = down_rotation(0.0)
        true_corners = task.corner_positions()
        corners = true_corners.copy()
        corners[:, :2] += self.belief.corner_error
        starts = task.fold_start_corners()
        table = task.world.table_z  # only for the carry's lay height: the laid corner's target is in view

        if task.grasped >= 0:
            held = task.grasped_corner()
            if held < 0 or held not in starts:
                return self.towards(env, tcp + np.array([0, 0, 0.01]), rot, OPEN)  # wrong grip: let go
            targets = task.fold_targets(held)
            # The first fold goes away from the robot, onto the neighbour further along +x; the second's target
            # is set by the first.
            target = corners[max(targets, key=lambda k: corners[k, 0])]
            if self.carry_from is None:
                self.carry_from = tcp[:2].copy()
            offset = true_corners[held] - robot.tcp_pos  # the held vertex hangs a little off the TCP
            goal_xy = target[:2] - offset[:2]
            to_go = goal_xy - tcp[:2]
            dist = float(np.linalg.norm(to_go))
            if dist < 0.012 and tcp[2] < table + LAY_HEIGHT + 0.01:
                self.clear_to = tcp[2] + RELEASE_CLEARANCE
                self.carry_from = None
                return self.towards(env, tcp, rot, OPEN)  # laid on the target corner: release
            nxt = tcp[:2] + to_go * min(1.0, CARRY_STEP / max(dist, 1e-9))
            # A half circle from where the corner was picked up to the goal, hinged halfway: its height follows
            # the distance travelled, so a towel that slides does not flatten the arc and get dragged along.
            span = float(np.linalg.norm(goal_xy - self.carry_from))
            done = min(float(np.linalg.norm(nxt - self.carry_from)), span)
            z_des = table + LAY_HEIGHT + _arc_height(span - done, span / 2)
            if tcp[2] < z_des - 0.03:  # well below the arc: lift first
                return self.towards(env, np.array([tcp[0], tcp[1], z_des]), rot, CLOSED, 0.02)
            return self.towards(env, np.array([nxt[0], nxt[1], z_des]), rot, CLOSED, 0.025)

        if tcp[2] < self.clear_to:
            # Just let go: back straight off the cloth with the jaws wide, so they cannot pinch it again.
            return self.towards(env, np.array([tcp[0], tcp[1], self.clear_to + 0.005]), rot, OPEN, 0.02)
        self.clear_to = -1.0
        if task.folded():
            # Both corners are down on their targets: stand clear while the cloth settles.
            park = np.array([tcp[0], tcp[1], max(tcp[2], table + PARK_ABOVE)])
            return self.towards(env, park, rot, OPEN, 0.02)
        # Nothing held: pick the start corner nearest the gripper and come down on it.
        pick = min(starts, key=lambda k: np.linalg.norm(corners[k, :2] - tcp[:2]))
        corner = corners[pick]
        surface = (
            true_corners[pick, 2] + RADIUS + self.belief.surface_error
        )  # believed top of the cloth there
        lateral = float(np.linalg.norm(corner[:2] - tcp[:2]))
        if self.wait_open > 0 or robot.target.opening < APPROACH_OPENING - 1e-6:
            # Jaws closed (e.g. after an empty grasp or a fold): open and back up before the next try.
            self.wait_open = max(0, self.wait_open - 1)
            return self.towards(
                env, np.array([tcp[0], tcp[1], max(tcp[2], surface + 0.02)]), rot, APPROACH_OPENING
            )
        if lateral > 0.004:
            if lateral < 0.015:  # nearly there (the corner shifted a little): re-centre at this height
                return self.towards(
                    env, np.array([corner[0], corner[1], tcp[2]]), rot, APPROACH_OPENING, 0.01
                )
            above = np.array(
                [corner[0], corner[1], max(surface + HOVER, min(tcp[2], surface + HOVER + 0.05))]
            )
            if tcp[2] < surface + 0.02 and lateral > 0.02:
                above[:2] = tcp[:2]  # rise before moving across the cloth
            return self.towards(env, above, rot, APPROACH_OPENING, 0.02)
        # The fingertips are at the TCP: touching down means the TCP reaches the cloth's top.
        if self.use_force:
            touched = -self.wrench(env)[2] > TOUCH_FORCE
        else:
            touched = tcp[2] <= surface + 1e-4
        if touched:
            # Close where the touch was felt (or is believed). If that grasp comes up empty, open and retry.
            self.closes += 1
            self.wait_open = BACK_OFF_STEPS
            return self.towards(env, tcp, rot, CLOSED)
        slow = tcp[2] < surface + SLOW_ZONE * DEPTH_STD + 0.005
        step = SLOW_STEP if slow else 0.01
        if not self.use_force:
            step = min(step, max(tcp[2] - surface, 1e-4))
        return self.towards(env, np.array([corner[0], corner[1], tcp[2] - step]), rot, APPROACH_OPENING, step)


def _arc_height(dist: float, r: float) -> float:
    """Height of the folding arc (hinged ``r`` from the target) with the carried corner ``dist`` from its target."""
    return ARC_FLATTEN * float(np.sqrt(max(0.0, dist * (2 * r - dist)))) if dist < 2 * r else 0.0
