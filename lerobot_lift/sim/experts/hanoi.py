"""Scripted expert for ``hanoi_ring``: level the ring, centre it over the pole, lower it; on landing on the pole's
top, read from the wrench's torque on which side the pole is, shift, and try again; release on the base.

The operator sees the pole and the ring in the hand to a few millimetres, the heights to about a centimetre.
The ring's clearance is 1 mm, so the first descent usually lands on the pole top. With force the expert feels
the landing (the push-back along the approach axis) and locates the pole from where the push acts (the torque
about the TCP over the force gives the contact point under the ring), lifts a little and shifts; once the ring
is around the pole it slides down, the base pushes back evenly, and the expert lets go. Blind, it lowers the
ring to where it believes the base is and lets go there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_lift.sim.env import LIFTEnv
from lerobot_lift.sim.experts.base import CLOSED, Expert, rotation_aligning
from lerobot_lift.sim.tasks.hanoi import RING_HALF_H, RING_MASS, RING_R_IN, RING_R_OUT, HanoiRing

# Perception noise (std).
LATERAL_STD = 0.002  # pole position
DEPTH_STD = 0.01  # pole top and base heights
OFFSET_STD = 0.0007  # ring offset in the hand (near the camera, well seen)
TILT_STD = np.deg2rad(1.5)  # ring tilt in the hand
BELOW_TIPS_STD = 0.001

ALIGN_TOL = 5e-4  # m, lateral error (believed) under which the ring may descend
TILT_TOL = np.deg2rad(1.5)
HOVER = 0.01  # m, ring bottom above the (believed) pole top while aligning, beyond the depth margin
SLOW_ZONE = 3.0  # depth stds above a believed contact where the descent slows down
FAST_STEP, SLOW_STEP = 0.01, 0.003
CONTACT_FORCE = 1.5  # N of push-back along the approach axis: something is under the ring
LIFT = 0.004  # m to lift off the pole top before shifting
FIRST_SHIFT = 0.0015  # m, the first correction towards where the pole top pushed; halved on overshooting
MIN_SHIFT = 0.0004
GRASP_OPENING = 2 * RING_R_OUT + 0.02
CLEAR = 0.03  # m to rise with open jaws after letting go


@dataclass
class HanoiBelief:
    pole_xy: np.ndarray
    pole_top: float
    base_top: float
    # The ring in the hand is close to the camera and tracked as it slips: its seen pose is the true one off by
    # these per-episode errors (TCP frame).
    offset_error: np.ndarray  # of the ring centre (m)
    tilt_error: float  # of its axis about the pinch axis (rad)


class HanoiExpert(Expert):
    """Operator for the ring task.

    Args:
        approach_error: a deliberate lateral aiming error (m, world x/y) on top of the perception noise, kept
            until the first landing is felt; used to demonstrate the force event.
    """

    task = "hanoi_ring"

    def __init__(self, approach_error: tuple[float, float] = (0.0, 0.0), **kwargs) -> None:
        self.approach_error = np.asarray(approach_error, dtype=float)
        super().__init__(**kwargs)

    def perceive(self, env: LIFTEnv, rng: np.random.Generator, scale: float) -> HanoiBelief:
        w = env.lift_task.world
        n = rng.normal(size=8) * scale
        return HanoiBelief(
            pole_xy=np.array(w.pole_xy) + LATERAL_STD * n[:2],
            pole_top=w.pole_top + DEPTH_STD * n[2],
            base_top=w.base_top + DEPTH_STD * n[3],
            offset_error=np.array([OFFSET_STD * n[4], 0.0, BELOW_TIPS_STD * n[6]]),
            tilt_error=float(TILT_STD * n[5]),
        )

    def new_episode(self, env: LIFTEnv) -> None:
        self.aim_error = self.approach_error.copy()  # the deliberate error, until the first landing
        self.correction = self.aim_error.copy()  # shift of the aim point learnt from landings
        self.lift_to: float | None = None  # ring-bottom height to rise to after a landing
        self.landings = 0
        self.felt_top: float | None = None  # ring-bottom height at which the pole top was felt
        self.shift = FIRST_SHIFT
        self.last_direction: np.ndarray | None = None
        self.released = False
        self.release_steps = 0

    # ----- believed geometry --------------------------------------------------------------------------
    def _ring_in_hand(self, env: LIFTEnv) -> tuple[np.ndarray, np.ndarray]:
        """The ring's centre and axis (pointing down the approach axis) in the TCP frame, as seen."""
        rot = env.robot.tcp_rot
        pos, ring_rot = env.lift_task.ring_pose()
        offset = rot.T @ (pos - env.robot.tcp_pos) + self.belief.offset_error
        axis = rot.T @ ring_rot[:, 2]
        axis = axis if axis[2] > 0 else -axis
        c, s = np.cos(self.belief.tilt_error), np.sin(self.belief.tilt_error)
        axis = np.array([c * axis[0] + s * axis[2], axis[1], -s * axis[0] + c * axis[2]])
        return offset, axis

    def _ring(self, env: LIFTEnv) -> tuple[np.ndarray, np.ndarray, float]:
        """Believed ring centre (world), its axis pointing down (world) and its bottom height."""
        rot = env.robot.tcp_rot
        tcp = self.tcp(env)
        offset, axis_tcp = self._ring_in_hand(env)
        center = tcp + rot @ offset
        axis = rot @ axis_tcp
        bottom = center[2] - RING_HALF_H * abs(axis[2]) - RING_R_OUT * float(np.linalg.norm(axis[:2]))
        return center, axis, bottom

    def _contact_direction(self, env: LIFTEnv, center: np.ndarray) -> np.ndarray | None:
        """Unit direction (world xy), seen from the believed hole centre, in which the push under the ring acts;
        ``None`` without a push."""
        rot = env.data.site_xmat[env.ft.site].reshape(3, 3)
        wrench = self.wrench(env)
        tcp = env.robot.tcp_pos
        # Take away what the held ring alone weighs (it hangs at its centre) to keep the push of the contact.
        weight = np.array([0.0, 0.0, -RING_MASS * 9.81])
        force = rot @ wrench[:3] - weight
        torque = rot @ wrench[3:] - np.cross(center - tcp, weight)
        if force[2] < CONTACT_FORCE:
            return None
        pz = center[2] - RING_HALF_H - tcp[2]  # the contact lies on the ring's bottom face
        px = (pz * force[0] - torque[1]) / force[2]
        py = (torque[0] + pz * force[1]) / force[2]
        v = tcp[:2] + np.array([px, py]) - center[:2]
        return v / max(float(np.linalg.norm(v)), 1e-9)

    def _plan(self, env: LIFTEnv) -> np.ndarray:
        task: HanoiRing = env.lift_task
        robot = env.robot
        b = self.belief
        tcp = self.tcp(env)
        if self.released or not task.ring_in_hand():
            return self._after_release(env, task)
        center, axis, bottom = self._ring(env)
        rot_des = rotation_aligning(axis, np.array([0.0, 0.0, -1.0])) @ robot.tcp_rot
        aim = b.pole_xy + self.correction
        lateral = aim - center[:2]
        contact = self._contact_direction(env, center) if self.use_force else None

        if contact is not None and self.lift_to is None:
            direction = contact
            if self._on_base(bottom):
                return self._release(env, tcp, rot_des)  # around the pole and pushed back: on the base
            else:
                # On the pole top: the push acts beyond the hole's rim, on the pole's side. Step that way; a
                # reversal means the last step overshot, so halve.
                if self.last_direction is not None and float(direction @ self.last_direction) < 0.0:
                    self.shift = max(MIN_SHIFT, self.shift / 2)
                self.correction += direction * self.shift - self.aim_error
                self.aim_error = np.zeros(2)
                self.last_direction = direction
                self.lift_to = bottom + LIFT
                self.landings += 1
                self.felt_top = bottom
                b.pole_top = bottom
        if self.lift_to is not None:
            if bottom >= self.lift_to - 5e-4:
                self.lift_to = None
            else:
                return self.towards(env, tcp + np.array([0, 0, self.lift_to - bottom]), rot_des, CLOSED, 0.01)

        above_top = b.pole_top + SLOW_ZONE * DEPTH_STD + HOVER
        aligned = float(np.linalg.norm(lateral)) < ALIGN_TOL and float(np.linalg.norm(axis[:2])) < np.sin(
            TILT_TOL
        )
        if not aligned:
            # Centre over the pole above its (believed) top; never move sideways low down.
            up = max(0.0, min(above_top, bottom + FAST_STEP) - bottom) if bottom < b.pole_top + 0.004 else 0.0
            if bottom > above_top:
                up = max(-FAST_STEP, above_top - bottom)
            return self.towards(env, tcp + np.array([lateral[0], lateral[1], up]), rot_des, CLOSED, 0.01)
        if not self.use_force and bottom <= b.base_top + 1e-3:
            return self._release(env, tcp, rot_des)  # where the base is believed to be
        margin = SLOW_ZONE * DEPTH_STD
        if self.felt_top is not None:
            top_zone = (self.felt_top - 0.006, self.felt_top + 0.006)
        else:
            top_zone = (b.pole_top - margin, b.pole_top + margin + 0.005)
        slow = top_zone[0] < bottom < top_zone[1] or bottom < b.base_top + margin + 0.005
        step = SLOW_STEP if slow else FAST_STEP
        if not self.use_force:
            step = min(step, max(bottom - b.base_top, 1e-4))
        return self.towards(env, tcp + np.array([lateral[0], lateral[1], -step]), rot_des, CLOSED, step)

    def _on_base(self, bottom: float) -> bool:
        """Whether a push felt with the ring's bottom at ``bottom`` comes from below the pole top."""
        if self.felt_top is not None:
            return bottom < self.felt_top - 0.01
        # Never felt the top: the ring went straight in if it is already well below where the top should be.
        return bottom < self.belief.pole_top - SLOW_ZONE * DEPTH_STD

    def _release(self, env: LIFTEnv, tcp: np.ndarray, rot_des: np.ndarray) -> np.ndarray:
        self.released = True
        return self.towards(env, tcp, rot_des, GRASP_OPENING)

    def _after_release(self, env: LIFTEnv, task: HanoiRing) -> np.ndarray:
        """Let go: rise with open jaws. If the ring is not around the pole after all, pick it up again."""
        robot = env.robot
        tcp = robot.tcp_pos
        pos, _ = task.ring_pose()
        around_pole = float(np.linalg.norm(pos[:2] - task.pole_xy)) < RING_R_IN + 1e-3
        if self.released and (around_pole or robot.opening < GRASP_OPENING - 0.005):
            self.release_steps += 1
            if self.release_steps < 40 and (around_pole or self.release_steps < 3):
                up = np.array([tcp[0], tcp[1], pos[2] + CLEAR])
                return robot.action_towards(up, robot.tcp_rot, GRASP_OPENING, 0.01)
        self.released = False
        self.release_steps = 0
        self.lift_to = None
        return self._regrasp(env)

    def _regrasp(self, env: LIFTEnv) -> np.ndarray:
        """The ring is not held (dropped, or left on the pole top): open, come down around it, close."""
        task: HanoiRing = env.lift_task
        robot = env.robot
        tcp, rot = robot.tcp_pos, robot.tcp_rot
        ring_pos, ring_rot = task.ring_pose()
        axis = ring_rot[:, 2] if ring_rot[2, 2] < 0 else -ring_rot[:, 2]
        rot_des = rotation_aligning(rot[:, 2], axis) @ rot
        grasp = ring_pos - axis * (self.belief.offset_error[2] - 0.002)  # centred, face 2 mm past the tips
        lateral = np.linalg.norm((grasp - tcp)[:2])
        if robot.opening < GRASP_OPENING - 0.005 and lateral > 0.003:  # open while clearing away
            return robot.action_towards(tcp + np.array([0, 0, 0.01]), rot_des, GRASP_OPENING)
        if lateral > 0.003:
            above = np.array([grasp[0], grasp[1], max(grasp[2] + 0.03, tcp[2])])
            return robot.action_towards(above, rot_des, GRASP_OPENING)
        if np.linalg.norm(grasp - tcp) > 0.0015:
            return robot.action_towards(grasp, rot_des, GRASP_OPENING, 0.01)
        return robot.action_towards(grasp, rot_des, CLOSED)
