"""The wrist force/torque sensor as the policy sees it.

MuJoCo's ``force``/``torque`` sensors report the interaction wrench between the hand subtree and the wrist,
which includes the hand's own weight (the subtree gravity). Like the paper's Flexiv sensor this module:

* reports the **external** wrench that the environment exerts on the tool, in the end-effector (TCP) frame,
  torques about the TCP: ``[fx, fy, fz, tx, ty, tz]`` in N and N m;
* removes the tool's weight with a payload model (mass and centre of mass of the hand subtree, rotated with the
  hand), so a held object's weight *is* measured;
* removes a per-episode sensor offset with a tare taken at reset with the hand empty and at rest.

The filter. The physics runs at 500 Hz. MuJoCo keeps every physics step's sample of the two sensors in its
history buffer (``nsample`` = the substeps of one control period), so the 10 Hz reading is the **mean over the
whole control period**, a box filter (an anti-aliased decimation, as a real sensor's driver does), and the
**peak** force over the period is available for the safety stop; so is the 500 Hz stream itself. A contact that
lasts part of the period reads as its impulse divided by the period.

MuJoCo 4's force/torque sensors do not see contacts with flex (cloth) elements, so in models with a flex the
contact wrench of every hand-flex contact is added explicitly at every physics step (the same sum reproduces the
sensor on rigid contacts to numerical precision; see ``tests/test_sim_sensor.py``).
"""

from __future__ import annotations

import mujoco
import numpy as np

from lerobot_lift.sim.rotations import cross

SENSOR_NAMES = ("ft_force", "ft_torque")


