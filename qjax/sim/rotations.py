"""Small-vector algebra and rotations, written on scalars.

Vectors, quaternions and 3x3 matrices are NamedTuples of scalars (``V3``, ``Quat``, ``M3``),
not arrays. Once a single-vehicle function is ``vmap``-ped, every component is then one
contiguous ``(N,)`` array and a whole control step is elementwise work that XLA fuses into a
few loops; ``(N, 3)`` arrays would instead need strided slices, transposes and small
reductions, which measured 3-10x slower here.

Convention (used everywhere in qjax):

* quaternions are Hamilton, scalar first, ``q = (w, x, y, z)``, and map body-frame vectors to
  the inertial frame: ``v_I = R(q) v_b`` with ``R = R_I^B^T`` in the paper's notation;
* Euler angles ``eta2 = (phi, theta, psi)`` (roll, pitch, yaw) are ZYX:
  ``R = Rz(psi) @ Ry(theta) @ Rx(phi)``;
* body angular velocity ``nu2 = (p, q, r)`` relates to Euler rates by eq. (2),
  ``nu2 = J(eta2) @ d(eta2)/dt``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from qjax.sim.exact import sincos


@jax.custom_jvp
def clip_st(x, lo, hi):
    """``jnp.clip`` in the forward pass, identity in the derivative (straight-through).

    Used for the rotor command (w^2 >= 0, <= max) and the desired-tilt clips of the
    controller: a plain clip has zero derivative while it is active, which would silently
    cut the gradient of a tuning loss through every clipped step. The forward value is
    exactly ``jnp.clip``'s."""
    return jnp.clip(x, lo, hi)


@clip_st.defjvp
def _clip_st_jvp(primals, tangents):
    x, lo, hi = primals
    return clip_st(x, lo, hi), tangents[0]


_TAN_PI_8 = 0.41421356237309503


def atan2(y, x):
    """``arctan2`` that XLA can vectorise. In float32 it is Cephes' ``atanf`` polynomial with
    octant reduction (error <= 3 ulp, tested); XLA's own float32 ``atan2`` and ``asin`` are
    scalar library calls on CPU (9 ns per element, measured), a fifth of a control step.
    Its derivative is arctan2's own, ``(x dy - y dx) / (x^2 + y^2)`` (zero at the origin),
    not the polynomial's: differentiating the octant selects made tune's value_and_grad
    1.07-1.12x slower (``examples/exact_derivatives.py``). Other dtypes use ``jnp.arctan2``."""
    if jnp.result_type(y, x) != jnp.float32:
        return jnp.arctan2(y, x)
    return _atan2_f32(y, x)


