"""The paper's reduced adaptive position/yaw controller (Sec. III) and its baseline.

One control step, at period T, from the measured state (perfect sensing of O_b's position and
velocity, the attitude and the body rates):

* altitude, eqs. (11)-(12): ``s_z = de_z + lambda_z e_z`` with ``e = p_d - p``;
  ``Z_c = (gamma_z_hat + k_pz s_z) / (cos phi cos theta)``; ``d gamma_z_hat = s_z / k_gamma_z``;
* horizontal, eqs. (13)-(14): ``[c_phi s_theta, -s_phi]_d = R_z(psi) (gamma_xy_hat +
  k_pxy s_xy) / Z_c`` with the paper's ``R_z = [[c, s], [-s, c]]``; solved for the desired
  roll and pitch (clipped to ``max_tilt``); ``d gamma_xy_hat = s_xy / k_gamma_xy``;
* the clips (tilt, desired angles) are straight-through for gradients (:func:`clip_st`);
* attitude PD with Table II's gains read as ``moment = k_p e_eta - k_v d(eta)/dt`` (not
  ``I (k_p e - k_v de)``: that reading leaves a 40 deg steady pitch for a 5 cm CoM offset);
* CoM estimation, eq. (15), fed into the allocation (7). In our z-up frame the signs are
  ``d r_x_hat = -k_rC (theta_d - theta)`` (as printed) and ``d r_y_hat = +k_rC (phi_d - phi)``:
  a CoM at +y rolls the vehicle to negative phi, so the printed ``-`` would drive the y
  estimate away. (The printed law is consistent only with the printed eq. (6), whose two r_C
  terms have the same sign, which no right-handed frame gives.)

Estimates are integrated with forward Euler at T (Kahan-compensated, see
:func:`qjax.controllers.common.kahan_add`);
the command uses the estimates held at the start of the step. The adaptation switches multiply
the update rates, so the non-adaptive baseline (``adapt_xy = adapt_com = 0``, altitude
adaptive) is the same traced function.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from qjax.controllers.common import Command, Estimates, Measured, attitude_pd, force_command, integrate
from qjax.controllers.interface import LawSpec, Variant
from qjax.schema import GainTable, Positive, PosVec3, gain
from qjax.sim.params import Controller, Gains
from qjax.sim.reference import RefPoint
from qjax.sim.rotations import V3


class Law(NamedTuple):
    """Per-rollout controller constants in scalar form (built once, outside the scan)."""

    lambda_z: Any
    k_pz: Any
    inv_k_gamma_z: Any
    lambda_xy: Any
    k_pxy: Any
    inv_k_gamma_xy: Any
    k_p: V3  # attitude, roll/pitch/yaw
    k_v: V3
    k_rc: Any
    adapt_z: Any
    adapt_xy: Any
    adapt_com: Any
    sin_max_tilt: Any
    cos_max_tilt: Any
    b: Any  # the rotor coefficients and arm the allocation assumes
    d: Any
    l: Any  # noqa: E741


def law(c: Controller) -> Law:
    g = c.gains
    return Law(
        g.lambda_z, g.k_pz, 1.0 / g.k_gamma_z, g.lambda_xy, g.k_pxy, 1.0 / g.k_gamma_xy,
        V3.of(g.k_p_att), V3.of(g.k_v_att), g.k_rc, c.adapt_z, c.adapt_xy, c.adapt_com,
        jnp.sin(c.max_tilt), jnp.cos(c.max_tilt), c.thrust_coeff, c.drag_coeff, c.arm_length,
    )  # fmt: skip


class ControllerState(NamedTuple):
    gamma_z: Any  # N, gamma_z_hat: gravity plus vertical wind
    gamma_x: Any  # N, gamma_xy_hat: horizontal wind (paper's sign)
    gamma_y: Any
    com_x: Any  # m, r_C_hat in body axes
    com_y: Any
    comp: tuple  # Kahan compensations of the five estimates


State = ControllerState


def initial_state(c: Controller) -> ControllerState:
    zero = jnp.zeros_like(c.gamma_z0)
    return ControllerState(c.gamma_z0, c.gamma_xy0[0], c.gamma_xy0[1], c.com0[0], c.com0[1], (zero,) * 5)


def estimates(cs: ControllerState, lw: Law) -> Estimates:
    return Estimates(cs.gamma_z, cs.gamma_x, cs.gamma_y, cs.com_x, cs.com_y, jnp.full_like(cs.gamma_z, jnp.nan))


def control(cs: ControllerState, lw: Law, ref: RefPoint, meas: Measured, dt, ref_at=None, t=None):
    """One step: returns ``(Command, next ControllerState)``."""
    att = meas.att
    e = ref.position - meas.position
    de = ref.velocity - meas.velocity
    s_z = de.z + lw.lambda_z * e.z
    s_x = de.x + lw.lambda_xy * e.x
    s_y = de.y + lw.lambda_xy * e.y
    # (11) and (13): the force gamma_hat + k_p s
    f = (cs.gamma_x + lw.k_pxy * s_x, cs.gamma_y + lw.k_pxy * s_y, cs.gamma_z + lw.k_pz * s_z)
    z_c, phi_d, theta_d = force_command(*f, att, lw.sin_max_tilt, lw.cos_max_tilt)
    err, (k_c, m_c, n_c) = attitude_pd(lw.k_p, lw.k_v, phi_d, theta_d, ref.yaw, att, meas.omega)

    increments = (
        dt * lw.adapt_z * lw.inv_k_gamma_z * s_z,  # (12)
        dt * lw.adapt_xy * lw.inv_k_gamma_xy * s_x,  # (14)
        dt * lw.adapt_xy * lw.inv_k_gamma_xy * s_y,
        -dt * lw.adapt_com * lw.k_rc * err.y,  # (15), x: -k_rC (theta_d - theta)
        dt * lw.adapt_com * lw.k_rc * err.x,  # (15), y: +k_rC (phi_d - phi)
    )
    values, comps = integrate((cs.gamma_z, cs.gamma_x, cs.gamma_y, cs.com_x, cs.com_y), cs.comp, increments)
    return Command(z_c, k_c, m_c, n_c, phi_d, theta_d, ref.yaw), ControllerState(*values, comps)


class GainsTable(GainTable):
    """Table II: the paper's gains (``[gains]``)."""

    lambda_z: Positive = gain(1.1, "1/s")
    k_pz: Positive = gain(3.0, "N s/m")
    k_gamma_z: Positive = gain(0.3, "m/N", doc="altitude adaptation: d(gamma_z_hat)/dt = s_z / k_gamma_z")
    lambda_xy: Positive = gain(1.0, "1/s")
    k_pxy: Positive = gain(2.0, "N s/m")
    k_gamma_xy: Positive = gain(0.5, "m/N", doc="horizontal adaptation (14)")
    k_p_att: Positive | PosVec3 = gain(40.0, "N m/rad", doc="attitude PD: roll, pitch, yaw")
    k_v_att: Positive | PosVec3 = gain(10.0, "N m s/rad")
    k_rc: Positive = gain(5.0, "m/(rad s)", doc="CoM estimation rate, eq. (15)")


_OFF = ("k_gamma_xy", "k_rc")  # the gains of what non_adaptive switches off
LAW = LawSpec(
    "adaptive", law, initial_state, control, estimates, tables={"gains": GainsTable}, params_classes={"gains": Gains},
    variants={"adaptive": Variant((1.0, 1.0, 1.0)),
              "non_adaptive": Variant((1.0, 0.0, 0.0), tuple(g for g in GainsTable.model_fields if g not in _OFF), idle=_OFF)},
    needs=("mass", "force", "com", "max_tilt"), doc="the paper's reduced adaptive law (11)-(15); non_adaptive: gamma_z only",
)  # fmt: skip
