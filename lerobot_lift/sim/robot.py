"""The simulated arm: a 6-DoF end effector on force-limited position servos, a parallel-jaw gripper, a wrist F/T site.

Kinematics. Three world-axis slides carry the tool centre point (TCP) and three hinges (yaw about world z,
then pitch, then roll) rotate the hand about the TCP itself, so ``qpos[:3]`` is the TCP position in the world
and a rotation never drags the fingertips. At zero wrist angles the gripper points straight down.

End-effector (TCP) frame: origin between the fingertip ends; +z is the approach axis (out of the fingers, down
at home), +y is the finger-opening axis, +x = y cross z (world +x, away from the robot, at home).

Control. The paper's arm tracks position targets through its internal impedance controller. Here every joint
is a ``position`` actuator with critical damping and a force limit, i.e. a stiff spring towards the commanded
pose: pushing against an obstacle builds force in proportion to how far the target has run past it.
"""

from __future__ import annotations

import math
import numbers
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import mujoco
import numpy as np

from lerobot_lift.sim.mjcf import section, sub
from lerobot_lift.sim.rotations import ee_to_euler, euler_to_ee, expmap, logmap

ARM_JOINTS = ("ee_x", "ee_y", "ee_z", "ee_yaw", "ee_pitch", "ee_roll")
FINGER_LEN = 0.075  # m, palm to fingertip
MAX_OPENING = 0.08  # m, Robotiq 2F-85-like stroke
FINGER_HALF = (0.011, 0.005, FINGER_LEN / 2)  # half sizes (x, y, z) of a finger box

TRANS_KP = 2000.0  # N/m, TCP translational stiffness
ROT_KP = 30.0  # N m/rad
GRIP_KP = 1500.0  # N/m on the opening width
TRANS_FORCE_LIMIT = 100.0  # N per axis
ROT_TORQUE_LIMIT = 8.0  # N m per axis
GRIP_FORCE_LIMIT = 20.0  # N per finger, the default; a task may grip harder or softer (Robot.grip_force)


@dataclass(frozen=True)
class ActionScaling:
    """Maximum motion per 10 Hz control step for a unit action."""

    translation: float = 0.02  # m (0.2 m/s)
    rotation: float = 0.1  # rad (~5.7 deg)

    def __post_init__(self) -> None:
        # NaN or Inf here would put NaN into the commanded pose, and the physics would blow up a step later.
        for name in ("translation", "rotation"):
            value = getattr(self, name)
            if not (isinstance(value, numbers.Real) and math.isfinite(value) and value > 0):
                raise ValueError(f"ActionScaling.{name} must be a positive finite number, got {value!r}.")


@dataclass(frozen=True)
class Workspace:
    """Box the commanded TCP is clamped to, and the wrist angle limits (roll, pitch, yaw)."""

    low: tuple[float, float, float] = (-0.3, -0.35, 0.0)
    high: tuple[float, float, float] = (0.6, 0.35, 0.6)
    rpy_limit: tuple[float, float, float] = (1.0, 1.0, 1.6)


@dataclass(frozen=True)
class ServoLimits:
    """How far the commanded pose may lead the measured one (bounds the spring force in contact)."""

    max_lead: float = 0.05  # m  -> at most TRANS_KP * 0.05 = 100 N
    max_rot_lead: float = 0.3  # rad per wrist joint


@dataclass(frozen=True)
class Embodiment:
    """What records the data: the robot (wrist phone camera, F/T sensor) or the handheld device (its own camera).

    The handheld device (the paper's stage-one data collector, a UMI-like gripper a person carries) has a
    wide-angle camera on the front of the gripper body, looking down along the fingers, no arm above it and no
    force sensor; the robot's phone sits behind and above the palm, looking forward and down past it with a
    narrower lens.
    """

    name: str
    cam_pos: tuple[float, float, float]  # camera position in the TCP frame
    cam_target: tuple[float, float, float]  # point (TCP frame) the camera looks at
    fovy: float  # vertical field of view, degrees
    has_wrench: bool
    forearm: bool  # the robot's wrist and forearm (visual) above the hand


# Keyed by layout.EMBODIMENTS.
EMBODIMENTS: dict[str, Embodiment] = {
    "robot": Embodiment("robot", (-0.08, 0.0, -0.12), (0.08, 0.0, 0.12), 75.0, True, True),
    "handheld": Embodiment("handheld", (0.045, 0.0, -0.10), (0.07, 0.0, 0.10), 95.0, False, False),
}


