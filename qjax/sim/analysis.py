"""Closed-form and equilibrium predictions of the closed loop's steady state.

At a steady hover every rate and velocity is zero, so the equilibrium follows from statics:

1. **Force.** The thrust must balance gravity and the wind: ``Z R e_z = m g e_z + gamma_F``
   (paper's sign), which fixes the thrust ``Z = |m g e_z + gamma_F|`` and, for a yaw ``psi``,
   the roll and pitch.
2. **Moment.** About O_b, the rotor moments of ``u = B(r_C_hat)^-1 [Z, K_c, M_c, N_c]`` plus the
   gravity moment (physical plant) plus the wind moment vanish. With CoM estimation on, the
   roll/pitch errors are zero at rest (eq. 15 stops only there), so ``K_c = M_c = 0`` and the
   moment balance fixes ``r_C_hat``; with it off, ``r_C_hat`` is frozen and the balance fixes the
   steady attitude errors ``K_c / k_p, M_c / k_p``. The yaw moment fixes ``psi``.
3. **Position.** Eq. (13) at rest: ``R_z(psi) (gamma_xy_hat + k_pxy lambda_xy e_xy) = Z [c_phi_d
   s_theta_d, -s_phi_d]``. With horizontal adaptation, ``e_xy = 0`` and this gives
   ``gamma_xy_hat``; without it, ``gamma_xy_hat`` is frozen and this gives the offset ``e_xy``.

Step 2 is three equations in three unknowns, solved by Newton's method with ``jax.jacfwd``
through the same wrench and allocation functions the simulator uses; the rest is explicit.

Closed forms (small angles, physical plant, exact allocation, r_C in the x-y plane):

* non-adaptive: ``e_xy ~ (gamma_xy - (m g)^2 / k_p * Rz(psi) r_xy) / (k_pxy lambda_xy)``: the
  uncompensated gravity moment ``m g r`` is held by an attitude error ``m g r / k_p``, which
  tilts the thrust and adds a horizontal force ``(m g)^2 r / k_p`` along the CoM offset;
* with ``r_C = 0`` that is exactly ``gamma_xy / (k_pxy lambda_xy)``;
* CoM estimate (tilt angle ``a`` of the thrust, ``cos a = m g / Z``):
  physical + exact: ``r_hat = r cos^2 a`` (the wind force acts at O_b, not at the CoM);
  physical + paper: ``r_hat = 2 r cos^2 a`` (the shortcut counts only half of the rotors' arm);
  paper + paper: ``r_hat = r``; paper + exact: ``r_hat = r / 2``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from qjax import xla
from qjax.sim import allocation, plant
from qjax.sim.params import GRAVITY, Params
from qjax.sim.plant import PlantState
from qjax.sim.rotations import V3, euler_to_quat, wrap_angle


def _attitude_for(p: Params, psi):
    """Thrust, roll and pitch that balance gravity and wind at yaw ``psi``."""
    m = p.vehicle.mass
    f = p.wind.force + jnp.stack([0.0 * m, 0.0 * m, m * GRAVITY])
    z = jnp.sqrt(jnp.sum(f * f))
    n = f / z
    c, s = jnp.cos(psi), jnp.sin(psi)
    w1 = c * n[0] + s * n[1]  # R_z(psi) n_xy = (c_phi s_theta, -s_phi)
    w2 = -s * n[0] + c * n[1]
    phi = -jnp.arcsin(w2)
    theta = jnp.arctan2(w1, n[2])
    return z, phi, theta


def _unpack(p: Params, x):
    c = p.controller
    psi, a = x[0], x[1:]
    z, phi, theta = _attitude_for(p, psi)
    com_hat = jnp.where(c.adapt_com > 0, a, c.com0)
    att_err = jnp.where(c.adapt_com > 0, jnp.zeros(2, a.dtype), a)  # (phi_d - phi, theta_d - theta)
    return psi, z, phi, theta, com_hat, att_err


def _moment_residual(p: Params, x, plant_model: str, alloc: str):
    g = p.controller.gains
    bd, dist = plant.body(p.vehicle), plant.disturbance(p.wind)
    psi, z, phi, theta, com_hat, att_err = _unpack(p, x)
    n_c = g.k_p_att[2] * wrap_angle(p.reference.yaw - psi)
    k_c, m_c = g.k_p_att[0] * att_err[0], g.k_p_att[1] * att_err[1]
    u = allocation.allocate(alloc, z, k_c, m_c, n_c, com_hat[0], com_hat[1], bd.b, bd.d, bd.l)
    zero = jnp.zeros_like(z)
    rest = V3(zero, zero, zero)
    state = PlantState(rest, euler_to_quat(phi, theta, psi), rest, rest)
    force, moment = plant.wrench(state, u, bd, dist, plant_model)
    return moment.array(), force.array()


@functools.partial(xla.jit, static_argnames=("plant_model", "alloc", "iters"))
def steady_state(p: Params, plant_model: str = "physical", alloc: str = "exact", iters: int = 30) -> dict:
    """Predicted equilibrium of one rollout's closed loop (see the module docstring): ``iters``
    Newton steps, compiled as one program (run op by op, the 30 steps took 3.3 s a call)."""
    x = jnp.stack([p.reference.yaw, jnp.zeros_like(p.reference.yaw), jnp.zeros_like(p.reference.yaw)])
    res = lambda x: _moment_residual(p, x, plant_model, alloc)[0]  # noqa: E731
    jac = jax.jacfwd(res)
    x = jax.lax.fori_loop(0, iters, lambda _, x: x - jnp.linalg.solve(jac(x), res(x)), x)
    moment, force = _moment_residual(p, x, plant_model, alloc)
    psi, z, phi, theta, com_hat, att_err = _unpack(p, x)
    c, g = p.controller, p.controller.gains
    phi_d, theta_d = phi + att_err[0], theta + att_err[1]
    cpsi, spsi = jnp.cos(psi), jnp.sin(psi)
    v = z * jnp.stack([jnp.cos(phi_d) * jnp.sin(theta_d), -jnp.sin(phi_d)])
    rhs = jnp.stack([cpsi * v[0] - spsi * v[1], spsi * v[0] + cpsi * v[1]])  # R_z^T Z v
    adapt_xy = c.adapt_xy > 0
    gamma_xy = jnp.where(adapt_xy, rhs, c.gamma_xy0)
    e_xy = jnp.where(adapt_xy, jnp.zeros(2, rhs.dtype), (rhs - c.gamma_xy0) / (g.k_pxy * g.lambda_xy))
    vertical = z * jnp.cos(phi) * jnp.cos(theta)
    adapt_z = c.adapt_z > 0
    gamma_z = jnp.where(adapt_z, vertical, c.gamma_z0)
    e_z = jnp.where(adapt_z, 0.0, (vertical - c.gamma_z0) / (g.k_pz * g.lambda_z))
    e = jnp.concatenate([e_xy, e_z[None]])
    return {
        "position_error": e,  # (3,) m, p_d - p
        "position_error_norm": jnp.sqrt(jnp.sum(e * e)),
        "yaw_error": wrap_angle(p.reference.yaw - psi),  # rad
        "euler": jnp.stack([phi, theta, psi]),
        "attitude_error": att_err,
        "thrust": z,
        "gamma_z_hat": gamma_z,
        "gamma_xy_hat": gamma_xy,
        "com_hat": com_hat,
        "residual": jnp.sqrt(jnp.sum(moment**2) + jnp.sum(force**2)),
    }


def offset_small_angle(p: Params) -> jnp.ndarray:
    """Closed-form non-adaptive horizontal offset (physical plant, exact allocation, small
    angles, com0 = 0): ``(gamma_xy - (m g)^2 / k_p * Rz(psi_d) r_xy) / (k_pxy lambda_xy)``."""
    v, g = p.vehicle, p.controller.gains
    mg = v.mass * GRAVITY
    psi = p.reference.yaw
    r = v.com[:2]
    r_i = jnp.stack([jnp.cos(psi) * r[0] - jnp.sin(psi) * r[1], jnp.sin(psi) * r[0] + jnp.cos(psi) * r[1]])
    k_att = g.k_p_att[:2][::-1]  # pitch gain holds r_x, roll gain holds r_y
    return (p.wind.force[:2] - mg**2 / k_att * r_i) / (g.k_pxy * g.lambda_xy)


# ----------------------------------------------------------------------------- tracking

# (acceleration feedforward, attitude feedforward of rates and moment) per controller name
FEEDFORWARD = {
    "adaptive": (False, False),
    "non_adaptive": (False, False),
    "adaptive_full": (True, True),
    "pid": (True, False),
    "geometric": (True, True),
    "geometric_integral": (True, True),
}


def horizontal_loop(controller: str, p: Params):
    """The linearised horizontal closed loop of one controller about the hover (small tilt,
    ``Z ~ m g``, CoM at O_b, estimates converged to their true values), per axis:

    * plant ``m s^2 X = m g theta``; attitude ``J s^2 theta = P(s) (theta_d - theta)
      + k_v (s theta_ff c - s theta) + J s^2 theta_ff c`` with ``c = 1`` where the law feeds
      the reference's rates and moment forward (``theta_ff = F_ff / (m g)``), and
      ``P(s) = k_p + k_I / s``: the CoM estimate (15) is an integral action in the attitude loop,
      ``k_I = m g k_rC`` (the allocation about ``r_C_hat`` applies ``-Z r_hat``);
    * ``m g theta_d = F_ff + C(s) E`` with ``E = X_d - X``, ``F_ff = m s^2 X_d`` where the law
      feeds the acceleration forward, and the position feedback ``C(s)``: reduced adaptive
      ``(k_pxy + 1/(k_gamma s))(s + lambda)``, non-adaptive ``k_pxy (s + lambda)``, PID
      ``k_p + k_d s + k_i / s``, geometric ``k_x + k_v s (+ k_i / s)``.

    Solving gives ``E / X_d = m s^2 (D - P a - c (k_v s + J s^2) a) / (m s^2 D + P C)`` with
    ``D = J s^2 + k_v s + P`` and ``a = 1`` for acceleration feedforward. Returns
    ``(transfer(s), characteristic polynomial coefficients)`` (numpy, host side)."""
    import numpy as np

    c = jax.device_get(p.controller)
    f = lambda x: float(np.asarray(x).reshape(-1)[0])  # noqa: E731
    m = float(p.vehicle.mass)
    g = c.gains
    accel, att_ff = FEEDFORWARD[controller]
    if controller.startswith("geometric"):
        kp, kv, j = f(c.geometric.k_r[1:]), f(c.geometric.k_w[1:]), f(c.inertia[1:])
    else:
        kp, kv, j = f(g.k_p_att[1:]), f(g.k_v_att[1:]), f(c.inertia[1:])
    # position feedback as polynomial numerator / s^k: C(s) = num(s) / s
    if controller in ("adaptive", "adaptive_full"):
        kpx, lam, kg = float(g.k_pxy), float(g.lambda_xy), float(g.k_gamma_xy)
        num = np.polymul([kpx, 1 / kg], [1.0, lam])  # (k_pxy s + 1/k_gamma)(s + lambda) / s
    elif controller == "non_adaptive":
        num = np.polymul([float(g.k_pxy), 0.0], [1.0, float(g.lambda_xy)])
    elif controller == "pid":
        num = [f(c.pid.k_d), f(c.pid.k_p), f(c.pid.k_i)]
    else:
        ki = f(c.geometric.k_i) if controller == "geometric_integral" else 0.0
        num = [f(c.geometric.k_v), f(c.geometric.k_x), ki]
    # attitude stiffness P(s) / s: k_p, plus the CoM estimate's integral action m g k_rC / s
    # (the allocation about r_C_hat adds -Z r_hat, and r_hat integrates the attitude error)
    k_int = m * GRAVITY * float(g.k_rc) * float(c.adapt_com) if controller in ("adaptive", "adaptive_full") else 0.0
    stiff = np.array([kp, k_int])
    d = np.polyadd([j, kv, 0.0, 0.0], stiff)  # D(s) s = J s^3 + k_v s^2 + k_p s + k_I
    # characteristic polynomial of (m s^2 D + P C) s^2 = m s^3 (D s) + (P s) num
    char = np.polyadd(np.polymul([m, 0.0, 0.0, 0.0], d), np.polymul(stiff, np.asarray(num, float)))
    resid = np.polysub(d, stiff) if accel else d
    if att_ff and accel:
        resid = np.polysub(resid, [j, kv, 0.0, 0.0])

    def transfer(s):
        return m * s**4 * np.polyval(resid, s) / np.polyval(char, s)

    return transfer, char


def circle_tracking_rms(controller: str, p: Params) -> float:
    """Predicted steady RMS of |e_p| on the circle of ``p.reference`` (radius R, period T):
    both horizontal axes see a sinusoid of amplitude R at w = 2 pi / T, a quarter period apart,
    so |e_p| is constant and equal to ``R |E/X_d (j w)|``."""
    import math

    transfer, _ = horizontal_loop(controller, p)
    w = 2 * math.pi / float(p.reference.period)
    return float(p.reference.radius) * abs(transfer(1j * w))
