"""SO(3) and quaternion helpers.

Conventions (everywhere in the project):
- world frame NED, body frame FRD; a rotation matrix ``R`` maps body vectors to world vectors
  (the paper's ``R : A -> I``), so a world vector ``x_w = R @ x_b``;
- quaternions are scalar first ``(w, x, y, z)``, as MAVLink sends them, and represent the same
  body-to-world rotation (Hamilton product, ``R(q) v = q * v * q^-1``);
- Euler angles are aerospace ZYX (yaw, pitch, roll): ``R = Rz(yaw) Ry(pitch) Rx(roll)``.

Pure functions, no I/O. :func:`skew`, :func:`cross`, :func:`mat_mul`, :func:`mat_vec`, :func:`so3_exp`,
:func:`rotvec_to_quat`, :func:`quat_normalize`, :func:`quat_multiply` and :func:`quat_to_rot` are compiled
(``offboard.core.compiled``): the plant's RK4 and the EKF's predict call them from machine code, every other caller
from Python.
"""

from __future__ import annotations

import math

import numpy as np

from offboard.core.compiled import compiled

_EPS = 1e-12


@compiled
def skew(v: np.ndarray) -> np.ndarray:
    """The matrix ``v_x`` with ``skew(v) @ w == cross(v, w)`` (the paper's ``sk(v)`` / ``v_x``)."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


@compiled
def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` for two 3-vectors (``np.cross`` is for batches of vectors and costs several times more on one)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@compiled
def mat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` for compiled code (numba's ``@`` calls scipy's BLAS, no dependency of the core)."""
    out = np.zeros((a.shape[0], b.shape[1]))
    for i in range(a.shape[0]):
        for j in range(b.shape[1]):
            for k in range(a.shape[1]):
                out[i, j] += a[i, k] * b[k, j]
    return out


@compiled
def mat_vec(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``a @ v`` for compiled code (as :func:`mat_mul`)."""
    out = np.zeros(a.shape[0])
    for i in range(a.shape[0]):
        for k in range(a.shape[1]):
            out[i] += a[i, k] * v[k]
    return out


def vee(m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`skew` for a skew-symmetric matrix."""
    return np.array([m[2, 1], m[0, 2], m[1, 0]])


@compiled
def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: the rotation ``exp(skew(phi))``."""
    theta = math.sqrt(np.sum(phi * phi))
    k = skew(phi)
    if theta < 1e-8:
        return np.eye(3) + k + 0.5 * mat_mul(k, k)
    return np.eye(3) + (math.sin(theta) / theta) * k + ((1.0 - math.cos(theta)) / theta**2) * mat_mul(k, k)


def so3_log(r: np.ndarray) -> np.ndarray:
    """Rotation vector ``phi`` with ``so3_exp(phi) == r`` and ``|phi| <= pi``."""
    return quat_to_rotvec(rot_to_quat(r))


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    q = quat_normalize(q)
    if q[0] < 0.0:
        q = -q
    s = float(np.linalg.norm(q[1:]))
    if s < 1e-12:
        return 2.0 * q[1:]
    angle = 2.0 * np.arctan2(s, q[0])
    return angle * q[1:] / s


@compiled
def rotvec_to_quat(phi: np.ndarray) -> np.ndarray:
    """``Exp(phi)`` as a unit quaternion."""
    theta = math.sqrt(np.sum(phi * phi))
    if theta < 1e-12:
        return quat_normalize(np.array([1.0, 0.5 * phi[0], 0.5 * phi[1], 0.5 * phi[2]]))
    axis = phi / theta
    s = math.sin(theta / 2.0)
    return np.array([math.cos(theta / 2.0), s * axis[0], s * axis[1], s * axis[2]])


@compiled
def quat_normalize(q: np.ndarray) -> np.ndarray:
    """``q / |q|``; a zero or non-finite ``q`` raises ValueError."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not math.isfinite(n) or n < _EPS:
        raise ValueError("cannot normalise a zero or non-finite quaternion")
    return np.array([q[0] / n, q[1] / n, q[2] / n, q[3] / n])


@compiled
def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of scalar-first quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


@compiled
def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """The body-to-world rotation ``R(q / |q|)``."""
    w, x, y, z = quat_normalize(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(r: np.ndarray) -> np.ndarray:
    """Scalar-first unit quaternion of a rotation matrix (Shepperd's method), with ``w >= 0``."""
    m = np.asarray(r, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s])
    q = quat_normalize(q)
    return -q if q[0] < 0.0 else q


def reorthonormalize(r: np.ndarray) -> np.ndarray:
    """Closest rotation to ``r`` in the Frobenius norm (polar decomposition via SVD)."""
    u, _, vt = np.linalg.svd(r)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def euler_to_rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """ZYX aerospace Euler angles to the body-to-world rotation."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def rot_to_euler(r: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a body-to-world rotation, ZYX convention."""
    pitch = float(np.arcsin(np.clip(-r[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(r[2, 1], r[2, 2]))
    yaw = float(np.arctan2(r[1, 0], r[0, 0]))
    return roll, pitch, yaw


def euler_to_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    return rot_to_quat(euler_to_rot(roll, pitch, yaw))


def quat_to_euler(q: np.ndarray) -> tuple[float, float, float]:
    return rot_to_euler(quat_to_rot(q))


def projector(x: np.ndarray) -> np.ndarray:
    """The paper's ``pi_x = I - x x^T``: projection onto the tangent space of S^2 at unit ``x``."""
    return np.eye(3) - np.outer(x, x)