def add_robot(root: ET.Element, workspace: Workspace, embodiment: Embodiment, n_substeps: int) -> None:
    """Write the robot bodies, actuators, tendon, equality and wrist F/T sensors into ``root``.

    ``n_substeps`` physics steps make one control period: the F/T sensors keep that many samples.
    """
    _add_defaults(root)
    hand = _add_arm_chain(section(root, "worldbody"), workspace)
    _add_hand(hand, embodiment)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        _add_finger(hand, side, sign)
    _add_gripper_coupling(root)
    _add_actuators(section(root, "actuator"), workspace)
    sensor = section(root, "sensor")
    sub(sensor, "force", name="ft_force", site="ft", nsample=n_substeps)
    sub(sensor, "torque", name="ft_torque", site="ft", nsample=n_substeps)


def _add_defaults(root: ET.Element) -> None:
    robot_cls = sub(section(root, "default"), "default", class_="robot")
    sub(robot_cls, "joint", armature=0.01, damping=1.0)
    sub(
        robot_cls,
        "geom",
        contype=1,
        conaffinity=1,
        condim=3,
        friction=(0.8, 0.005, 0.0001),
        solref=(0.004, 1),
    )
    visual = sub(robot_cls, "default", class_="robot_visual")
    sub(visual, "geom", contype=0, conaffinity=0, group=1, mass=0)


def _add_arm_chain(world: ET.Element, workspace: Workspace) -> ET.Element:
    """Three slides and three hinges of light, gravity-compensated links; returns the hand (TCP) body."""
    lo, hi, lim = workspace.low, workspace.high, workspace.rpy_limit
    parent = world
    axes = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1)}
    for i, name in enumerate(("x", "y", "z")):
        body = sub(parent, "body", name=f"ee_{name}_link", childclass="robot", gravcomp=1)
        sub(body, "inertial", pos=(0, 0, 0), mass=0.1, diaginertia=(1e-4, 1e-4, 1e-4))
        sub(
            body,
            "joint",
            name=f"ee_{name}",
            type="slide",
            axis=axes[name],
            range=(lo[i] - 0.05, hi[i] + 0.05),
            armature=0.05,
            damping=2.0,
        )
        parent = body
    for name, axis, limit in (("yaw", "z", lim[2]), ("pitch", "y", lim[1]), ("roll", "x", lim[0])):
        body = sub(parent, "body", name=f"ee_{name}_link", childclass="robot", gravcomp=1)
        sub(body, "inertial", pos=(0, 0, -0.08), mass=0.05, diaginertia=(1e-4, 1e-4, 1e-4))
        sub(
            body,
            "joint",
            name=f"ee_{name}",
            type="hinge",
            axis=axes[axis],
            range=(-limit - 0.1, limit + 0.1),
            armature=0.005,
            damping=0.05,
        )
        parent = body
    # The hand frame IS the TCP frame (rotated 180 deg about x so that +z points down at home).
    return sub(parent, "body", name="hand", quat=(0, 1, 0, 0), childclass="robot", gravcomp=1)


def _add_hand(hand: ET.Element, embodiment: Embodiment) -> None:
    """Palm, sites, the visual wrist and forearm, and the embodiment's camera with its housing."""
    palm_z = -(FINGER_LEN + 0.02)
    sub(hand, "inertial", pos=(0, 0, palm_z), mass=0.5, diaginertia=(8e-4, 6e-4, 6e-4))
    sub(hand, "site", name="tcp", pos=(0, 0, 0), size=(0.004,), rgba=(1, 0, 0, 0), group=4)
    sub(hand, "site", name="ft", pos=(0, 0, 0), size=(0.004,), rgba=(0, 0, 1, 0), group=4)
    sub(
        hand,
        "geom",
        name="palm",
        type="box",
        size=(0.024, 0.055, 0.02),
        pos=(0, 0, palm_z),
        material="robot_dark",
    )
    if embodiment.forearm:
        for size, z in (((0.035, 0.012), palm_z - 0.032), ((0.032, 0.09), palm_z - 0.134)):  # wrist, forearm
            sub(
                hand,
                "geom",
                class_="robot_visual",
                type="cylinder",
                size=size,
                pos=(0, 0, z),
                material="robot_light",
            )
    cam_pos = np.array(embodiment.cam_pos)
    forward = np.array(embodiment.cam_target) - cam_pos
    forward /= np.linalg.norm(forward)
    # The camera housing sits behind the lens, out of its view.
    sub(
        hand,
        "geom",
        class_="robot_visual",
        type="box",
        size=(0.016, 0.035, 0.004),
        pos=cam_pos - 0.006 * forward,
        material="robot_dark",
    )
    x_axis = np.array([0.0, 1.0, 0.0])
    x_axis -= np.dot(x_axis, forward) * forward
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(-forward, x_axis)
    sub(
        hand,
        "camera",
        name="wrist",
        pos=cam_pos,
        xyaxes=np.concatenate([x_axis, y_axis]),
        fovy=embodiment.fovy,
    )


