"""6-DOF quadrotor plant: eq. (3) about the geometric centre O_b, with a centre-of-mass offset.

Frames and signs (the one convention of qjax; the paper mixes several):

* inertial frame: earth-fixed, **z up**. The paper's ``g_RB = [m R^T g^I; 0]`` with
  ``g^I = [0 0 9.81]`` sits on the left-hand side of eq. (3), so gravity acts along -z: this is
  what makes the altitude law (11)-(12) stabilise with positive gains (gamma_z_hat -> +m g);
* body frame at O_b (intersection of the rotor arms), **z_b up along the thrust**, x_b towards
  rotor 1, rotors counter-clockwise seen from above (see :mod:`qjax.allocation`);
* attitude is a unit quaternion (no gimbal lock in the plant); the controller reads ZYX Euler.

Rigid body about O_b (Fossen's form of eq. 3), ``nu = (v, w)`` in body axes:

    M_RB = [[m I, -m S(r)], [m S(r), I_O]]
    M_RB d(nu)/dt = tau - C_RB(nu) nu,   C_RB(nu) nu = [m (w x v + w x (w x r));
                                                      w x I_O w + m r x (w x v)]

``M_RB`` is inverted by block elimination: ``dw/dt = I_C^-1 (M - r x F)`` and
``dv/dt = F / m + r x dw/dt``, where ``I_C = I_O - m (|r|^2 I - r r^T)`` is the inertia about
the CoM (parallel-axis theorem), inverted once per rollout.

External wrench about O_b (``tau``):

* ``physical`` plant: rotor thrusts at their real positions, rotor drag moments, gravity
  ``m R^T (-g e_z)`` acting at the CoM **with its moment** ``r x m R^T (-g e_z)`` (absent from
  the printed ``g_RB``), and the wind ``-R^T gamma`` (force at O_b, moment);
* ``paper`` plant: the paper's own model: moments ``B_v(r)`` of eq. (6) (``paper`` allocation
  matrix, true ``r``), no gravity moment; same rigid body otherwise.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from qjax.sim.params import GRAVITY, Vehicle, Wind
from qjax.sim.rotations import M3, V3, Quat, quat_derivative, quat_normalize, quat_to_rot
from qjax.sim.scenarios import drag_force

MODELS = ("physical", "paper")


class PlantState(NamedTuple):
    position: V3  # m, O_b in the inertial frame
    quat: Quat  # body -> inertial, scalar first
    velocity: V3  # m/s, velocity of O_b in body axes (nu_1)
    omega: V3  # rad/s, body angular velocity (nu_2)


class Body(NamedTuple):
    """Per-rollout constants of the vehicle in scalar form (built once, outside the scan)."""

    mass: Any
    inertia: M3  # I_O, about O_b
    inertia_com_inv: M3  # I_C^-1, about the CoM
    com: V3
    b: Any
    d: Any
    l: Any  # noqa: E741
    u_max: Any
    rotors: tuple | None = None  # ((x_i), (y_i), (spin_i)) of the four rotors, m (SimConfig.rotors = "general")
    aero: tuple | None = None  # (k_d, k_z, k_h, k_flap, c_D (V3)) (SimConfig.rotor_aero)


class Disturbance(NamedTuple):
    force: V3  # gamma_F, inertial (the air pushes with -force)
    moment: V3
    air: V3 | None = None  # inertial air velocity held over the period (None: no drag model)
    drag_linear: V3 | None = None  # body-axis K_lin
    drag_quadratic: V3 | None = None  # body-axis K_quad


def body(vehicle: Vehicle, rotors: str = "plus", aero: bool = False) -> Body:
    m, r = vehicle.mass, vehicle.com
    i_c = vehicle.inertia - m * (jnp.dot(r, r) * jnp.eye(3, dtype=r.dtype) - jnp.outer(r, r))
    geometry = None
    if rotors == "general":
        pos = vehicle.rotor_dir * vehicle.arm_length
        geometry = (tuple(pos[i, 0] for i in range(4)), tuple(pos[i, 1] for i in range(4)), tuple(vehicle.rotor_spin[i] for i in range(4)))
    coeffs = None
    if aero:
        v = vehicle
        coeffs = (v.rotor_drag, v.induced_inflow, v.translational_lift, v.flapping, V3.of(v.parasitic_drag))
    return Body(
        rotors=geometry,
        aero=coeffs,
        mass=m,
        inertia=M3.of(vehicle.inertia),
        inertia_com_inv=M3.of(jnp.linalg.inv(i_c)),
        com=V3.of(r),
        b=vehicle.thrust_coeff,
        d=vehicle.drag_coeff,
        l=vehicle.arm_length,
        u_max=vehicle.max_rotor_speed_sq,
    )


def disturbance(wind: Wind) -> Disturbance:
    return Disturbance(V3.of(wind.force), V3.of(wind.moment))


def mass_matrix(vehicle: Vehicle):
    """M_RB (6, 6) of eq. (3) about O_b, as an array (for checks; the plant never inverts it)."""
    m, r = vehicle.mass, vehicle.com
    s = jnp.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]], dtype=r.dtype)
    top = jnp.concatenate([m * jnp.eye(3, dtype=r.dtype), -m * s], axis=1)
    return jnp.concatenate([top, jnp.concatenate([m * s, vehicle.inertia], axis=1)], axis=0)


def wrench(state: PlantState, u, bd: Body, dist: Disturbance, model: str, rot: M3 | None = None):
    """External force and moment about O_b in body axes, ``(V3, V3)``; ``u = (u1..u4) = w^2``."""
    rot = quat_to_rot(state.quat) if rot is None else rot
    gravity_f = rot.r2 * (-bd.mass * GRAVITY)  # R^T (-m g e_z): the third row of R
    airspeed = state.velocity if dist.air is None else state.velocity - rot.tmul(dist.air)  # of O_b, body axes
    if bd.rotors is not None:
        if model != "physical":
            raise ValueError("sim.plant: the general rotor geometry has only the physical model")
        f_r, m_r = rotor_wrench(u, state.omega, airspeed, bd)
        force, moment = f_r + gravity_f - rot.tmul(dist.force), m_r + bd.com.cross(gravity_f)
        if dist.air is not None:
            force = force + drag_force(airspeed, dist.drag_linear, dist.drag_quadratic)
        return force, moment - rot.tmul(dist.moment)
    u1, u2, u3, u4 = u
    zero = jnp.zeros_like(bd.mass)
    force = V3(zero, zero, bd.b * (u1 + u2 + u3 + u4)) + gravity_f - rot.tmul(dist.force)
    if dist.air is not None:  # drag on the air-relative velocity of O_b (see qjax.sim.scenarios)
        force = force + drag_force(airspeed, dist.drag_linear, dist.drag_quadratic)
    yaw = bd.d * (u2 + u4 - u1 - u3)
    if model == "physical":
        bl = bd.b * bd.l
        moment = V3(bl * (u2 - u4), bl * (u3 - u1), yaw) + bd.com.cross(gravity_f)
    elif model == "paper":
        rx, ry = bd.com.x, bd.com.y
        moment = V3(
            bd.b * ((bd.l - ry) * u2 - (bd.l + ry) * u4),
            bd.b * ((bd.l + rx) * u3 - (bd.l - rx) * u1),
            yaw,
        )
    else:
        raise ValueError(f"sim.plant: unknown model {model!r}; allowed: {', '.join(MODELS)}")
    return force, moment - rot.tmul(dist.moment)


def _speed(u):
    """``w = sqrt(u)`` with a finite derivative at a stopped rotor (where the aerodynamic terms,
    linear in w, vanish)."""
    on = u > 0
    return jnp.where(on, jnp.sqrt(jnp.where(on, u, 1.0)), 0.0)


def rotor_wrench(u, omega: V3, airspeed: V3, bd: Body) -> tuple[V3, V3]:
    """Force and moment about O_b (body axes) of four rotors at ``bd.rotors`` with commands
    ``u = w^2``: thrust ``b u`` along z_b, drag moments ``spin d u``, and with ``bd.aero`` RotorPy's
    rotor aerodynamics on each hub's air-relative velocity ``v_i = airspeed + omega x p_i``
    (H-force, induced inflow, translational lift, flapping moment) and the parasitic drag at the CoM."""
    xs, ys, spins = bd.rotors
    zero = jnp.zeros_like(bd.mass)
    force, moment = V3(zero, zero, zero), V3(zero, zero, zero)
    for x, y, s, ui in zip(xs, ys, spins, u):
        fz, fx, fy, mflap = bd.b * ui, zero, zero, V3(zero, zero, zero)
        if bd.aero is not None:
            k_d, k_z, k_h, k_flap, _ = bd.aero
            v = airspeed + omega.cross(V3(x, y, zero))
            w = _speed(ui)
            fx, fy, fz = -w * k_d * v.x, -w * k_d * v.y, fz + k_h * (v.x * v.x + v.y * v.y) - w * k_z * v.z
            mflap = V3(v.y, -v.x, zero) * (-k_flap * w)  # -k_flap w (v x e_z)
        force = force + V3(fx, fy, fz)
        moment = moment + V3(y * fz, -x * fz, x * fy - y * fx + s * bd.d * ui) + mflap
    if bd.aero is not None:
        c_d = bd.aero[4]
        v_c = airspeed + omega.cross(bd.com)
        speed = jnp.sqrt(v_c.dot(v_c))
        drag = V3(c_d.x * v_c.x, c_d.y * v_c.y, c_d.z * v_c.z) * -speed
        force, moment = force + drag, moment + bd.com.cross(drag)
    return force, moment


def rigid_body_derivative(state: PlantState, force: V3, moment: V3, bd: Body, rot: M3 | None = None, gate=None):
    """Kinematics and eq. (3) for a given external wrench about O_b (body axes); with a
    ``gate`` (see :func:`held`) the net wrench and the angular acceleration are computed once."""
    rot = quat_to_rot(state.quat) if rot is None else rot
    v, w, r, m = state.velocity, state.omega, bd.com, bd.mass

    def net(force, moment, v, w):
        f = force - (w.cross(v) + w.cross(w.cross(r))) * m
        return f, moment - w.cross(bd.inertia @ w) - r.cross(w.cross(v)) * m

    f, mo = held(gate, net, force, moment, v, w)
    dw = held(gate, lambda f, mo: bd.inertia_com_inv @ (mo - r.cross(f)), f, mo)
    dv = f * (1.0 / m) + r.cross(dw)
    return PlantState(rot @ v, quat_derivative(state.quat, w), dv, dw)


class Gate(NamedTuple):
    """Where :func:`held` keeps values: ``on``, an unbatched traced True that XLA cannot fold;
    with ``adjoint`` the values' cotangents are computed once too (reverse mode only)."""

    on: Any
    adjoint: bool = False


