"""Rotations: unit quaternions for the plant, Euler ZYX angles for the controller.

Convention (used everywhere in qjax):

* quaternions are Hamilton, scalar first, ``q = (w, x, y, z)``, and map body-frame vectors to
  the inertial frame: ``v_I = R(q) v_b`` with ``R = R_I^B^T`` in the paper's notation;
* Euler angles ``eta2 = (phi, theta, psi)`` (roll, pitch, yaw) are ZYX:
  ``R = Rz(psi) @ Ry(theta) @ Rx(phi)``;
* body angular velocity ``nu2 = (p, q, r)`` relates to Euler rates by eq. (2),
  ``nu2 = J(eta2) @ d(eta2)/dt``.

Everything is written as explicit small-vector algebra (no 3x3 ``dot``) because that is what
XLA fuses best once the functions are ``vmap``-ped over thousands of vehicles.
"""

from __future__ import annotations

import jax.numpy as jnp


def cross(a, b):
    """Cross product of two (3,) vectors."""
    return jnp.stack(
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    )


def skew(a):
    """Skew-symmetric matrix S(a) with S(a) @ b == cross(a, b)."""
    z = jnp.zeros_like(a[0])
    return jnp.stack(
        [
            jnp.stack([z, -a[2], a[1]]),
            jnp.stack([a[2], z, -a[0]]),
            jnp.stack([-a[1], a[0], z]),
        ]
    )


def matvec(a, x):
    """``a @ x`` for a small matrix, as an elementwise product and a row sum (fuses under vmap)."""
    return jnp.sum(a * x, axis=-1)


def quat_mul(p, q):
    """Hamilton product p * q."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return jnp.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ]
    )


def quat_derivative(q, omega):
    """dq/dt for body angular velocity ``omega``: 0.5 * q * (0, omega)."""
    w, x, y, z = q
    p, r_, s = omega
    return 0.5 * jnp.stack(
        [
            -x * p - y * r_ - z * s,
            w * p + y * s - z * r_,
            w * r_ - x * s + z * p,
            w * s + x * r_ - y * p,
        ]
    )


def quat_to_rot(q):
    """Rotation matrix R (body -> inertial) of a unit quaternion."""
    w, x, y, z = q
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def euler_to_quat(eta):
    """Unit quaternion of ZYX Euler angles (phi, theta, psi)."""
    h = 0.5 * eta
    cr, cp, cy = jnp.cos(h[0]), jnp.cos(h[1]), jnp.cos(h[2])
    sr, sp, sy = jnp.sin(h[0]), jnp.sin(h[1]), jnp.sin(h[2])
    return jnp.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def quat_to_euler(q):
    """ZYX Euler angles (phi, theta, psi) of a unit quaternion; theta in [-pi/2, pi/2]."""
    w, x, y, z = q
    phi = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    theta = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    psi = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([phi, theta, psi])


def euler_to_rot(eta):
    """R = Rz(psi) Ry(theta) Rx(phi)."""
    return quat_to_rot(euler_to_quat(eta))


def euler_rates(eta, omega):
    """d(eta2)/dt from body rates: the inverse of eq. (2)'s Jacobian, singular at theta = +-90 deg."""
    sphi, cphi = jnp.sin(eta[0]), jnp.cos(eta[0])
    cth, tth = jnp.cos(eta[1]), jnp.tan(eta[1])
    p, q, r = omega
    return jnp.stack(
        [
            p + sphi * tth * q + cphi * tth * r,
            cphi * q - sphi * r,
            (sphi * q + cphi * r) / cth,
        ]
    )


def euler_jacobian(eta):
    """J(eta2) of eq. (2): nu2 = J @ d(eta2)/dt (ZYX angles)."""
    sphi, cphi = jnp.sin(eta[0]), jnp.cos(eta[0])
    sth, cth = jnp.sin(eta[1]), jnp.cos(eta[1])
    one, zero = jnp.ones_like(sphi), jnp.zeros_like(sphi)
    return jnp.stack(
        [
            jnp.stack([one, zero, -sth]),
            jnp.stack([zero, cphi, cth * sphi]),
            jnp.stack([zero, -sphi, cth * cphi]),
        ]
    )


def wrap_angle(a):
    """Wrap an angle to (-pi, pi]."""
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))