def _add_finger(hand: ET.Element, side: str, sign: float) -> None:
    finger = sub(hand, "body", name=f"finger_{side}", pos=(0, 0, 0), gravcomp=1)
    sub(
        finger,
        "inertial",
        pos=(0, sign * FINGER_HALF[1], -FINGER_HALF[2]),
        mass=0.04,
        diaginertia=(2e-5, 2e-5, 5e-6),
    )
    sub(
        finger,
        "joint",
        name=f"finger_{side}",
        type="slide",
        axis=(0, sign, 0),
        range=(0, MAX_OPENING / 2),
        armature=0.01,
        damping=0.5,
    )
    # Finger pads: torsional friction (condim 4) keeps a pinched book from swinging about the pinch axis;
    # priority 3 (above the light objects' 2) makes the pads' friction govern the grip.
    sub(
        finger,
        "geom",
        name=f"pad_{side}",
        type="box",
        size=FINGER_HALF,
        pos=(0, sign * FINGER_HALF[1], -FINGER_HALF[2]),
        material="pad",
        condim=4,
        friction=(1.2, 0.03, 0.0001),
        priority=3,
        contype=3,
        conaffinity=3,
    )


def _add_gripper_coupling(root: ET.Element) -> None:
    sub(section(root, "contact"), "exclude", body1="finger_left", body2="finger_right")
    grip = sub(section(root, "tendon"), "fixed", name="grip_width")
    sub(grip, "joint", joint="finger_left", coef=1.0)
    sub(grip, "joint", joint="finger_right", coef=1.0)
    # Coupled fingers (like a 2F-85 linkage): needed to hold a book steadily.
    sub(
        section(root, "equality"),
        "joint",
        name="finger_coupling",
        joint1="finger_right",
        joint2="finger_left",
        polycoef=(0, 1, 0, 0, 0),
        solref=(0.004, 1),
    )


def _add_actuators(actuator: ET.Element, workspace: Workspace) -> None:
    """Arm joints: integrated-velocity servos, so the commanded pose ramps linearly over a control period
    (an interpolating controller) instead of jumping once per period; the gripper: a position servo."""
    lo, hi, lim = workspace.low, workspace.high, workspace.rpy_limit
    servos = [
        (f"act_{n}", f"ee_{n}", (lo[i], hi[i]), TRANS_KP, TRANS_FORCE_LIMIT) for i, n in enumerate("xyz")
    ]
    servos += [
        (f"act_{n}", f"ee_{n}", (-limit, limit), ROT_KP, ROT_TORQUE_LIMIT)
        for n, limit in (("yaw", lim[2]), ("pitch", lim[1]), ("roll", lim[0]))
    ]
    for name, joint, actrange, kp, limit in servos:
        sub(
            actuator,
            "intvelocity",
            name=name,
            joint=joint,
            kp=kp,
            dampratio=1.0,
            actrange=actrange,
            forcerange=(-limit, limit),
        )
        # Velocity feed-forward: with it the servo damps the velocity *error*, as an impedance controller
        # does, instead of lagging kv / kp = 46 ms behind the ramp. Its gain is set from the servo's
        # damping once compiled (Robot.__init__).
        sub(actuator, "general", name=f"{name}_ff", joint=joint, gainprm=(0.0,), forcerange=(-limit, limit))
    sub(
        actuator,
        "position",
        name="act_grip",
        tendon="grip_width",
        kp=GRIP_KP,
        dampratio=1.0,
        ctrlrange=(0, MAX_OPENING),
        forcerange=(-GRIP_FORCE_LIMIT, GRIP_FORCE_LIMIT),
    )