class WristFTSensor:
    """Gravity-compensated, tared external wrench at the TCP, read from the ``ft_force``/``ft_torque`` sensors.

    The two sensors must be declared with ``nsample`` equal to the physics steps per control period.
    """

    def __init__(
        self, model: mujoco.MjModel, data: mujoco.MjData, site: str = "ft", body: str = "hand"
    ) -> None:
        self.model, self.data = model, data
        self.site = model.site(site).id
        self.body = model.body(body).id
        self._adr = []  # (sensordata slice, history values slice, history cursor index, nsample)
        for name in SENSOR_NAMES:
            s = model.sensor(name)
            n = int(model.sensor_history[s.id, 0])
            h = int(model.sensor_historyadr[s.id])
            self._adr.append((slice(s.adr[0], s.adr[0] + 3), slice(h + 2 + n, h + 2 + n + 3 * n), h + 1, n))
        self.nsample = self._adr[0][3]
        self._mass = float(model.body_subtreemass[self.body])
        subtree = {b for b in range(model.nbody) if self._in_subtree(model, b)}
        # Lookup over geom ids, one longer so that a flex side of a contact (geom id -1) reads False.
        self._hand_geom = np.zeros(model.ngeom + 1, dtype=bool)
        self._hand_geom[[g for g in range(model.ngeom) if model.geom_bodyid[g] in subtree]] = True
        self.has_flex = model.nflex > 0
        self._contact = np.zeros(6)
        self._gravity = np.array(model.opt.gravity, float)
        self.offset = np.zeros(6)  # the simulated sensor's zero error, drawn per episode
        self.bias = np.zeros(6)  # what the tare measured
        self._flex = np.zeros((max(self.nsample, 1), 6))  # flex contact wrench per physics step of the period
        self._flex_count = 0
        self._gravity_start = np.zeros(6)
        self._gravity_end: np.ndarray | None = None  # the weight's wrench at the end of the last period

    def _in_subtree(self, model: mujoco.MjModel, body: int) -> bool:
        while body > 0:
            if body == self.body:
                return True
            body = int(model.body_parentid[body])
        return False

    # ----- instantaneous values -----------------------------------------------------------------------
    def raw(self) -> np.ndarray:
        """Uncompensated reading now: external wrench incl. the tool's weight, plus the sensor offset (site frame)."""
        sd = self.data.sensordata
        # MuJoCo's sensor reports the wrench the tool exerts across the cut; negate it to get the wrench the world
        # exerts on the tool (an external-wrench sensor, Flexiv's convention).
        out = -np.concatenate([sd[self._adr[0][0]], sd[self._adr[1][0]]])
        if self.has_flex:
            out += self.contact_wrench(flex_only=True)
        return out + self.offset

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

    def now(self) -> np.ndarray:
        """Compensated instantaneous reading (at reset, before any control period has run)."""
        return self.compensated(self.raw())

    # ----- episode life cycle -------------------------------------------------------------------------
    def new_episode(self, rng: np.random.Generator, offset_std: tuple[float, float]) -> None:
        self.offset = np.concatenate([rng.normal(0.0, offset_std[0], 3), rng.normal(0.0, offset_std[1], 3)])
        self.bias = np.zeros(6)
        self._gravity_end = None

    def tare(self) -> None:
        """Zero the sensor. Call with the hand empty, at rest, after ``mj_forward``."""
        self.bias = self.raw() - self.gravity_wrench()
        self._gravity_end = None

    # ----- one control period -------------------------------------------------------------------------
    def start_period(self) -> None:
        """Call before the physics steps of a control period."""
        # The period starts where the last one ended: reuse the weight's wrench computed there.
        self._gravity_start = self._gravity_end if self._gravity_end is not None else self.gravity_wrench()
        self._gravity_end = None
        self._flex_count = 0

    def _end_gravity(self) -> np.ndarray:
        self._gravity_end = self.gravity_wrench()
        return self._gravity_end

    def add_flex_sample(self) -> None:
        """Call after each physics step of the period in a model with cloth (MuJoCo's sensor misses it)."""
        self._flex[self._flex_count] = self.contact_wrench(flex_only=True)
        self._flex_count += 1

    def _raw_period(self) -> np.ndarray:
        """The period's raw samples (external wrench incl. the tool's weight, before the tare), oldest first."""
        hist = self.data.history
        n = self.nsample
        out = np.empty((n, 6))
        for k, (_, values, cursor, _) in enumerate(self._adr):
            order = (int(hist[cursor]) + 1 + np.arange(n)) % n
            out[:, 3 * k : 3 * k + 3] = -hist[values].reshape(n, 3)[order]
        if self.has_flex:
            out[: self._flex_count] += self._flex[: self._flex_count]
        return out

    def period(self) -> np.ndarray:
        """The period's compensated stream, ``(nsample, 6)``, oldest first."""
        n = self.nsample
        # The hand turns during the period: interpolate its weight's wrench between the period's ends.
        w = (np.arange(n) / max(n - 1, 1))[:, None]
        gravity = (1.0 - w) * self._gravity_start + w * self._end_gravity()
        return self._raw_period() + self.offset - gravity - self.bias

    def period_mean_and_peak(self) -> tuple[np.ndarray, float]:
        """The period's compensated mean wrench and its peak force norm (N), without building the stream.

        The peak subtracts the tool weight's mean over the period (the hand turns at most 0.1 rad per period:
        under 0.3 N from the exact interpolation, against a safety threshold of tens of newtons).
        """
        if self.has_flex:  # the cloth's per-step contacts are in chronological order: use the full stream
            stream = self.period()
            return stream.mean(axis=0), float(
                np.sqrt(np.einsum("ij,ij->i", stream[:, :3], stream[:, :3]).max())
            )
        hist = self.data.history
        n = self.nsample
        forces = hist[self._adr[0][1]].reshape(n, 3)
        torques = hist[self._adr[1][1]].reshape(n, 3)
        correction = self.offset - 0.5 * (self._gravity_start + self._end_gravity()) - self.bias
        mean = correction - np.concatenate([forces.mean(axis=0), torques.mean(axis=0)])
        peak = correction[:3] - forces
        return mean, float(np.sqrt(np.einsum("ij,ij->i", peak, peak).max()))