def held(gate, fn, *args):
    """``fn(*args)``, computed once and kept: behind a conditional on ``gate`` (a :class:`Gate`,
    or its ``on`` alone; ``None``: plainly). XLA's CPU backend makes one loop per output and
    fuses every producer into each consumer's loop, so a value that 13 outputs share (the
    rotation, the wrench, the angular acceleration) is otherwise computed again in each of them;
    a conditional's results are buffers, computed once. (``optimization_barrier`` does not do
    this: CPU XLA drops it before fusion.) The false branch, never taken, gives zeros.

    With ``gate.adjoint`` the reverse pass does the same for the cotangents: it recomputes
    ``fn`` and pulls the cotangent back inside one conditional, instead of the residuals
    JAX's own transpose of the conditional keeps (whose consumers XLA fuses the same way). This
    is a ``custom_vjp``, so ``jax.jvp`` cannot pass through it; forward mode needs ``adjoint``
    off (``SimConfig.held_adjoint``)."""
    if gate is None:
        return fn(*args)
    gate = gate if isinstance(gate, Gate) else Gate(gate)
    explicit, consts = _closure_free(fn, *args)
    if not gate.adjoint:
        return _gated(gate.on, explicit, consts, args)
    return _held_adjoint(explicit, gate.on, consts, args)


