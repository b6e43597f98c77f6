"""``hanoi_ring``: put a held ring onto a 10 mm pole with about 1 mm radial clearance (binary score).

Geometry (paper appendix "Per-task protocols"): the pole is a cylinder of 10 mm diameter above a base disc. The
ring (40 mm outer diameter, 8 mm thick, 30 g) collides through 12 convex box segments whose inner faces form a
dodecagon of 6 mm apothem, i.e. 1 mm radial clearance. Like a peg in a hole, it slides down only when its axis is
within about atan(2 mm / 8 mm) = 14 deg of the pole's; more tilt wedges it, and a lateral error over 1 mm lands it on
the pole's top.

The world changes every episode (:class:`HanoiWorld`): where the pole stands, how tall it is, how high its base
sits (on a pedestal), and how the ring sits in the hand (offset along the fingers, tilted about the pinch axis).
The camera sees the pole to a few millimetres, not to the 1 mm that the clearance asks, and near alignment the
ring hides the pole's top. The contact decides: landing on the pole top (the wrench's torque says on which
side), sliding down, and reaching the base. Success needs the ring released, at rest, seated on the base.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_lift.sim.mjcf import section, sub
from lerobot_lift.sim.robot import Workspace
from lerobot_lift.sim.rotations import tilt_angle
from lerobot_lift.sim.tasks.base import LIFTTask, Sim, TaskStatus

BASE_RADIUS, BASE_HALF_H = 0.05, 0.006
POLE_RADIUS = 0.005
RING_R_IN, RING_R_OUT, RING_HALF_H = 0.006, 0.020, 0.004
RING_MASS = 0.03
N_SEGMENTS = 12
PARK = (2.0, 0.0, 0.5)  # compile-time pose of the ring, away from everything
PEDESTAL_HALF = (
    0.06  # the base disc stands on a pedestal block of this half size (reaching down to the table)
)

# Nominal world (the centre of each range): what a policy that ignores the scene would assume.
NOMINAL_POLE_XY = (0.40, 0.0)
NOMINAL_POLE_HEIGHT = 0.06
NOMINAL_PEDESTAL = 0.015
NOMINAL_RING_BELOW_TIPS = 0.002

# Randomised world (uniform).
POLE_XY = 0.03  # +- m around the nominal position, per axis
POLE_HEIGHT = (0.04, 0.08)  # above the base disc
PEDESTAL = (0.0, 0.03)  # height of the base disc's bottom above the table
RING_OFFSET = 0.005  # +- m, ring centre off the TCP along the fingers (TCP x)
RING_BELOW_TIPS = (0.0, 0.004)  # the ring's bottom face sticks out this far past the fingertips
RING_TILT = np.deg2rad(4.0)  # +- rad about the pinch axis (TCP y)

# Randomised start (uniform): ring bottom above the pole top, lateral offset radius, wrist tilt and yaw.
START_HEIGHT = (0.02, 0.04)  # m
START_OFFSET = 0.02  # m, radius of the disc the pole axis is sampled in, relative to the ring axis
START_TILT = 0.08  # rad, |roll|, |pitch|
START_YAW = 0.3  # rad

SEATED_TOL = 0.003  # m, ring bottom above the base top
SEATED_TILT = np.deg2rad(10.0)
AT_REST = 0.02  # m/s: a seated ring must have stopped moving


@dataclass(frozen=True)
class HanoiWorld:
    """This episode's pole and grasp (the privileged truth the grader and the experts' estimates start from)."""

    pole_xy: tuple[float, float]
    pole_height: float
    pedestal: float
    ring_offset: float  # along TCP x
    ring_below_tips: float
    ring_tilt: float  # about TCP y

    @property
    def base_top(self) -> float:
        return self.pedestal + 2 * BASE_HALF_H

    @property
    def pole_top(self) -> float:
        return self.base_top + self.pole_height

    @classmethod
    def sample(cls, rng: np.random.Generator) -> HanoiWorld:
        xy = np.array(NOMINAL_POLE_XY) + rng.uniform(-POLE_XY, POLE_XY, 2)
        return cls(
            pole_xy=(float(xy[0]), float(xy[1])),
            pole_height=float(rng.uniform(*POLE_HEIGHT)),
            pedestal=float(rng.uniform(*PEDESTAL)),
            ring_offset=float(rng.uniform(-RING_OFFSET, RING_OFFSET)),
            ring_below_tips=float(rng.uniform(*RING_BELOW_TIPS)),
            ring_tilt=float(rng.uniform(-RING_TILT, RING_TILT)),
        )

    @classmethod
    def nominal(cls) -> HanoiWorld:
        return cls(NOMINAL_POLE_XY, NOMINAL_POLE_HEIGHT, NOMINAL_PEDESTAL, 0.0, NOMINAL_RING_BELOW_TIPS, 0.0)

    def ring_in_tcp(self) -> tuple[np.ndarray, np.ndarray]:
        """Ring centre and rotation in the TCP frame (its axis along the approach axis, tilted about y)."""
        c, s = np.cos(self.ring_tilt), np.sin(self.ring_tilt)
        rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        return np.array([self.ring_offset, 0.0, self.ring_below_tips - RING_HALF_H]), rot


def annulus_mesh(r_in: float, r_out: float, half_h: float, n: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and outward-facing triangles of a flat ring (visual only)."""
    ang = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    c, s = np.cos(ang), np.sin(ang)
    rings = [(r_out, half_h), (r_out, -half_h), (r_in, half_h), (r_in, -half_h)]
    verts = np.concatenate([np.stack([r * c, r * s, np.full(n, z)], axis=1) for r, z in rings])
    ot, ob, it, ib = (np.arange(n) + k * n for k in range(4))
    nxt = lambda a: np.roll(a, -1)  # noqa: E731
    faces = [
        np.stack([ot, ob, nxt(ob)], 1),
        np.stack([ot, nxt(ob), nxt(ot)], 1),  # outer wall
        np.stack([it, nxt(ib), ib], 1),
        np.stack([it, nxt(it), nxt(ib)], 1),  # inner wall
        np.stack([ot, nxt(ot), nxt(it)], 1),
        np.stack([ot, nxt(it), it], 1),  # top
        np.stack([ob, nxt(ib), nxt(ob)], 1),
        np.stack([ob, ib, nxt(ib)], 1),  # bottom
    ]
    return verts, np.concatenate(faces)


