"""6-DOF quadrotor plant: eq. (3) about the geometric centre O_b, with a centre-of-mass offset.

Frames and signs (the one convention of qjax; the paper mixes several):

* inertial frame: earth-fixed, **z up**. The paper's ``g_RB = [m R^T g^I; 0]`` with
  ``g^I = [0 0 9.81]`` sits on the left-hand side of eq. (3), so gravity acts along -z: this is
  what makes the altitude law (11)-(12) stabilise with positive gains (gamma_z_hat -> +m g);
* body frame at O_b (intersection of the rotor arms), **z_b up along the thrust**, x_b towards
  rotor 1, rotors counter-clockwise seen from above (see :mod:`qjax.allocation`);
* attitude is a unit quaternion (no gimbal lock in the plant); the controller reads ZYX Euler.

Rigid body about O_b (Fossen's form of eq. 3), ``nu = (v, omega)`` in body axes:

    M_RB = [[m I, -m S(r)], [m S(r), I_O]]
    M_RB d(nu)/dt = tau - C_RB(nu) nu,   C_RB(nu) nu = [m (w x v + w x (w x r));
                                                      w x I_O w + m r x (w x v)]

External wrench about O_b (``tau``):

* ``physical`` plant: rotor thrusts at their real positions, rotor drag moments, gravity
  ``m R^T (-g e_z)`` acting at the CoM **with its moment** ``r x m R^T (-g e_z)`` (absent from
  the printed ``g_RB``), and the wind ``-R^T gamma`` (force at O_b, moment);
* ``paper`` plant: the paper's own model: moments ``B_v(r)`` of eq. (6) (``paper`` allocation
  matrix, true ``r``), no gravity moment; same rigid body otherwise.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from qjax import allocation
from qjax._pytree import pytree
from qjax.params import GRAVITY, Vehicle, Wind
from qjax.rotations import cross, matvec, quat_derivative, quat_to_rot, skew

MODELS = ("physical", "paper")


@pytree
class PlantState:
    position: jnp.ndarray  # (3,) m, O_b in the inertial frame
    quat: jnp.ndarray  # (4,) body -> inertial, scalar first
    velocity: jnp.ndarray  # (3,) m/s, velocity of O_b in body axes (nu_1)
    omega: jnp.ndarray  # (3,) rad/s, body angular velocity (nu_2)


def mass_matrix(vehicle: Vehicle):
    """M_RB (6, 6) of eq. (3) about O_b."""
    m, r = vehicle.mass, vehicle.com
    eye = jnp.eye(3, dtype=r.dtype)
    s = skew(r)
    top = jnp.concatenate([m * eye, -m * s], axis=1)
    bottom = jnp.concatenate([m * s, vehicle.inertia], axis=1)
    return jnp.concatenate([top, bottom], axis=0)


def wrench(state: PlantState, u, vehicle: Vehicle, wind: Wind, model: str, rot=None):
    """External force and moment about O_b in body axes, ``(force (3,), moment (3,))``."""
    rot = quat_to_rot(state.quat) if rot is None else rot
    b, d, l, m = vehicle.thrust_coeff, vehicle.drag_coeff, vehicle.arm_length, vehicle.mass
    zero = jnp.zeros_like(m)
    thrust = b * (u[0] + u[1] + u[2] + u[3])
    # R^T v is the row-sum against columns: (R^T v)_j = sum_i R_ij v_i
    down_b = -rot[2]  # R^T (-e_z): gravity direction in body axes
    wind_f = -jnp.sum(rot * wind.force[:, None], axis=0)
    wind_m = -jnp.sum(rot * wind.moment[:, None], axis=0)
    gravity_f = m * GRAVITY * down_b
    force = jnp.stack([zero, zero, thrust]) + gravity_f + wind_f
    yaw = d * (-u[0] + u[1] - u[2] + u[3])
    if model == "physical":
        rotor_m = jnp.stack([b * l * (u[1] - u[3]), b * l * (u[2] - u[0]), yaw])
        moment = rotor_m + cross(vehicle.com, gravity_f) + wind_m
    elif model == "paper":
        bv = allocation.matrix("paper", vehicle.com, b, d, l)
        moment = matvec(bv[1:], u) + wind_m
    else:
        raise ValueError(f"sim.plant: unknown model {model!r}; allowed: {', '.join(MODELS)}")
    return force, moment


def rigid_body_derivative(state: PlantState, force, moment, vehicle: Vehicle, m_inv):
    """Kinematics and eq. (3) for a given external wrench about O_b (body axes)."""
    rot = quat_to_rot(state.quat)
    v, w, r, m = state.velocity, state.omega, vehicle.com, vehicle.mass
    bias_f = m * (cross(w, v) + cross(w, cross(w, r)))
    bias_m = cross(w, matvec(vehicle.inertia, w)) + m * cross(r, cross(w, v))
    acc = matvec(m_inv, jnp.concatenate([force - bias_f, moment - bias_m]))
    return PlantState(
        position=matvec(rot, v),
        quat=quat_derivative(state.quat, w),
        velocity=acc[:3],
        omega=acc[3:],
    )


def derivative(state: PlantState, u, vehicle: Vehicle, wind: Wind, m_inv, model: str):
    """Time derivative of the plant state for a held rotor command ``u`` (w^2, (4,))."""
    force, moment = wrench(state, u, vehicle, wind, model)
    return rigid_body_derivative(state, force, moment, vehicle, m_inv)


def _axpy(a, x, y):
    return jax.tree.map(lambda xi, yi: yi + a * xi, x, y)


def rk4(f, state: PlantState, dt, substeps: int = 1, comp=None):
    """Advance ``state`` by ``dt`` with ``substeps`` classical RK4 steps of ``f(state)``, then
    renormalise the quaternion (an O(h^5) projection, so the order is kept).

    ``comp`` (3,) is a Kahan compensation for the position: near a set-point a float32
    position of ~1 m stops moving once ``v dt`` is under half an ulp (6e-8 m), which would
    freeze the closed loop at a fake equilibrium ~1e-5 m away. Returns ``(state, comp)``.
    """
    h = dt / substeps
    comp = jnp.zeros_like(state.position) if comp is None else comp
    for _ in range(substeps):
        k1 = f(state)
        k2 = f(_axpy(0.5 * h, k1, state))
        k3 = f(_axpy(0.5 * h, k2, state))
        k4 = f(_axpy(h, k3, state))
        incr = jax.tree.map(lambda a, b_, c, e: (a + 2 * b_ + 2 * c + e) * (h / 6), k1, k2, k3, k4)
        y = incr.position - comp
        pos = state.position + y
        comp = (pos - state.position) - y
        state = PlantState(
            pos, state.quat + incr.quat, state.velocity + incr.velocity, state.omega + incr.omega
        )
    q = state.quat
    state = PlantState(state.position, q / jnp.sqrt(jnp.sum(q * q)), state.velocity, state.omega)
    return state, comp


def rk4_step(state: PlantState, u, vehicle, wind, m_inv, model: str, dt, substeps: int = 1, comp=None):
    """One control period of the plant under a zero-order-hold rotor command (see :func:`rk4`)."""
    return rk4(lambda s: derivative(s, u, vehicle, wind, m_inv, model), state, dt, substeps, comp)


def energy(state: PlantState, vehicle: Vehicle):
    """Kinetic energy 0.5 nu^T M_RB nu (J)."""
    nu = jnp.concatenate([state.velocity, state.omega])
    return 0.5 * jnp.sum(nu * matvec(mass_matrix(vehicle), nu))


def momentum(state: PlantState, vehicle: Vehicle):
    """Linear momentum and angular momentum about the inertial origin, inertial axes."""
    rot = quat_to_rot(state.quat)
    v, w, r, m = state.velocity, state.omega, vehicle.com, vehicle.mass
    p_b = m * (v + cross(w, r))
    h_o = matvec(vehicle.inertia, w) + m * cross(r, v)  # about O_b, body axes
    p_i = matvec(rot, p_b)
    h_i = matvec(rot, h_o) + cross(state.position, p_i)
    return p_i, h_i
