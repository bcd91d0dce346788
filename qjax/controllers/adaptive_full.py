"""The paper's unreduced adaptive law (Sec. III A-B) with the translational regressor in full:
mass, constant wind force and the feedforward ``m (p''_d + lambda e')``, plus the CoM estimate
(15) and feedforward in the attitude loop.

From ``m s' = m (p''_d + lambda e' + g e_z) + gamma - F`` (``s = e' + lambda e``, ``e = p_d - p``,
per channel), the regressor of (m, gamma) is ``(a_r, 1)`` with ``a_r = p''_d + lambda e'`` (plus
``g`` vertically). As in the paper, each channel has its own estimates ("each estimate is used
for its respective controller"):

* vertical: ``F_z = m_z (a_r,z + g) + gamma_z + k_pz s_z``;
  ``m_z' = (a_r,z + g) s_z / k_mass_z``, ``gamma_z' = s_z / k_gamma_z``;
* horizontal: ``F_xy = m_xy a_r,xy + gamma_xy + k_pxy s_xy``;
  ``m_xy' = a_r,xy . s_xy / k_mass_xy``, ``gamma_xy' = s_xy / k_gamma_xy``;

with Lyapunov function ``m s^2 / 2 + (m~^2 k_mass + gamma~^2 k_gamma) / 2`` per channel, whose
derivative is ``-k_p s^2`` (the tilt and the attitude lag aside, as in the paper). In a hover the
vertical mass and wind are identifiable only together (their regressors ``g`` and ``1`` are
constant); a trajectory that accelerates horizontally excites ``m_xy``.

Then (11), (13) give ``Z_c`` and the desired roll and pitch. The attitude loop is Table II's PD on
the Euler angles with the reference's feedforward: the desired angles along the reference at
zero error (the force ``m (p''_d(t) + g e_z) + gamma`` with the estimates held, its ZYX angles
for ``psi_d(t)``), differentiated twice in time (:func:`.common.time_derivatives`), give
``eta_d'`` for the rate term and the moment ``J W_d' + W_d x J W_d`` (``J``:
``controller.inertia``, which Table I lists as unused only by the reduced law). The CoM estimate
is eq. (15) as in :mod:`.adaptive`. ``m_z(0) = m_xy(0) = gamma_z0 / g``, ``gamma_z(0) = 0``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from qjax.controllers import adaptive
from qjax.controllers.common import (
    Command,
    Estimates,
    Measured,
    attitude_pd,
    force_command,
    integrate,
    reference_force,  # fmt: skip
    rigid_moment,
    time_derivatives,
    yaw_frame,
)
from qjax.controllers.interface import LawSpec, Variant
from qjax.schema import GainTable, Positive, gain
from qjax.sim.params import GRAVITY, Controller, FullGains
from qjax.sim.reference import RefPoint
from qjax.sim.rotations import V3, attitude, attitude_of


class Law(NamedTuple):
    """The reduced law's constants (Table II, switches, tilt clip, allocation) and the mass
    adaptation and inertia the full law adds."""

    base: adaptive.Law
    inv_k_mass_z: Any
    inv_k_mass_xy: Any
    inertia: V3

    # what the rollout's allocation reads from every law
    b = property(lambda self: self.base.b)
    d = property(lambda self: self.base.d)
    l = property(lambda self: self.base.l)  # noqa: E741


class State(NamedTuple):
    gamma_z: Any  # N, vertical wind (gravity is in m_z g)
    gamma_x: Any  # N
    gamma_y: Any
    com_x: Any  # m
    com_y: Any
    mass_z: Any  # kg
    mass_xy: Any
    comp: tuple  # Kahan compensations of the seven estimates


def law(c: Controller) -> Law:
    f = c.adaptive_full
    return Law(adaptive.law(c), 1.0 / f.k_mass_z, 1.0 / f.k_mass_xy, V3.of(c.inertia))


def initial_state(c: Controller) -> State:
    z = jnp.zeros_like(c.gamma_z0)
    m0 = c.gamma_z0 / GRAVITY
    return State(z, c.gamma_xy0[0], c.gamma_xy0[1], c.com0[0], c.com0[1], m0, m0, (z,) * 7)


def estimates(st: State, lw: Law) -> Estimates:
    return Estimates(st.mass_z * GRAVITY + st.gamma_z, st.gamma_x, st.gamma_y, st.com_x, st.com_y, st.mass_xy)


def flat_euler(f: V3, psi) -> V3:
    """ZYX angles of the attitude with thrust along ``f`` and yaw ``psi`` (what (11), (13) give
    at zero error)."""
    att = attitude(yaw_frame(f, psi))
    return V3(att.phi, att.theta, att.psi)


def control(st: State, full: Law, ref: RefPoint, meas: Measured, dt, ref_at, t):
    lw = full.base
    att = meas.att
    e = ref.position - meas.position
    de = ref.velocity - meas.velocity
    s = V3(de.x + lw.lambda_xy * e.x, de.y + lw.lambda_xy * e.y, de.z + lw.lambda_z * e.z)
    a = ref.acceleration
    a_r = V3(a.x + lw.lambda_xy * de.x, a.y + lw.lambda_xy * de.y, a.z + lw.lambda_z * de.z + GRAVITY)
    fx = st.mass_xy * a_r.x + st.gamma_x + lw.k_pxy * s.x
    fy = st.mass_xy * a_r.y + st.gamma_y + lw.k_pxy * s.y
    fz = st.mass_z * a_r.z + st.gamma_z + lw.k_pz * s.z
    z_c, phi_d, theta_d = force_command(fx, fy, fz, att, lw.sin_max_tilt, lw.cos_max_tilt)

    bias = V3(st.gamma_x, st.gamma_y, st.gamma_z)

    def angles(v):  # the desired angles along the reference at zero error
        r = ref_at(v)
        return flat_euler(reference_force(r, st.mass_xy, st.mass_z, bias), r.yaw)

    eta, d_eta, dd_eta = time_derivatives(angles, t)
    body = lambda ang, rate: euler_body_rates(attitude_of(*ang), rate)  # noqa: E731
    w_d, dj = jax.jvp(lambda ang: body(ang, d_eta), (eta,), (d_eta,))  # W_d and J(eta)' eta'
    dw_d = dj + body(eta, dd_eta)
    moment_ff = rigid_moment(full.inertia, w_d, dw_d)
    err, (k_c, m_c, n_c) = attitude_pd(lw.k_p, lw.k_v, phi_d, theta_d, ref.yaw, att, meas.omega, (d_eta, moment_ff))

    increments = (
        dt * lw.adapt_z * lw.inv_k_gamma_z * s.z,
        dt * lw.adapt_xy * lw.inv_k_gamma_xy * s.x,
        dt * lw.adapt_xy * lw.inv_k_gamma_xy * s.y,
        -dt * lw.adapt_com * lw.k_rc * err.y,  # (15)
        dt * lw.adapt_com * lw.k_rc * err.x,
        dt * lw.adapt_z * full.inv_k_mass_z * a_r.z * s.z,
        dt * lw.adapt_xy * full.inv_k_mass_xy * (a_r.x * s.x + a_r.y * s.y),
    )
    values, comps = integrate(st[:7], st.comp, increments)
    return Command(z_c, k_c, m_c, n_c, phi_d, theta_d, ref.yaw), State(*values, comps)


def euler_body_rates(att, d_eta: V3) -> V3:
    """Body rates from ZYX angle rates: eq. (2), ``nu2 = J(eta2) d(eta2)/dt``."""
    return V3(
        d_eta.x - att.stheta * d_eta.z,
        att.cphi * d_eta.y + att.ctheta * att.sphi * d_eta.z,
        -att.sphi * d_eta.y + att.ctheta * att.cphi * d_eta.z,
    )


class FullGainsTable(GainTable):
    """adaptive_full's mass adaptation (it reads the Table II gains of ``[gains]`` too)."""

    k_mass_z: Positive = gain(100.0, "m^2/(kg s^2)", doc="vertical mass adaptation")
    k_mass_xy: Positive = gain(5.0, "m^2/(kg s^2)", doc="horizontal (0.5 diverged at 2 m/s on the circle: the adaptation outran the attitude loop)")


LAW = LawSpec(
    "adaptive_full", law, initial_state, control, estimates, tables={"adaptive_full": FullGainsTable},
    params_classes={"adaptive_full": FullGains}, reads=("controller.gains.",),
    variants={"adaptive_full": Variant((1.0, 1.0, 1.0), tuple(adaptive.GainsTable.model_fields) + tuple(FullGainsTable.model_fields))},
    needs=("mass", "force", "com", "inertia", "max_tilt"), doc="the full-regressor adaptive law of Sec. III (mass adaptation)",
)  # fmt: skip
