"""The L1 adaptive augmentation of the geometric SE(3) law, after Wu et al., "L1Quad: L1
adaptive augmentation of geometric control for agile quadrotors with performance guarantees"
(2023), written against qjax's public controller interface only.

The baseline is qjax's geometric law (its ``[geometric]`` gains). L1 adds to its thrust and
moments ``u_ad = -C(s) sigma_m``, the low-pass filtered matched part of an uncertainty
estimate, from a state predictor of the velocity (inertial) and the body rates:

    v_hat'  = -g e_z + (f R e_z + sigma_v) / m - a_v (v_hat - v)
    w_hat'  = J^-1 (M - w x J w + sigma_w)       - a_w (w_hat - w)

with the piecewise-constant adaptation law (one control period ``T``): for a predictor pole
``-a``, ``sigma = -B^-1 (-a) e^(-a T) / (e^(-a T) - 1) (x_hat - x)`` with ``B = 1/m`` and
``J^-1``. The matched part is ``sigma_v . b3`` for the thrust and all of ``sigma_w`` for the
moments; ``C(s)`` is a first-order low-pass filter with cutoffs ``cutoff_thrust`` and
``cutoff_moment``. Differences from the paper: first-order filters where it cascades two on the
moments, and the predictor stepped with the control period (forward Euler).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from qjax import LawSpec, Variant
from qjax.controllers import geometric
from qjax.controllers.common import Command, Estimates
from qjax.schema import GainTable, Positive, gain
from qjax.sim.params import GRAVITY
from qjax.sim.rotations import V3


class L1Gains(GainTable):
    """The L1 loop (the baseline's gains are the ``[geometric]`` table)."""

    a_v: Positive = gain(5.0, "1/s", doc="pole of the velocity predictor (A_s = -a_v I)")
    a_w: Positive = gain(5.0, "1/s", doc="pole of the body-rate predictor")
    cutoff_thrust: Positive = gain(35.0, "rad/s", doc="low-pass cutoff of the thrust augmentation")
    cutoff_moment: Positive = gain(7.0, "rad/s", doc="low-pass cutoff of the moment augmentation")


class Law(NamedTuple):
    base: geometric.Law
    a_v: Any
    a_w: Any
    cutoff_thrust: Any
    cutoff_moment: Any


class State(NamedTuple):
    base: geometric.State
    v_hat: V3  # predicted inertial velocity
    w_hat: V3  # predicted body rates
    sigma_v: V3  # N, the last uncertainty estimate (inertial)
    f_ad: Any  # N, filtered thrust augmentation
    m_ad: V3  # N m, filtered moment augmentation
    started: Any  # 0 until the predictor is initialised from the first measurement


def law(c) -> Law:
    t = c.plugins.l1
    return Law(geometric.law(c), t.a_v, t.a_w, t.cutoff_thrust, t.cutoff_moment)


def initial_state(c) -> State:
    z = jnp.zeros_like(c.gamma_z0)
    v0 = V3(z, z, z)
    return State(geometric.initial_state(c), v0, v0, v0, z, v0, z)


def estimates(st: State, lw: Law) -> Estimates:
    base = geometric.estimates(st.base, lw.base)
    s = st.sigma_v  # the air pushes with +sigma; qjax's gamma is the force the thrust must supply
    return base._replace(gamma_z=base.gamma_z - s.z, gamma_x=base.gamma_x - s.x, gamma_y=base.gamma_y - s.y)


def _mul(a: V3, b: V3) -> V3:
    return V3(a.x * b.x, a.y * b.y, a.z * b.z)


def _adaptation(a, dt):
    """The piecewise-constant law's factor ``(-a) e^(-a T) / (e^(-a T) - 1)`` (about 1/T)."""
    e = jnp.exp(-a * dt)
    return -a * e / (e - 1.0)


def control(st: State, lw: Law, ref, meas, dt, ref_at, t):
    m, j = lw.base.mass, lw.base.inertia
    on = st.started  # the predictor starts at the first measurement
    v_hat = (st.v_hat - meas.velocity) * on + meas.velocity
    w_hat = (st.w_hat - meas.omega) * on + meas.omega
    err_v, err_w = v_hat - meas.velocity, w_hat - meas.omega
    sigma_v = err_v * (-m * _adaptation(lw.a_v, dt))
    sigma_w = _mul(j, err_w) * -_adaptation(lw.a_w, dt)
    b3 = V3(meas.rot.r0.z, meas.rot.r1.z, meas.rot.r2.z)
    k_f, k_m = 1.0 - jnp.exp(-lw.cutoff_thrust * dt), 1.0 - jnp.exp(-lw.cutoff_moment * dt)
    f_ad = st.f_ad + k_f * (-sigma_v.dot(b3) - st.f_ad)
    m_ad = st.m_ad + (sigma_w * -1.0 - st.m_ad) * k_m
    cmd, base_next = geometric.control(st.base, lw.base, ref, meas, dt, ref_at, t)
    thrust, moment = cmd.z + f_ad, V3(cmd.k + m_ad.x, cmd.m + m_ad.y, cmd.n + m_ad.z)
    w = meas.omega
    zero = jnp.zeros_like(m)
    dv = b3 * (thrust / m) + sigma_v * (1.0 / m) + err_v * -lw.a_v - V3(zero, zero, zero + GRAVITY)
    dw = _div(moment - w.cross(_mul(j, w)) + sigma_w, j) + err_w * -lw.a_w
    nxt = State(base_next, v_hat + dv * dt, w_hat + dw * dt, sigma_v, f_ad, m_ad, jnp.ones_like(st.started))
    return Command(thrust, moment.x, moment.y, moment.z, cmd.phi_d, cmd.theta_d, cmd.psi_d), nxt


def _div(a: V3, b: V3) -> V3:
    return V3(a.x / b.x, a.y / b.y, a.z / b.z)


LAW = LawSpec(
    "l1_geometric", law, initial_state, control, estimates, tables={"l1": L1Gains}, reads=("controller.geometric.",),
    variants={"l1_geometric": Variant((0.0, 0.0, 0.0), ("k_x", "k_v", "k_r", "k_w", "a_v", "cutoff_thrust"))},
    needs=("mass", "force", "inertia"), doc="L1 adaptive augmentation of the geometric law (Wu et al. 2023)",
)  # fmt: skip
