"""Position PID with acceleration feedforward over the paper's attitude PD: the *integral
action* the paper's introduction names as the usual alternative to adaptation.

``F = m_hat (p''_d + g e_z) + k_p e + k_d e' + I`` with ``e = p_d - p`` (per axis), then the
paper's force-to-attitude map (11), (13) and the Table II attitude PD, no CoM estimate (the
allocation assumes the CoM at O_b). ``m_hat = gamma_z0 / g`` (the configured mass estimate).

The integral ``I = int k_i e dt`` (N) is clamped per axis to ``[-i_max, i_max]`` (anti-windup
by clamping: the integrator stops at its bound and leaves it as soon as the error changes
sign); ``adapt_z``/``adapt_xy`` switch it per channel (0: a PD with feedforward).

Note that the paper's reduced horizontal law (13)-(14) *is* a PID on e in its linear part:
``gamma_hat + k_pxy s = (k_pxy lambda + 1/k_gamma) e + k_pxy e' + (lambda / k_gamma) int e``;
what this law lacks is the CoM estimate (15), and what it adds is the feedforward and the clamp.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from qjax.controllers.common import Command, Estimates, Measured, attitude_pd, force_command, integrate
from qjax.controllers.interface import LawSpec, Variant
from qjax.schema import GainTable, NonNegative, NonNegVec3, Positive, PosVec3, gain
from qjax.sim.params import GRAVITY, Controller, PidGains
from qjax.sim.reference import RefPoint
from qjax.sim.rotations import V3


class Law(NamedTuple):
    k_p: V3
    k_d: V3
    k_i: V3
    i_max: V3
    mass: Any
    k_p_att: V3
    k_v_att: V3
    adapt_z: Any
    adapt_xy: Any
    sin_max_tilt: Any
    cos_max_tilt: Any
    b: Any
    d: Any
    l: Any  # noqa: E741


class State(NamedTuple):
    i_x: Any  # N, integral terms
    i_y: Any
    i_z: Any
    comp: tuple


def law(c: Controller) -> Law:
    g = c.pid
    return Law(V3.of(g.k_p), V3.of(g.k_d), V3.of(g.k_i), V3.of(g.i_max), c.gamma_z0 / GRAVITY,
               V3.of(c.gains.k_p_att), V3.of(c.gains.k_v_att), c.adapt_z, c.adapt_xy,
               jnp.sin(c.max_tilt), jnp.cos(c.max_tilt), c.thrust_coeff, c.drag_coeff, c.arm_length)  # fmt: skip


def initial_state(c: Controller) -> State:
    z = jnp.zeros_like(c.gamma_z0)
    return State(c.gamma_xy0[0], c.gamma_xy0[1], z, (z, z, z))


def estimates(st: State, lw: Law) -> Estimates:
    z = jnp.zeros_like(st.i_x)
    return Estimates(lw.mass * GRAVITY + st.i_z, st.i_x, st.i_y, z, z, lw.mass)


def clamped_integrate(values, comps, increments, bounds):
    """Kahan-compensated integration clamped to ``[-bound, bound]`` (the compensation is reset
    where the clamp acts)."""
    new, cs = integrate(values, comps, increments)
    out = tuple(jnp.clip(v, -b, b) for v, b in zip(new, bounds))
    return out, tuple(jnp.where(v == o, c, 0.0) for v, o, c in zip(new, out, cs))


def control(st: State, lw: Law, ref: RefPoint, meas: Measured, dt, ref_at=None, t=None):
    e = ref.position - meas.position
    de = ref.velocity - meas.velocity
    a = ref.acceleration
    fx = lw.mass * a.x + lw.k_p.x * e.x + lw.k_d.x * de.x + st.i_x
    fy = lw.mass * a.y + lw.k_p.y * e.y + lw.k_d.y * de.y + st.i_y
    fz = lw.mass * (a.z + GRAVITY) + lw.k_p.z * e.z + lw.k_d.z * de.z + st.i_z
    z_c, phi_d, theta_d = force_command(fx, fy, fz, meas.att, lw.sin_max_tilt, lw.cos_max_tilt)
    _, (k_c, m_c, n_c) = attitude_pd(lw.k_p_att, lw.k_v_att, phi_d, theta_d, ref.yaw, meas.att, meas.omega)
    inc = (dt * lw.adapt_xy * lw.k_i.x * e.x, dt * lw.adapt_xy * lw.k_i.y * e.y, dt * lw.adapt_z * lw.k_i.z * e.z)
    values, comps = clamped_integrate((st.i_x, st.i_y, st.i_z), st.comp, inc, (lw.i_max.x, lw.i_max.y, lw.i_max.z))
    return Command(z_c, k_c, m_c, n_c, phi_d, theta_d, ref.yaw), State(*values, comps)


class PidTable(GainTable):
    """Defaults: the linear part of the paper's reduced law written as a PID, so that the two
    differ only in what the PID lacks (the CoM estimate) and adds (feedforward, the clamp):
    k_p = k_p,xy lambda_xy + 1/k_gamma,xy, k_d = k_p,xy, k_i = lambda_xy / k_gamma,xy (z alike)."""

    k_p: Positive | PosVec3 = gain((4.0, 4.0, 3.3 + 1 / 0.3), "N/m")
    k_d: Positive | PosVec3 = gain((2.0, 2.0, 3.0), "N s/m")
    k_i: NonNegative | NonNegVec3 = gain((2.0, 2.0, 1.1 / 0.3), "N/(m s)")
    i_max: Positive | PosVec3 = gain(5.0, "N", tunable=False, doc="clamp of the integral term (anti-windup)")


LAW = LawSpec(
    "pid", law, initial_state, control, estimates, tables={"pid": PidTable}, params_classes={"pid": PidGains},
    reads=("controller.gains.k_p_att", "controller.gains.k_v_att"), variants={"pid": Variant((1.0, 1.0, 0.0))},
    needs=("mass", "force", "max_tilt"), doc="position PID with feedforward over the Table II attitude PD",
)  # fmt: skip