def _closure_free(fn, *args):
    """``fn`` as a function of ``(consts, args)``, with all it closes over in ``consts``: a
    ``custom_vjp``'s backward pass runs outside the transformations its forward pass ran under,
    so no tracer may stay closed over (``jax.closure_convert`` keeps those it cannot see perturbed).
    ``fn`` is traced once here; the conditionals below re-bind its jaxpr, which is cheaper."""
    return _explicit(*jax.make_jaxpr(fn, return_shape=True)(*args))


def _explicit(closed, shape):
    tree = jax.tree.structure(shape)
    run = lambda consts, *args: jax.tree.unflatten(tree, jax.core.eval_jaxpr(closed.jaxpr, consts, *jax.tree.leaves(args)))  # noqa: E731
    run.shape = shape
    return run, tuple(closed.consts)


def _zeros(shape):
    """Zeros of ``shape`` (a tree of ``ShapeDtypeStruct``); None where one is weakly typed or
    float0, which only an evaluation gives exactly."""
    leaves = jax.tree.leaves(shape)
    if any(s.weak_type or s.dtype == jax.dtypes.float0 for s in leaves):
        return None
    return lambda *_: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shape)


def _gated(on, explicit, *args):
    """``explicit(*args)`` (from :func:`_explicit`) behind a conditional on ``on``. The false
    branch, never taken, gives zeros of its output's shape without tracing it again."""
    zeros = _zeros(explicit.shape) or (lambda *a: jax.tree.map(jnp.zeros_like, explicit(*a)))
    return jax.lax.cond(on, explicit, zeros, *args)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _held_adjoint(explicit, on, consts, args):
    return _gated(on, explicit, consts, args)


def _held_adjoint_fwd(explicit, on, consts, args):
    return _held_adjoint(explicit, on, consts, args), (on, consts, args)