def atan2_polynomial(y, x):
    """The float32 polynomial of :func:`atan2` with its own derivative (through the octant
    selects); for comparisons."""
    ax, ay = jnp.abs(x), jnp.abs(y)
    hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    t = lo / jnp.where(hi == 0, 1.0, hi)  # in [0, 1]
    big = t > _TAN_PI_8
    t = jnp.where(big, (t - 1.0) / (t + 1.0), t)  # |t| <= tan(pi/8)
    z = t * t
    p = ((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z - 3.33329491539e-1
    a = p * z * t + t + jnp.where(big, math.pi / 4, 0.0)
    a = jnp.where(ay > ax, math.pi / 2 - a, a)
    a = jnp.where(x < 0, math.pi - a, a)
    return jnp.where(y < 0, -a, a)


_atan2_f32 = jax.custom_jvp(atan2_polynomial)


@_atan2_f32.defjvp
def _atan2_f32_jvp(primals, tangents):
    y, x = primals
    dy, dx = tangents
    r2 = x * x + y * y
    inv = jnp.where(r2 > 0, 1.0 / jnp.where(r2 > 0, r2, 1.0), 0.0)
    return _atan2_f32(y, x), (x * dy - y * dx) * inv


def asin(x):
    """``arcsin`` via :func:`atan2` (vectorisable in float32); ``x`` in [-1, 1]. In float32 its
    derivative is arcsin's own, ``dx / sqrt(1 - x^2)`` (infinite at +-1, like ``jnp.arcsin``'s)."""
    if jnp.result_type(x) != jnp.float32:
        return _asin(x)
    return _asin_f32(x)


def _asin(x):
    return atan2(x, jnp.sqrt(jnp.maximum(1.0 - x * x, 0.0)))


@jax.custom_jvp
def _asin_f32(x):
    return _asin(x)


@_asin_f32.defjvp
def _asin_f32_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return _asin_f32(x), dx / jnp.sqrt(jnp.maximum(1.0 - x * x, 0.0))


class V3(NamedTuple):
    x: Any
    y: Any
    z: Any

    def __add__(a, b):
        return V3(a.x + b.x, a.y + b.y, a.z + b.z)

    def __sub__(a, b):
        return V3(a.x - b.x, a.y - b.y, a.z - b.z)

    def __neg__(a):
        return V3(-a.x, -a.y, -a.z)

    def __mul__(a, s):
        """Scale by a scalar."""
        return V3(a.x * s, a.y * s, a.z * s)

    __rmul__ = __mul__

    def dot(a, b):
        return a.x * b.x + a.y * b.y + a.z * b.z

    def cross(a, b):
        return V3(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x)

    def norm(a):
        return jnp.sqrt(a.dot(a))

    def error_norm(a):
        """``norm()`` with a zero derivative at the origin (where ``sqrt``'s is infinite and
        would turn an exactly converged error into a NaN gradient); the same value."""
        return _safe_norm(a.x, a.y, a.z)

    @staticmethod
    def of(arr) -> V3:
        """From a (3,) array (or (..., 3): components along the last axis)."""
        return V3(arr[..., 0], arr[..., 1], arr[..., 2])

    def array(a):
        """As an array with the components along the last axis."""
        return jnp.stack([a.x, a.y, a.z], axis=-1)


@jax.custom_jvp
def _safe_norm(x, y, z):
    return jnp.sqrt(x * x + y * y + z * z)


@_safe_norm.defjvp
def _safe_norm_jvp(primals, tangents):
    x, y, z = primals
    n = _safe_norm(x, y, z)
    dx, dy, dz = tangents
    inv = jnp.where(n > 0, 1.0 / jnp.where(n > 0, n, 1.0), 0.0)
    return n, (x * dx + y * dy + z * dz) * inv


class Quat(NamedTuple):
    w: Any
    x: Any
    y: Any
    z: Any

    @staticmethod
    def of(arr) -> Quat:
        return Quat(arr[..., 0], arr[..., 1], arr[..., 2], arr[..., 3])

    def array(q):
        return jnp.stack([q.w, q.x, q.y, q.z], axis=-1)


class M3(NamedTuple):
    """3x3 matrix as three rows."""

    r0: V3
    r1: V3
    r2: V3

    def __matmul__(a, v: V3) -> V3:
        return V3(a.r0.dot(v), a.r1.dot(v), a.r2.dot(v))

    def tmul(a, v: V3) -> V3:
        """``a.T @ v``."""
        return a.r0 * v.x + a.r1 * v.y + a.r2 * v.z

    @staticmethod
    def of(arr) -> M3:
        return M3(V3.of(arr[..., 0, :]), V3.of(arr[..., 1, :]), V3.of(arr[..., 2, :]))

    def array(a):
        return jnp.stack([a.r0.array(), a.r1.array(), a.r2.array()], axis=-2)


def quat_mul(p: Quat, q: Quat) -> Quat:
    """Hamilton product p * q."""
    return Quat(
        p.w * q.w - p.x * q.x - p.y * q.y - p.z * q.z,
        p.w * q.x + p.x * q.w + p.y * q.z - p.z * q.y,
        p.w * q.y - p.x * q.z + p.y * q.w + p.z * q.x,
        p.w * q.z + p.x * q.y - p.y * q.x + p.z * q.w,
    )


def quat_derivative(q: Quat, w: V3) -> Quat:
    """dq/dt for body angular velocity ``w``: 0.5 * q * (0, w)."""
    return Quat(
        -0.5 * (q.x * w.x + q.y * w.y + q.z * w.z),
        0.5 * (q.w * w.x + q.y * w.z - q.z * w.y),
        0.5 * (q.w * w.y - q.x * w.z + q.z * w.x),
        0.5 * (q.w * w.z + q.x * w.y - q.y * w.x),
    )


def quat_normalize(q: Quat) -> Quat:
    n = 1.0 / jnp.sqrt(q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z)
    return Quat(q.w * n, q.x * n, q.y * n, q.z * n)


def quat_to_rot(q: Quat) -> M3:
    """Rotation matrix R (body -> inertial) of a unit quaternion."""
    w, x, y, z = q
    return M3(
        V3(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        V3(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        V3(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def euler_to_quat(phi, theta, psi) -> Quat:
    """Unit quaternion of ZYX Euler angles."""
    cr, cp, cy = jnp.cos(0.5 * phi), jnp.cos(0.5 * theta), jnp.cos(0.5 * psi)
    sr, sp, sy = jnp.sin(0.5 * phi), jnp.sin(0.5 * theta), jnp.sin(0.5 * psi)
    return Quat(
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


class Attitude(NamedTuple):
    """ZYX angles with the sines and cosines the controller needs, read off R without trig
    beyond the three angles themselves (singular at theta = +-90 deg, like any ZYX set)."""

    phi: Any
    theta: Any
    psi: Any
    sphi: Any
    cphi: Any
    stheta: Any
    ctheta: Any
    spsi: Any
    cpsi: Any


def attitude(rot: M3) -> Attitude:
    ctheta = jnp.sqrt(rot.r0.x * rot.r0.x + rot.r1.x * rot.r1.x)
    inv = 1.0 / ctheta
    stheta = -rot.r2.x
    return Attitude(
        phi=atan2(rot.r2.y, rot.r2.z),
        theta=atan2(stheta, ctheta),
        psi=atan2(rot.r1.x, rot.r0.x),
        sphi=rot.r2.y * inv,
        cphi=rot.r2.z * inv,
        stheta=stheta,
        ctheta=ctheta,
        spsi=rot.r1.x * inv,
        cpsi=rot.r0.x * inv,
    )


def attitude_of(phi, theta, psi) -> Attitude:
    """:class:`Attitude` of given ZYX angles (e.g. a noisy measurement), the sines and cosines
    by :func:`qjax.sim.exact.sincos`."""
    (sf, cf), (st, ct), (sp, cp) = sincos(phi), sincos(theta), sincos(psi)
    return Attitude(phi, theta, psi, sf, cf, st, ct, sp, cp)


def rot_of(att: Attitude) -> M3:
    """R = Rz(psi) Ry(theta) Rx(phi) from an :class:`Attitude`'s sines and cosines."""
    sf, cf, st, ct, sp, cp = att.sphi, att.cphi, att.stheta, att.ctheta, att.spsi, att.cpsi
    return M3(
        V3(cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf),
        V3(sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf),
        V3(-st, ct * sf, ct * cf),
    )


def euler_rates(att: Attitude, w: V3) -> V3:
    """d(eta2)/dt from body rates: the inverse of eq. (2)'s Jacobian."""
    tth = att.stheta / att.ctheta
    return V3(
        w.x + att.sphi * tth * w.y + att.cphi * tth * w.z,
        att.cphi * w.y - att.sphi * w.z,
        (att.sphi * w.y + att.cphi * w.z) / att.ctheta,
    )


def euler_jacobian(phi, theta):
    """J(eta2) of eq. (2) as a (3, 3) array: nu2 = J @ d(eta2)/dt (ZYX angles)."""
    sphi, cphi, sth, cth = jnp.sin(phi), jnp.cos(phi), jnp.sin(theta), jnp.cos(theta)
    return jnp.array([[1.0, 0.0, -sth], [0.0, cphi, cth * sphi], [0.0, -sphi, cth * cphi]])


def wrap_angle(a):
    """Wrap an angle to [-pi, pi] (arithmetic, no trig)."""
    return a - (2 * math.pi) * jnp.round(a * (1 / (2 * math.pi)))


def skew(a: V3) -> M3:
    """S(a) with S(a) @ b == a x b."""
    z = jnp.zeros_like(a.x)
    return M3(V3(z, -a.z, a.y), V3(a.z, z, -a.x), V3(-a.y, a.x, z))