class HanoiRing(LIFTTask):
    name = "hanoi_ring"
    description = "place the ring onto the pole"
    workspace = Workspace(low=(0.2, -0.2, 0.0), high=(0.6, 0.2, 0.35))
    front_target = (0.40, 0.0, 0.06)
    world_type = HanoiWorld
    settle_steps = 60
    # A firm grip: the ring must not slip up the fingers or pivot about the pinch when it lands on the pole top.
    grip_force = 40.0

    def build(self, root: ET.Element) -> None:
        asset = section(root, "asset")
        verts, faces = annulus_mesh(RING_R_IN, RING_R_OUT, RING_HALF_H)
        sub(asset, "mesh", name="ring_visual", vertex=verts.ravel(), face=faces.ravel())
        sub(asset, "material", name="ring", rgba=(0.85, 0.15, 0.12, 1), specular=0.4, shininess=0.5)
        sub(asset, "material", name="wood", rgba=(0.72, 0.55, 0.33, 1), specular=0.1)
        world = section(root, "worldbody")

        # The base body's origin is the base disc's bottom; it moves (and the pole with it) every episode.
        base = sub(world, "body", name="hanoi_base", pos=(*NOMINAL_POLE_XY, NOMINAL_PEDESTAL))
        sub(
            base,
            "geom",
            name="pedestal",
            type="box",
            size=(0.04, 0.04, PEDESTAL_HALF),
            pos=(0, 0, -PEDESTAL_HALF),
            material="wood",
            priority=1,
            solref=(0.004, 1),
        )
        sub(
            base,
            "geom",
            name="base_disc",
            type="cylinder",
            size=(BASE_RADIUS, BASE_HALF_H),
            pos=(0, 0, BASE_HALF_H),
            material="wood",
            priority=1,
            solref=(0.004, 1),
            friction=(0.6, 0.005, 0.0001),
        )
        # contype/conaffinity bit 2: the pole only touches the ring's inner segments and the fingers. It is as long
        # as the tallest pole; its height above the base is set per episode by sinking it into the pedestal. It
        # is a body of its own because a geom moved within its body would escape MuJoCo's precomputed
        # per-body bounding volumes (and so its collisions).
        pole = sub(base, "body", name="pole_body", pos=(0, 0, 2 * BASE_HALF_H + NOMINAL_POLE_HEIGHT))
        sub(
            pole,
            "geom",
            name="pole",
            type="cylinder",
            size=(POLE_RADIUS, POLE_HEIGHT[1] / 2),
            pos=(0, 0, -POLE_HEIGHT[1] / 2),
            material="wood",
            contype=2,
            conaffinity=2,
            priority=1,
            solref=(0.004, 1),
            friction=(0.4, 0.005, 0.0001),
        )

        ring = sub(world, "body", name="ring", pos=PARK)
        sub(ring, "freejoint", name="ring_free")
        i_z = 0.5 * RING_MASS * (RING_R_IN**2 + RING_R_OUT**2)
        i_xy = RING_MASS / 12 * (3 * (RING_R_IN**2 + RING_R_OUT**2) + (2 * RING_HALF_H) ** 2)
        sub(ring, "inertial", pos=(0, 0, 0), mass=RING_MASS, diaginertia=(i_xy, i_xy, i_z))
        sub(
            ring,
            "geom",
            name="ring_visual",
            type="mesh",
            mesh="ring_visual",
            material="ring",
            contype=0,
            conaffinity=0,
            group=1,
            mass=0,
        )
        # Light part: high priority and a stiff solref keep its contacts as stiff as the heavy robot's.
        seg = dict(
            type="box",
            group=3,
            priority=2,
            solref=(0.004, 1),
            friction=(0.5, 0.005, 0.0001),
            rgba=(1, 0, 0, 1),
        )
        r_mid_in, r_mid_out = RING_R_IN + 0.002, (RING_R_OUT + 0.010) / 2
        for k in range(N_SEGMENTS):
            a = 2 * np.pi * k / N_SEGMENTS
            quat = (np.cos(a / 2), 0, 0, np.sin(a / 2))
            sub(
                ring,
                "geom",
                name=f"ring_in{k}",
                size=(0.002, r_mid_in * np.tan(np.pi / N_SEGMENTS) + 4e-4, RING_HALF_H),
                pos=(r_mid_in * np.cos(a), r_mid_in * np.sin(a), 0),
                quat=quat,
                contype=3,
                conaffinity=3,
                **seg,
            )
            sub(
                ring,
                "geom",
                name=f"ring_out{k}",
                size=((RING_R_OUT - 0.010) / 2, RING_R_OUT * np.tan(np.pi / N_SEGMENTS), RING_HALF_H),
                pos=(r_mid_out * np.cos(a), r_mid_out * np.sin(a), 0),
                quat=quat,
                contype=1,
                conaffinity=1,
                **seg,
            )

    def bind(self, sim: Sim) -> None:
        super().bind(sim)
        m = sim.model
        self.ring_body = m.body("ring").id
        self.base_body = m.body("hanoi_base").id
        jnt = m.joint("ring_free")
        self.ring_qpos = slice(jnt.qposadr[0], jnt.qposadr[0] + 7)
        self.ring_qvel = slice(jnt.dofadr[0], jnt.dofadr[0] + 6)
        self.ring_geoms = self.body_geoms("ring")
        self.pad_geoms = set(sim.robot.pad_geoms)
        self.pole_id = m.geom("pole").id
        self.pole_body = m.body("pole_body").id
        self.pole_geom = {self.pole_id}
        self.world = HanoiWorld.nominal()

    @property
    def pole_xy(self) -> np.ndarray:
        return np.array(self.world.pole_xy)

    @property
    def pole_top(self) -> float:
        return self.world.pole_top

    @property
    def base_top(self) -> float:
        return self.world.base_top

    # ----- reset --------------------------------------------------------------------------------------
    def start_pose(
        self, rng: np.random.Generator, world: HanoiWorld | None = None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        sampled = HanoiWorld.sample(
            rng
        )  # drawn even when ``world`` is given, so the start's draws stay the same
        w = self.world = world if world is not None else sampled
        self._place_pole(w)
        r = START_OFFSET * np.sqrt(rng.uniform())
        phi = rng.uniform(0, 2 * np.pi)
        height = rng.uniform(*START_HEIGHT)
        rpy = np.array(
            [
                rng.uniform(-START_TILT, START_TILT),
                rng.uniform(-START_TILT, START_TILT),
                rng.uniform(-START_YAW, START_YAW),
            ]
        )
        # The TCP sits ring_below_tips above the ring's bottom face.
        tcp = np.array(
            [
                w.pole_xy[0] + r * np.cos(phi),
                w.pole_xy[1] + r * np.sin(phi),
                w.pole_top + height + w.ring_below_tips,
            ]
        )
        return tcp, rpy, 2 * RING_R_OUT + 0.004

    def _place_pole(self, w: HanoiWorld) -> None:
        m = self.sim.model
        m.body_pos[self.base_body] = (*w.pole_xy, w.pedestal)
        m.body_pos[self.pole_body, 2] = 2 * BASE_HALF_H + w.pole_height  # the pole's top

    def place_objects(self) -> None:
        """Put the ring between the fingers as this episode grasps it, and close the gripper on it."""
        robot = self.sim.robot
        mujoco.mj_kinematics(self.sim.model, self.sim.data)
        rot = robot.tcp_rot
        offset, ring_rot = self.world.ring_in_tcp()
        center = robot.tcp_pos + rot @ offset
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, (rot @ ring_rot).ravel())
        self.sim.data.qpos[self.ring_qpos] = np.concatenate([center, quat])
        self.sim.data.qvel[self.ring_qvel] = 0.0
        # Fingers just touching the outer faces; the closed command then builds the grip force.
        self.sim.data.qpos[robot.finger_qpos] = RING_R_OUT - 2e-4
        robot.command_opening(0.0)

    # ----- privileged state for experts / scoring -----------------------------------------------------
    def ring_pose(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.sim.data
        return d.xpos[self.ring_body].copy(), d.xmat[self.ring_body].reshape(3, 3).copy()

    def ring_bottom(self) -> float:
        """Height of the ring's lowest point."""
        pos, rot = self.ring_pose()
        tilt = tilt_angle(rot)
        return float(pos[2] - RING_HALF_H * np.cos(tilt) - RING_R_OUT * np.sin(tilt))

    def ring_in_hand(self) -> bool:
        return self.pinched(self.ring_geoms, 2 * RING_R_OUT)

    def held_geoms(self) -> set[int]:
        return self.ring_geoms if self.ring_in_hand() else set()

    def ring_touched(self) -> bool:
        """Either finger pad touches the ring (a ring just let go of is not resting yet)."""
        return self.contact_force(self.pad_geoms, self.ring_geoms) > 0.0

    def evaluate(self) -> TaskStatus:
        pos, rot = self.ring_pose()
        radial = float(np.linalg.norm(pos[:2] - self.pole_xy))
        bottom = pos[2] - RING_HALF_H
        speed = float(np.linalg.norm(self.sim.data.qvel[self.ring_qvel][:3]))
        seated = (
            radial < RING_R_IN + 1e-3
            and bottom < self.base_top + SEATED_TOL
            and tilt_angle(rot) < SEATED_TILT
        )
        if seated and speed < AT_REST and not self.ring_touched():
            return TaskStatus(1.0, success=True)
        low = pos[2] < self.base_top + RING_R_OUT
        if low and radial > RING_R_OUT + POLE_RADIUS and not self.ring_in_hand():
            return TaskStatus(0.0, failure="ring_dropped")  # lying on the table or the base, off the pole
        if pos[2] < self.base_top - 0.005 and not self.ring_in_hand():
            return TaskStatus(0.0, failure="ring_dropped")  # fell off the base onto the table
        return TaskStatus(0.0)
