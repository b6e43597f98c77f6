"""Rotation helpers (numpy, no dependencies) for the end-effector controller and the experts."""

from __future__ import annotations

import math

import numpy as np

# The end-effector frame at the home orientation: approach axis z pointing down, x forward.
R_DOWN = np.diag([1.0, -1.0, -1.0])
_EYE = np.eye(3)


# Scalar trigonometry goes through `math`: numpy ufuncs on scalars are ~10x slower on this hot path.


def euler_to_ee(rpy: np.ndarray) -> np.ndarray:
    """End-effector rotation for the wrist joint angles (roll, pitch, yaw): Rz(yaw) Ry(pitch) Rx(roll) R_DOWN."""
    cr, sr = math.cos(rpy[0]), math.sin(rpy[0])
    cp, sp = math.cos(rpy[1]), math.sin(rpy[1])
    cy, sy = math.cos(rpy[2]), math.sin(rpy[2])
    m = np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )
    return m @ R_DOWN


def ee_to_euler(rot: np.ndarray) -> np.ndarray:
    """Inverse of :func:`euler_to_ee` (unique for |pitch| < pi/2)."""
    m = rot @ R_DOWN.T
    pitch = math.asin(min(1.0, max(-1.0, -m[2, 0])))
    roll = math.atan2(m[2, 1], m[2, 2])
    yaw = math.atan2(m[1, 0], m[0, 0])
    return np.array([roll, pitch, yaw])


def expmap(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` (Rodrigues)."""
    theta = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if theta < 1e-12:
        return _EYE.copy()
    k = w / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return _EYE + math.sin(theta) * kx + (1.0 - math.cos(theta)) * (kx @ kx)


def logmap(rot: np.ndarray) -> np.ndarray:
    """Rotation vector of the rotation matrix ``rot``."""
    cos = np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    if theta < 1e-9:
        return np.zeros(3)
    axis = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    sin = np.sin(theta)
    if sin < 1e-6:  # theta ~ pi: R = 2 k k^T - I, read k off the largest column of (R + I) / 2
        kk = (rot + np.eye(3)) / 2.0
        i = int(np.argmax(np.diag(kk)))
        k = kk[:, i] / np.sqrt(kk[i, i])
        return k * theta
    return axis / (2.0 * sin) * theta


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3-vector cross product (``np.cross`` costs ~20 us of argument handling on this hot path)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def tilt_angle(rot: np.ndarray, axis: int = 2) -> float:
    """Angle (rad) between the body's ``axis`` column and the world vertical."""
    return math.acos(min(1.0, abs(float(rot[2, axis]))))
