"""The wrist force/torque sensor as the policy sees it.

MuJoCo's ``force``/``torque`` sensors report the interaction wrench between the hand subtree and the wrist,
which includes the hand's own weight (the subtree gravity). Like the paper's Flexiv sensor this module:

* reports the **external** wrench that the environment exerts on the tool, in the end-effector (TCP) frame,
  torques about the TCP: ``[fx, fy, fz, tx, ty, tz]`` in N and N m;
* removes the tool's weight with a payload model (mass and centre of mass of the hand subtree, rotated with the
  hand), so a held object's weight *is* measured;
* removes a per-episode sensor offset with a tare taken at reset with the hand empty and at rest;
* reads at the control rate as the mean of the last physics substeps (a 1 kHz stream averaged down to 10 Hz),
  plus optional white noise.

MuJoCo 4's force/torque sensors do not see contacts with flex (cloth) elements, so in models with a flex the
contact wrench of every hand-flex contact is added explicitly (the same sum reproduces the sensor on rigid
contacts to numerical precision; see ``tests/test_sim_sensor.py``).
"""

from __future__ import annotations

import mujoco
import numpy as np

from lerobot_lift.sim.rotations import cross


class WristFTSensor:
    """Gravity-compensated, tared external wrench at the TCP, read from the ``ft_force``/``ft_torque`` sensors."""

    def __init__(
        self, model: mujoco.MjModel, data: mujoco.MjData, site: str = "ft", body: str = "hand"
    ) -> None:
        self.model, self.data = model, data
        self.site = model.site(site).id
        self.body = model.body(body).id
        force, torque = model.sensor("ft_force"), model.sensor("ft_torque")
        self._force_adr = slice(force.adr[0], force.adr[0] + 3)
        self._torque_adr = slice(torque.adr[0], torque.adr[0] + 3)
        self._mass = float(model.body_subtreemass[self.body])
        subtree = {b for b in range(model.nbody) if self._in_subtree(model, b)}
        # Lookup over geom ids, one longer so that a flex side of a contact (geom id -1) reads False.
        self._hand_geom = np.zeros(model.ngeom + 1, dtype=bool)
        self._hand_geom[[g for g in range(model.ngeom) if model.geom_bodyid[g] in subtree]] = True
        self._has_flex = model.nflex > 0
        self._contact = np.zeros(6)
        self._gravity = np.array(model.opt.gravity, float)
        self.offset = np.zeros(6)  # the simulated sensor's zero error, drawn per episode
        self.bias = np.zeros(6)  # what the tare measured
        self._sum = np.zeros(6)
        self._count = 0

    def _in_subtree(self, model: mujoco.MjModel, body: int) -> bool:
        while body > 0:
            if body == self.body:
                return True
            body = int(model.body_parentid[body])
        return False

    # ----------------------------------------------------------------- raw stream
    def raw(self) -> np.ndarray:
        """Uncompensated reading: external wrench incl. the tool's weight, plus the sensor offset (site frame)."""
        sd = self.data.sensordata
        # MuJoCo's sensor reports the wrench the tool exerts across the cut; negate it to get the wrench the world
        # exerts on the tool (an external-wrench sensor, Flexiv's convention).
        out = np.empty(6)
        out[:3] = -sd[self._force_adr]
        out[3:] = -sd[self._torque_adr]
        if self._has_flex:
            out += self._flex_contact_wrench()
        return out + self.offset

    def _flex_contact_wrench(self) -> np.ndarray:
        return self.contact_wrench(flex_only=True)

    def contact_wrench(self, flex_only: bool = False) -> np.ndarray:
        """External wrench (site frame) summed over the hand subtree's contacts (only those with flexes if
        ``flex_only``), from the solver's contact forces."""
        data = self.data
        n = data.ncon
        if n == 0:
            return np.zeros(6)
        flex = data.contact.flex[:n]
        geom = data.contact.geom[:n]
        hand_is_2 = self._hand_geom[geom[:, 1]]
        hand_is_1 = self._hand_geom[geom[:, 0]]
        if flex_only:
            hand_is_2 &= flex[:, 0] >= 0
            hand_is_1 &= flex[:, 1] >= 0
        idx = np.flatnonzero(hand_is_1 | hand_is_2)
        if idx.size == 0:
            return np.zeros(6)
        site_pos = data.site_xpos[self.site]
        force, torque = np.zeros(3), np.zeros(3)
        for i in idx:
            if hand_is_1[i] and hand_is_2[i]:
                continue  # internal to the hand (finger on finger): no net external wrench
            mujoco.mj_contactForce(self.model, data, int(i), self._contact)
            frame = data.contact.frame[i].reshape(3, 3)
            sign = 1.0 if hand_is_2[i] else -1.0  # the contact force acts on geom 2, its reaction on geom 1
            f = sign * (frame.T @ self._contact[:3])
            force += f
            torque += sign * (frame.T @ self._contact[3:]) + cross(data.contact.pos[i] - site_pos, f)
        rot = data.site_xmat[self.site].reshape(3, 3)
        return np.concatenate([rot.T @ force, rot.T @ torque])

    def gravity_wrench(self) -> np.ndarray:
        """Wrench of the tool's own weight about the sensor site, in the sensor frame (the payload model)."""
        rot = self.data.site_xmat[self.site].reshape(3, 3)
        com = self.data.subtree_com[self.body] - self.data.site_xpos[self.site]
        f_world = self._mass * self._gravity
        t_world = cross(com, f_world)
        return np.concatenate([rot.T @ f_world, rot.T @ t_world])

    def compensated(self, raw: np.ndarray) -> np.ndarray:
        return raw - self.gravity_wrench() - self.bias

    # ----------------------------------------------------------------- episode life cycle
    def new_episode(self, rng: np.random.Generator, offset_std: tuple[float, float]) -> None:
        self.offset = np.concatenate([rng.normal(0.0, offset_std[0], 3), rng.normal(0.0, offset_std[1], 3)])
        self.bias = np.zeros(6)
        self.start_window()

    def tare(self) -> None:
        """Zero the sensor. Call with the hand empty, at rest, after ``mj_forward``."""
        self.bias = self.raw() - self.gravity_wrench()

    # ----------------------------------------------------------------- control-rate averaging
    def start_window(self) -> None:
        self._sum[:] = 0.0
        self._count = 0

    def accumulate(self) -> None:
        self._sum += self.raw()
        self._count += 1

    def read(self) -> np.ndarray:
        """Compensated mean over the current window (or the instantaneous value if the window is empty)."""
        raw = self._sum / self._count if self._count else self.raw()
        return self.compensated(raw)
