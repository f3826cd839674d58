"""Rotations, once: unit quaternions (w, x, y, z), body to NED, and ZYX Euler angles.

Every function takes and returns plain floats and tuples, so the same source runs
in Python (ground stations, the simulator's commander) and compiled by numba inside
the simulator's 1 kHz step (:mod:`mavform.core.jit` compiles them there). Argument order
is always (yaw, pitch, roll) for Euler angles and (w, x, y, z) for quaternions.
"""

from __future__ import annotations

import math

JIT = ("quat_mul", "quat_exp", "quat_log", "quat_normalize", "rotate", "rotate_inv",
       "quat_from_euler", "euler_from_quat", "yaw_from_quat", "wrap_pi")


def quat_mul(a, b):
    """Hamilton product ``a * b`` of two quaternions (tuples of 4)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def quat_exp(rx, ry, rz):
    """Unit quaternion of the rotation vector ``(rx, ry, rz)`` (rad)."""
    a = math.sqrt(rx * rx + ry * ry + rz * rz)
    if a < 1e-12:
        return (1.0, 0.5 * rx, 0.5 * ry, 0.5 * rz)
    s = math.sin(0.5 * a) / a
    return (math.cos(0.5 * a), s * rx, s * ry, s * rz)


def quat_log(q):
    """Rotation vector (rad) of a unit quaternion, the short way round."""
    w, x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    k = 2.0 * math.atan2(n, w) / n
    return (k * x, k * y, k * z)


def quat_normalize(q):
    """``q / |q|``."""
    k = 1.0 / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] * k, q[1] * k, q[2] * k, q[3] * k)


def rotate(q, v):
    """``R(q) v``: a body vector in NED."""
    w, x, y, z = q
    vx, vy, vz = v
    return ((1.0 - 2.0 * (y * y + z * z)) * vx + 2.0 * (x * y - w * z) * vy
            + 2.0 * (x * z + w * y) * vz,
            2.0 * (x * y + w * z) * vx + (1.0 - 2.0 * (x * x + z * z)) * vy
            + 2.0 * (y * z - w * x) * vz,
            2.0 * (x * z - w * y) * vx + 2.0 * (y * z + w * x) * vy
            + (1.0 - 2.0 * (x * x + y * y)) * vz)


def rotate_inv(q, v):
    """``R(q)^T v``: a NED vector in the body frame."""
    return rotate((q[0], -q[1], -q[2], -q[3]), v)


def quat_from_euler(yaw, pitch, roll):
    """ZYX Euler angles (rad) to the body-to-NED quaternion."""
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def euler_from_quat(q):
    """Body-to-NED quaternion to ZYX ``(yaw, pitch, roll)`` (rad)."""
    w, x, y, z = q
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    sp = 2.0 * (w * y - x * z)
    if sp > 1.0:
        sp = 1.0
    elif sp < -1.0:
        sp = -1.0
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    return (yaw, math.asin(sp), roll)


def yaw_from_quat(q):
    """Heading (rad) of a body-to-NED quaternion."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def wrap_pi(a):
    """An angle (rad) wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def warm_up():
    """Call every function once with the types its Python callers use (floats, tuples
    of floats): compiled or loaded from the cache now, not in a real-time loop."""
    q = (1.0, 0.0, 0.0, 0.0)
    v = (0.0, 0.0, 0.0)
    quat_mul(q, q)
    quat_exp(0.0, 0.0, 0.0)
    quat_log(q)
    quat_normalize(q)
    rotate(q, v)
    rotate_inv(q, v)
    quat_from_euler(0.0, 0.0, 0.0)
    euler_from_quat(q)
    yaw_from_quat(q)
    wrap_pi(0.0)
