"""The paper's reduced adaptive position/yaw controller (Sec. III) and its baseline.

One control step, at period T, from the measured state (perfect sensing of O_b's position and
velocity, Euler angles and body rates):

* altitude, eqs. (11)-(12): ``s_z = de_z + lambda_z e_z`` with ``e = p_d - p``;
  ``Z_c = (gamma_z_hat + k_pz s_z) / (cos phi cos theta)``; ``d gamma_z_hat = s_z / k_gamma_z``;
* horizontal, eqs. (13)-(14): ``[c_phi s_theta, -s_phi]_d = R_z(psi) (gamma_xy_hat +
  k_pxy s_xy) / Z_c`` with the paper's ``R_z = [[c, s], [-s, c]]``; solved for the desired
  roll and pitch (clipped to ``max_tilt``); ``d gamma_xy_hat = s_xy / k_gamma_xy``;
* attitude PD with Table II's gains read as ``moment = k_p e_eta - k_v d(eta)/dt`` (not
  ``I (k_p e - k_v de)``: that reading leaves a 40 deg steady pitch for a 5 cm CoM offset);
* CoM estimation, eq. (15), fed into the allocation (7). In our z-up frame the signs are
  ``d r_x_hat = -k_rC (theta_d - theta)`` (as printed) and ``d r_y_hat = +k_rC (phi_d - phi)``:
  a CoM at +y rolls the vehicle to negative phi, so the printed ``-`` would drive the y
  estimate away. (The printed law is consistent only with the printed eq. (6), whose two r_C
  terms have the same sign, which no right-handed frame gives.)

Estimates are integrated with forward Euler at T; the command uses the estimates held at the
start of the step. The adaptation switches multiply the update rates, so the non-adaptive
baseline (``adapt_xy = adapt_com = 0``, altitude adaptive) is the same traced function.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from qjax._pytree import pytree
from qjax.params import Controller
from qjax.reference import RefPoint
from qjax.rotations import euler_rates, wrap_angle


@pytree
class ControllerState:
    gamma_z: jnp.ndarray  # () N, gamma_z_hat: gravity plus vertical wind
    gamma_xy: jnp.ndarray  # (2,) N, gamma_xy_hat: horizontal wind (paper's sign)
    com: jnp.ndarray  # (2,) m, r_C_hat (x, y) in body axes
    carry: jnp.ndarray  # (5,) Kahan compensation of (gamma_z, gamma_xy, com) updates


class Command(NamedTuple):
    wrench: jnp.ndarray  # (4,) Z_c [N], K_c, M_c, N_c [N m]
    euler_d: jnp.ndarray  # (3,) rad, desired roll, pitch, yaw
    attitude_error: jnp.ndarray  # (3,) rad
    s_xyz: jnp.ndarray  # (3,) m/s, sliding variables (s_xy, s_z)


def initial_state(c: Controller) -> ControllerState:
    carry = jnp.zeros(5, c.com0.dtype)
    return ControllerState(gamma_z=c.gamma_z0, gamma_xy=c.gamma_xy0, com=c.com0, carry=carry)


def _kahan_add(x, comp, dx):
    """x + dx with Kahan compensation. In float32 an estimate of ~15 N stops moving once its
    1 ms increments fall under half an ulp (~1e-6 N); compensated summation keeps the
    integral exact to rounding, so float32 rollouts converge as far as float64 ones do."""
    y = dx - comp
    t = x + y
    return t, (t - x) - y


def control(cs: ControllerState, c: Controller, ref: RefPoint, position, velocity, euler, omega, dt):
    """One step: returns ``(Command, next ControllerState)``. ``velocity`` is inertial."""
    g = c.gains
    e = ref.position - position
    de = ref.velocity - velocity
    phi, theta, psi = euler[0], euler[1], euler[2]
    tilt_cos = jnp.maximum(jnp.cos(phi) * jnp.cos(theta), jnp.cos(c.max_tilt))

    s_z = de[2] + g.lambda_z * e[2]
    z_c = (cs.gamma_z + g.k_pz * s_z) / tilt_cos  # (11)

    s_xy = de[:2] + g.lambda_xy * e[:2]
    a = cs.gamma_xy + g.k_pxy * s_xy
    cpsi, spsi = jnp.cos(psi), jnp.sin(psi)
    v1 = (cpsi * a[0] + spsi * a[1]) / z_c  # R_z(psi) a / Z, (13)
    v2 = (-spsi * a[0] + cpsi * a[1]) / z_c
    smax = jnp.sin(c.max_tilt)
    phi_d = -jnp.arcsin(jnp.clip(v2, -smax, smax))
    theta_d = jnp.arcsin(jnp.clip(v1 / jnp.cos(phi_d), -smax, smax))

    euler_d = jnp.stack([phi_d, theta_d, ref.yaw])
    err = jnp.stack([phi_d - phi, theta_d - theta, wrap_angle(ref.yaw - psi)])
    moments = g.k_p_att * err - g.k_v_att * euler_rates(euler, omega)
    wrench = jnp.concatenate([z_c[None], moments])

    rates = jnp.concatenate(
        [
            (c.adapt_z * s_z / g.k_gamma_z)[None],  # (12)
            c.adapt_xy * s_xy / g.k_gamma_xy,  # (14)
            c.adapt_com * g.k_rc * jnp.stack([-err[1], err[0]]),  # (15)
        ]
    )
    x = jnp.concatenate([cs.gamma_z[None], cs.gamma_xy, cs.com])
    x, comp = _kahan_add(x, cs.carry, dt * rates)
    nxt = ControllerState(gamma_z=x[0], gamma_xy=x[1:3], com=x[3:5], carry=comp)
    return Command(wrench, euler_d, err, jnp.concatenate([s_xy, s_z[None]])), nxt