def _held_adjoint_bwd(explicit, res, ct):
    on, consts, args = res
    pull, pull_consts = _closure_free(lambda ct, c, a: jax.vjp(explicit, c, a)[1](ct), ct, consts, args)
    return (None, *_gated(on, pull, pull_consts, ct, consts, args))


_held_adjoint.defvjp(_held_adjoint_fwd, _held_adjoint_bwd)


def derivative(state: PlantState, u, bd: Body, dist: Disturbance, model: str, gate=None):
    """Time derivative of the plant state for a held rotor command ``u`` (w^2); with a ``gate``
    (see :func:`held`) the rotation, the wrench and the rigid-body terms are each computed once."""
    rot = held(gate, quat_to_rot, state.quat)
    force, moment = held(gate, lambda s, rot: wrench(s, u, bd, dist, model, rot), state, rot)
    return rigid_body_derivative(state, force, moment, bd, rot, gate)


def _axpy(a, x, y):
    return jax.tree.map(lambda xi, yi: yi + a * xi, x, y)


_RK4_OFFSET = (0.0, 0.5, 0.5, 1.0)
_RK4_WEIGHT = (1 / 6, 2 / 6, 2 / 6, 1 / 6)


def rk4(f, state: PlantState, dt, substeps: int = 1, comp: V3 | None = None):
    """Advance ``state`` by ``dt`` with ``substeps`` classical RK4 steps of ``f(state)``, then
    renormalise the quaternion (an O(h^5) projection, so the order is kept).

    The four stages run as a ``lax.scan`` of length 4 on purpose: the loop boundary makes XLA
    materialise each stage. Written straight, XLA's CPU fusion copies the whole chain
    (controller -> k1 -> ... -> k4) into each of the state's 13 consumers and computes it 13
    times over (4-5x slower, measured); CPU XLA drops ``optimization_barrier`` before fusion.
    Within a stage, ``f(state, gate)`` gets ``gate = offset >= 0`` (the scan's coefficient: true,
    unbatched and unknown to XLA) for :func:`held`.

    ``comp`` is a Kahan compensation for the position: near a set-point a float32 position of
    ~1 m stops moving once ``v dt`` is under half an ulp (6e-8 m), which would freeze the
    closed loop at a fake equilibrium ~1e-5 m away. Returns ``(state, comp)``.
    """
    h = dt / substeps
    if comp is None:
        comp = jax.tree.map(jnp.zeros_like, state.position)
    dtype = state.position.x.dtype
    coeffs = (jnp.asarray(_RK4_OFFSET, dtype) * h, jnp.asarray(_RK4_WEIGHT, dtype) * h)
    for _ in range(substeps):

        def stage(c, coef, s0=state):
            k_prev, acc = c
            offset, weight = coef
            k = f(_axpy(offset, k_prev, s0), offset >= 0)
            return (k, _axpy(weight, k, acc)), None

        zero = jax.tree.map(jnp.zeros_like, state)
        _, incr = jax.lax.scan(stage, (zero, zero), coeffs)[0]
        y = incr.position - comp
        pos = state.position + y
        comp = (pos - state.position) - y
        rest = jax.tree.map(jnp.add, (state.quat, state.velocity, state.omega), (incr.quat, incr.velocity, incr.omega))
        state = PlantState(pos, *rest)
    return state._replace(quat=quat_normalize(state.quat)), comp


def rk4_step(state: PlantState, u, bd: Body, dist: Disturbance, model: str, dt, substeps: int = 1, comp=None, held_values: bool = True,
             adjoint: bool = False):
    """One control period of the plant under a zero-order-hold rotor command (see :func:`rk4`;
    ``held_values``: the stage's shared values computed once, ``adjoint``: their cotangents
    too, see :func:`held`)."""
    return rk4(lambda s, on: derivative(s, u, bd, dist, model, Gate(on, adjoint) if held_values else None), state, dt, substeps, comp)


def energy(state: PlantState, bd: Body):
    """Kinetic energy 0.5 nu^T M_RB nu (J)."""
    v, w, r, m = state.velocity, state.omega, bd.com, bd.mass
    return 0.5 * (m * v.dot(v) + 2 * m * w.dot(r.cross(v)) + w.dot(bd.inertia @ w))


def momentum(state: PlantState, bd: Body):
    """Linear momentum and angular momentum about the inertial origin, inertial axes (V3)."""
    rot = quat_to_rot(state.quat)
    v, w, r, m = state.velocity, state.omega, bd.com, bd.mass
    p_i = rot @ ((v + w.cross(r)) * m)
    h_o = bd.inertia @ w + r.cross(v) * m  # about O_b, body axes
    return p_i, rot @ h_o + state.position.cross(p_i)
