"""What every position/yaw controller shares: the measurement it reads, the command it gives,
the force-to-attitude map of the paper's eqs. (11) and (13), the Euler attitude PD, and the
feedforward along a reference computed by forward-mode differentiation in time.

A controller module (``adaptive``, ``adaptive_full``, ``pid``, ``geometric``) provides

* ``Law`` and ``law(c: Controller) -> Law``: its per-rollout constants in scalar form;
* ``initial_state(c) -> State``;
* ``control(state, law, ref, meas, dt, ref_at, t) -> (Command, next State)``;
* ``estimates(state, law) -> Estimates``: what it believes about the constant disturbance, the
  CoM and the mass (for the traces and the results table).

Sign conventions (the paper's): the error is ``e = p_d - p``; a desired inertial force ``F``
is what the thrust must supply, ``m a = F_thrust - m g e_z - gamma`` with ``gamma`` the wind
force of eq. (4), so at rest ``F = m g e_z + gamma``.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from qjax.sim.params import GRAVITY
from qjax.sim.reference import RefPoint
from qjax.sim.rotations import M3, V3, Attitude, asin, clip_st, euler_rates, wrap_angle


class Measured(NamedTuple):
    """What the controller reads: O_b's position and inertial velocity, the ZYX attitude (with
    its rotation matrix, body -> inertial) and the body rates."""

    position: V3
    velocity: V3
    att: Attitude
    omega: V3
    rot: M3


class Command(NamedTuple):
    z: Any  # N, Z_c
    k: Any  # N m, K_c, M_c, N_c (about the CoM estimate)
    m: Any
    n: Any
    phi_d: Any  # rad
    theta_d: Any
    psi_d: Any


class Estimates(NamedTuple):
    """``gamma_z``: the vertical force estimate (m g plus vertical wind), N; ``gamma_x/y``: the
    horizontal constant-force estimate (an integral action's state, in N, counts as one);
    ``com_x/y``: the CoM estimate the allocation uses, m; ``mass``: the mass the law uses, kg
    (NaN for a law that has no mass parameter)."""

    gamma_z: Any
    gamma_x: Any
    gamma_y: Any
    com_x: Any
    com_y: Any
    mass: Any


def kahan_add(x, comp, dx):
    """x + dx with Kahan compensation. In float32 an estimate of ~15 N stops moving once its
    1 ms increments fall under half an ulp (~1e-6 N); compensated summation keeps the
    integral exact to rounding, so float32 rollouts converge as far as float64 ones do."""
    y = dx - comp
    t = x + y
    return t, (t - x) - y


def integrate(values: tuple, comps: tuple, increments: tuple) -> tuple[tuple, tuple]:
    new = [kahan_add(x, c, dx) for x, c, dx in zip(values, comps, increments)]
    return tuple(v for v, _ in new), tuple(c for _, c in new)


def force_command(fx, fy, fz, att: Attitude, sin_max_tilt, cos_max_tilt):
    """Eqs. (11) and (13) for a desired inertial force: ``Z_c = f_z / (c_phi c_theta)`` and
    ``[c_phi s_theta, -s_phi]_d = R_z(psi) (f_x, f_y) / Z_c`` with the paper's
    ``R_z = [[c, s], [-s, c]]``, solved for the desired roll and pitch. The cosine of the tilt
    is clipped at ``max_tilt`` and the sines at ``sin(max_tilt)`` (straight-through)."""
    tilt_cos = clip_st(att.cphi * att.ctheta, cos_max_tilt, 1.0)
    z_c = fz / tilt_cos
    inv_z = 1.0 / z_c
    v1 = (att.cpsi * fx + att.spsi * fy) * inv_z
    v2 = clip_st((att.cpsi * fy - att.spsi * fx) * inv_z, -sin_max_tilt, sin_max_tilt)
    phi_d = -asin(v2)
    theta_d = asin(clip_st(v1 / jnp.sqrt(1.0 - v2 * v2), -sin_max_tilt, sin_max_tilt))
    return z_c, phi_d, theta_d


def attitude_pd(k_p: V3, k_v: V3, phi_d, theta_d, psi_d, att: Attitude, omega: V3, ff=None):
    """``moment = k_p e_eta - k_v d(eta)/dt`` per Euler angle (Table II's reading, see
    :mod:`qjax.controllers.adaptive`). With ``ff = (d(eta_d)/dt, moment_ff)`` the rate term
    acts on the rate error and ``moment_ff`` is added. Returns ``(e_eta, (K, M, N))``."""
    err = V3(phi_d - att.phi, theta_d - att.theta, wrap_angle(psi_d - att.psi))
    rates = euler_rates(att, omega)
    if ff is None:
        return err, (k_p.x * err.x - k_v.x * rates.x, k_p.y * err.y - k_v.y * rates.y, k_p.z * err.z - k_v.z * rates.z)
    rd, mff = ff
    return err, (
        k_p.x * err.x + k_v.x * (rd.x - rates.x) + mff.x,
        k_p.y * err.y + k_v.y * (rd.y - rates.y) + mff.y,
        k_p.z * err.z + k_v.z * (rd.z - rates.z) + mff.z,
    )


# ----------------------------------------------------------------------------- feedforward


def time_derivatives(f: Callable, t):
    """``(f(t), f'(t), f''(t))`` of a function of time by nested forward-mode ``jvp``: exact
    to rounding for the analytic references (no finite differences, no hand-written snap)."""
    one = jnp.ones_like(t)

    def first(s):
        return jax.jvp(f, (s,), (one,))

    (y, dy), (_, ddy) = jax.jvp(first, (t,), (one,))
    return y, dy, ddy


def reference_force(ref: RefPoint, mass_xy, mass_z, bias: V3) -> V3:
    """The force the thrust supplies along the reference at zero error:
    ``m (a_d + g e_z) + gamma``."""
    a = ref.acceleration
    return V3(mass_xy * a.x + bias.x, mass_xy * a.y + bias.y, mass_z * (a.z + GRAVITY) + bias.z)


def yaw_frame(f: V3, psi) -> M3:
    """The attitude whose thrust axis is along ``f`` and whose ZYX yaw is ``psi``:
    ``b3 = f / |f|``, ``b1`` in the vertical plane of the heading ``(cos psi, sin psi, 0)``,
    ``b2 = b3 x b1``. (Lee et al. project the heading onto the plane normal to b3, which gives a
    ZYX yaw that differs from ``psi`` by O(tilt^2); this frame keeps the yaw references of all
    controllers identical.)"""
    b3 = f * (1.0 / f.norm())
    y_c = V3(-jnp.sin(psi), jnp.cos(psi), jnp.zeros_like(psi))
    b1 = y_c.cross(b3)
    b1 = b1 * (1.0 / b1.norm())
    b2 = b3.cross(b1)
    return M3(V3(b1.x, b2.x, b3.x), V3(b1.y, b2.y, b3.y), V3(b1.z, b2.z, b3.z))


def lee_frame(f: V3, psi) -> M3:
    """Lee et al.'s desired frame: ``b3 = f / |f|``, ``b2 = b3 x c1 / |b3 x c1|`` with the
    heading ``c1 = (cos psi, sin psi, 0)``, ``b1 = b2 x b3`` (the heading projected onto the
    plane normal to b3; its ZYX yaw differs from ``psi`` by O(tilt^2))."""
    b3 = f * (1.0 / f.norm())
    c1 = V3(jnp.cos(psi), jnp.sin(psi), jnp.zeros_like(psi))
    b2 = b3.cross(c1)
    b2 = b2 * (1.0 / b2.norm())
    b1 = b2.cross(b3)
    return M3(V3(b1.x, b2.x, b3.x), V3(b1.y, b2.y, b3.y), V3(b1.z, b2.z, b3.z))


def vee_skew(a: M3) -> V3:
    """``vee((A - A^T) / 2)``: the axial vector of A's skew part."""
    return V3(0.5 * (a.r2.y - a.r1.z), 0.5 * (a.r0.z - a.r2.x), 0.5 * (a.r1.x - a.r0.y))


def mat_tmul(a: M3, b: M3) -> M3:
    """``A^T B``."""
    cols = (V3(b.r0.x, b.r1.x, b.r2.x), V3(b.r0.y, b.r1.y, b.r2.y), V3(b.r0.z, b.r1.z, b.r2.z))
    return M3(*(V3(*(a.tmul(c)[i] for c in cols)) for i in range(3)))


def flat_rates(rd: M3, drd: M3, ddrd: M3) -> tuple[V3, V3]:
    """Body rates and their derivative along a desired attitude ``R_d(t)``:
    ``hat(W) = R^T R'`` and ``W' = vee(skew(R^T R''))`` (``R'^T R'`` is symmetric)."""
    return vee_skew(mat_tmul(rd, drd)), vee_skew(mat_tmul(rd, ddrd))


def rigid_moment(j: V3, w: V3, dw: V3) -> V3:
    """``J dW + W x J W`` for a diagonal inertia ``J``: the moment that makes the body follow
    the rates ``W(t)``."""
    jw = V3(j.x * w.x, j.y * w.y, j.z * w.z)
    return V3(j.x * dw.x, j.y * dw.y, j.z * dw.z) + w.cross(jw)