@dataclass
class RobotState:
    """Commanded (target) pose: the controller integrates relative actions on it."""

    pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rpy: np.ndarray = field(default_factory=lambda: np.zeros(3))
    opening: float = MAX_OPENING


class Robot:
    """Binds the robot's names in a compiled model and turns relative actions into servo targets.

    Each action sets a new commanded pose; the arm's servo targets ramp to it linearly over the control
    ``period`` (seconds), and stop there if the physics runs on without a new action.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        workspace: Workspace,
        period: float,
        scaling: ActionScaling | None = None,
        limits: ServoLimits | None = None,
        grip_force: float = GRIP_FORCE_LIMIT,
    ) -> None:
        self.model, self.data = model, data
        self.workspace = workspace
        self.period = float(period)
        self.scaling = scaling or ActionScaling()
        self.limits = limits or ServoLimits()
        jnt = [model.joint(n) for n in ARM_JOINTS]
        self.qpos_adr = np.array([j.qposadr[0] for j in jnt])
        self.dof_adr = np.array([j.dofadr[0] for j in jnt])
        self.finger_qpos = np.array([model.joint(f"finger_{s}").qposadr[0] for s in ("left", "right")])
        self.finger_dof = np.array([model.joint(f"finger_{s}").dofadr[0] for s in ("left", "right")])
        # Index actuators by name: their order in the model is an implementation detail. Arm order is
        # x y z yaw pitch roll, the joint order of ARM_JOINTS.
        names = ("x", "y", "z", "yaw", "pitch", "roll")
        self.arm_act = np.array([model.actuator(f"act_{n}").id for n in names])
        self.arm_ff = np.array([model.actuator(f"act_{n}_ff").id for n in names])
        self.arm_act_adr = model.actuator_actadr[self.arm_act].copy()
        model.actuator_gainprm[self.arm_ff, 0] = -model.actuator_biasprm[self.arm_act, 2]
        self.grip_act = model.actuator("act_grip").id
        model.actuator_forcerange[self.grip_act] = (-grip_force, grip_force)
        self.tcp_site = model.site("tcp").id
        self.hand_body = model.body("hand").id
        self.pad_geoms = (model.geom("pad_left").id, model.geom("pad_right").id)
        self.finger_bodies = (model.body("finger_left").id, model.body("finger_right").id)
        self.ws_low = np.asarray(workspace.low, float)
        self.ws_high = np.asarray(workspace.high, float)
        self.rpy_limit = np.asarray(workspace.rpy_limit, float)
        self.target = RobotState()

    # ----- measured state -----------------------------------------------------------------------------
    @property
    def tcp_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.tcp_site].copy()

    @property
    def tcp_rot(self) -> np.ndarray:
        return self.data.site_xmat[self.tcp_site].reshape(3, 3).copy()

    @property
    def rpy(self) -> np.ndarray:
        return self.data.qpos[self.qpos_adr[[5, 4, 3]]].copy()

    @property
    def opening(self) -> float:
        """Measured distance between the finger pads (m)."""
        return float(self.data.qpos[self.finger_qpos].sum())

    def agent_pos(self) -> np.ndarray:
        """``[x, y, z, roll, pitch, yaw, opening / MAX_OPENING]``: measured TCP pose and gripper (0 closed, 1 open)."""
        q = self.data.qpos
        out = np.empty(7, dtype=np.float32)
        out[:3] = q[self.qpos_adr[:3]]
        out[3:6] = q[self.qpos_adr[[5, 4, 3]]]
        out[6] = min(1.0, max(0.0, q[self.finger_qpos].sum() / MAX_OPENING))  # soft limits may overshoot
        return out

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of :meth:`agent_pos`: the joint ranges (the TCP cannot leave them) and the gripper's [0, 1]."""
        rng = self.model.jnt_range
        ids = [self.model.joint(n).id for n in ("ee_x", "ee_y", "ee_z", "ee_roll", "ee_pitch", "ee_yaw")]
        low = np.concatenate([rng[ids, 0] - 0.01, [0.0]]).astype(np.float32)
        high = np.concatenate([rng[ids, 1] + 0.01, [1.0]]).astype(np.float32)
        return low, high

    # ----- commands -----------------------------------------------------------------------------------
    def set_pose(self, pos: np.ndarray, rpy: np.ndarray, opening: float) -> None:
        """Teleport to a pose at rest and make it the servo target (used at reset)."""
        q = self.data.qpos
        q[self.qpos_adr[:3]] = pos
        q[self.qpos_adr[[5, 4, 3]]] = rpy
        q[self.finger_qpos] = opening / 2.0
        self.data.qvel[self.dof_adr] = 0.0
        self.data.qvel[self.finger_dof] = 0.0
        self.target = RobotState(np.array(pos, float), np.array(rpy, float), float(opening))
        self.hold_target()

    def command_opening(self, opening: float) -> None:
        self.target.opening = float(np.clip(opening, 0.0, MAX_OPENING))
        self.data.ctrl[self.grip_act] = self.target.opening

    def apply_action(self, action: np.ndarray) -> None:
        """Integrate one relative action (already validated and clipped to [-1, 1]) onto the commanded pose,
        and start the servo targets' ramp towards it."""
        t = self.target
        rot = euler_to_ee(t.rpy)
        pos = t.pos + rot @ (action[:3] * self.scaling.translation)
        rot = rot @ expmap(action[3:6] * self.scaling.rotation)
        rpy = ee_to_euler(rot)
        # Bound the lead of the target over the measured pose: the spring force stays bounded in contact.
        measured = self.data.qpos[self.qpos_adr[:3]]
        lead = pos - measured
        norm = float(np.linalg.norm(lead))
        if norm > self.limits.max_lead:
            pos = measured + lead * (self.limits.max_lead / norm)
        rpy_meas = self.data.qpos[self.qpos_adr[[5, 4, 3]]]
        lead = self.limits.max_rot_lead
        # np.minimum/np.maximum: np.clip's dispatch costs more than the arithmetic on this hot path.
        rpy = np.minimum(np.maximum(rpy, rpy_meas - lead), rpy_meas + lead)
        t.pos = np.minimum(np.maximum(pos, self.ws_low), self.ws_high)
        t.rpy = np.minimum(np.maximum(rpy, -self.rpy_limit), self.rpy_limit)
        t.opening = float((1.0 - action[6]) / 2.0 * MAX_OPENING)
        velocity = (self._target_joints() - self.data.act[self.arm_act_adr]) / self.period
        self.data.ctrl[self.arm_act] = velocity
        self.data.ctrl[self.arm_ff] = velocity
        self.data.ctrl[self.grip_act] = t.opening

    def hold_target(self) -> None:
        """Put the servo targets on the commanded pose now and stop their ramp (end of a period, reset)."""
        self.data.act[self.arm_act_adr] = self._target_joints()
        self.data.ctrl[self.arm_act] = 0.0
        self.data.ctrl[self.arm_ff] = 0.0
        self.data.ctrl[self.grip_act] = self.target.opening

    def _target_joints(self) -> np.ndarray:
        t = self.target
        return np.array([t.pos[0], t.pos[1], t.pos[2], t.rpy[2], t.rpy[1], t.rpy[0]])

    def action_towards(
        self,
        pos: np.ndarray,
        rot: np.ndarray,
        opening: float,
        max_step: float | None = None,
        from_command: bool = False,
    ) -> np.ndarray:
        """The clipped relative action that drives the TCP towards ``pos``/``rot`` and the gripper to ``opening``.

        Translation is a P-step from the *measured* TCP (so a contact that holds the hand back is pushed
        through), or from the *commanded* one with ``from_command`` (a position controller that does not feel
        what holds the hand back); rotation a step on the commanded orientation; ``max_step`` (m) caps the
        translation of this step.
        """
        cur = euler_to_ee(self.target.rpy)
        start = self.target.pos if from_command else self.data.site_xpos[self.tcp_site]
        delta = np.asarray(pos, float) - start
        if max_step is not None:
            norm = float(np.linalg.norm(delta))
            if norm > max_step:
                delta *= max_step / norm
        dp = cur.T @ delta / self.scaling.translation
        dr = logmap(cur.T @ rot) / self.scaling.rotation
        grip = 1.0 - 2.0 * float(np.clip(opening, 0.0, MAX_OPENING)) / MAX_OPENING
        return np.concatenate([_clip_norm(dp), _clip_norm(dr), [grip]]).astype(np.float32)


def _clip_norm(v: np.ndarray) -> np.ndarray:
    """Scale ``v`` down to unit infinity-norm, keeping its direction."""
    m = float(np.max(np.abs(v)))
    return v / m if m > 1.0 else v
