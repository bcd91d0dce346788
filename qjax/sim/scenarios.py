"""Perturbations outside the paper's assumptions, as pure functions of the params and a key.

Each one is switched on by a static field of :class:`qjax.rollout.SimConfig`; switched off
it is not traced at all, so it costs nothing and changes nothing.

**Air and drag.** The air moves with an inertial velocity ``v_air(t) = mean + step + gust +
turbulence``. The air-relative velocity of O_b in body axes is ``v_rel = v_b - R^T v_air``
and the drag force (at O_b, body axes) is ``-K_lin * v_rel - K_quad * |v_rel| v_rel``
(diagonal ``K``, N s/m and N s^2/m^2). The force now depends on how the vehicle moves.

**Dryden turbulence** (MIL-F-8785C / MIL-HDBK-1797, low altitude). One-sided PSDs in
``omega`` (rad/s), each integrating to ``sigma^2``::

    Phi_u(w) = sigma_u^2 (2 L_u / (pi V)) / (1 + (L_u w / V)^2)
    Phi_v(w) = sigma_v^2 (L_v / (pi V)) (1 + 3 (L_v w / V)^2) / (1 + (L_v w / V)^2)^2

and ``Phi_w`` like ``Phi_v`` with ``L_w, sigma_w``. They are the outputs of the shaping filters
``H_u(s) = sigma_u sqrt(2 L_u / (pi V)) / (1 + T_u s)`` and ``H_v(s) = sigma_v sqrt(L_v /
(pi V)) (1 + sqrt(3) T_v s) / (1 + T_v s)^2`` (``T = L / V``) driven by white noise of
two-sided intensity ``pi`` (so ``Phi = |H|^2``, one-sided). Each filter is written in state
space ``dx = A x dt + B dW``, ``y = C x``, and discretised *exactly* at the control period:
``x_{k+1} = e^{A T} x_k + w_k``, ``w_k ~ N(0, Q_d)``, ``Q_d = int_0^T e^{A s} B B^T e^{A^T s} ds``
(in closed form, :func:`dryden_discrete`). The discrete stationary covariance therefore equals the
continuous one, and ``Var y = sigma^2``. The filter starts in its stationary distribution.
Components: u along the mean wind's horizontal direction (x when there is none), v
horizontal and lateral to it, w vertical. ``V = max(|mean wind|, speed_floor)`` sets the
time scale. Named levels use the spec's low-altitude mapping at altitude ``h`` (ft):
``L_w = h``, ``L_u = L_v = h / (0.177 + 0.000823 h)^1.2``, ``sigma_w = 0.1 W20``,
``sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4`` with ``W20`` = 15, 30, 45 kt for
light, moderate, severe.

**Gust** ("1 - cos"): ``v(t) = peak/2 (1 - cos(2 pi (t - onset) / length)) * direction`` for
``onset <= t <= onset + length``: the peak is reached at ``onset + length / 2``.
**Wind step / ramp**: the mean wind changes by ``step_velocity`` from ``step_time`` on,
linearly over ``step_ramp`` seconds (0: a step).

**Payload**: a point mass ``m_p`` at body position ``r_p`` attaches (or is released) at
``time``. Mass, CoM and the inertia about O_b change at that step (``I_O += m_p (|r_p|^2 1 -
r_p r_p^T)``). A *release* leaves the body state (``v``, ``omega`` of O_b) continuous: the
payload leaves with its own velocity, and the momentum of vehicle plus payload is conserved. An
*attach* is a perfectly inelastic capture: linear and angular momentum of vehicle plus payload
are conserved (the capture's impulses are internal), so with ``nu = (v, omega)`` in body axes
``nu+ = M+^-1 (M nu- + m_p (v_p, r_p x v_p))``, ``M = [[m 1, -m S(r_C)], [m S(r_C), I_O]]`` the
rigid body's generalized mass about O_b, ``M+`` that of vehicle plus payload and ``v_p`` the
payload's velocity: at rest in the inertial frame (``payload.velocity = "rest"``, the default:
``v_p = 0``, and a pick-up from rest scales the CoM velocity by ``m / (m + m_p)``), or already
moving with the vehicle (``"vehicle"``: ``v_p = v + omega x r_p``, and ``nu`` is continuous).

**Sensors**: the controller sees ``y = x + bias + noise`` for the position, the inertial
velocity, the ZYX attitude and the body rates; ``noise ~ N(0, std^2)`` per measurement,
``bias = bias0 + random walk (std per sqrt(s))``; optionally held for ``sensor_period``
control periods (zero-order hold).

**Measurement latency**: the controller at step ``k`` reads the measurement taken at
``k - sensors.delay_steps`` (noise and bias as measured then); before the first measurement
arrives it reads the initial state's. It adds to the command latency (``actuator.delay_steps``).

**Actuators**: first-order motors ``du/dt = (u_c - u) / tau_m`` on ``u = w^2``, integrated
exactly over a period (the plant gets the period's mean ``u``, so the thrust impulse is exact);
a rotor-speed window ``[min, max]``; per-rotor effectiveness from ``fault_time``; and the
``b, d, l`` that the controller assumes, which may differ from the vehicle's.

**Latency**: the command computed at step ``k`` reaches the motors at ``k + delay_steps``,
through a shift register in the carry (length ``SimConfig.max_delay``; before the first
command arrives the motors hold the hover command of the controller's initial estimate).

**Randomness** is counter-based. A rollout's key is a ``jax.random`` key derived from ``(seed,
sample)`` (leaves of the params): ``fold_in(fold_in(key(seed), sample), stream)``, once,
before the scan. Normal ``j`` of step ``k`` is then a pure function of (key, k, j): word
``j mod 2`` of the Box-Muller pair of the Threefry-2x32 hash of the counter ``(k, j // 2)``
under that key (:func:`normals`), computed without XLA's ``log``, ``sin`` and ``cos``
(:mod:`qjax.sim.exact`). With the sweep's floor of rows per device, chunks, devices and replay
cannot change a rollout's bits, and gradients flow with the key held fixed (the noise is an
integer function of the key, so it carries no gradient).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from qjax.sim import exact
from qjax.sim.params import Params
from qjax.sim.rotations import V3

KNOT = 0.514444  # m/s
FOOT = 0.3048  # m
W20_KNOTS = {"light": 15.0, "moderate": 30.0, "severe": 45.0}
STREAM_TURBULENCE, STREAM_SENSORS = 1, 2


def dryden_level(level: str, altitude_m: float = 6.0) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """``(sigma_uvw, L_uvw)`` in m/s and m of a named level at a low altitude (< 1000 ft)."""
    h = altitude_m / FOOT
    k = 0.177 + 0.000823 * h
    sigma_w = 0.1 * W20_KNOTS[level] * KNOT
    sigma_uv = sigma_w / k**0.4
    l_uv = h / k**1.2 * FOOT
    return (sigma_uv, sigma_uv, sigma_w), (l_uv, l_uv, altitude_m)


# ----------------------------------------------------------------------------- Dryden filters


def dryden_filters(sigma, length, speed):
    """Continuous ``(A, B, C)`` of the u (first-order) and v, w (second-order) shaping filters,
    padded to 2 states each: ``A (3, 2, 2)``, ``B (3, 2)``, ``C (3, 2)``, for white noise of unit
    intensity (``E[dW dW] = dt``)."""
    t = length / speed  # (3,)
    dt = sigma.dtype
    zero = jnp.zeros((), dt)
    # u: dx = -x / T dt + dW / T ... y = g x with |H|^2 = Phi_u / pi-normalisation folded into g
    g_u = sigma[0] * jnp.sqrt(2 * length[0] / (math.pi * speed)) * jnp.sqrt(math.pi)
    a_u = jnp.array([[-1.0, 0.0], [0.0, -1.0]], dt) / t[0]
    b_u = jnp.stack([1.0 / t[0], zero])
    c_u = jnp.stack([g_u, zero])

    def second(i):
        # H(s) = g (1 + sqrt3 T s) / (1 + T s)^2 = g (1/T^2 + sqrt3 s / T) / (s^2 + 2 s / T + 1/T^2)
        g = sigma[i] * jnp.sqrt(length[i] / (math.pi * speed)) * jnp.sqrt(math.pi)
        ti = t[i]
        a = jnp.stack([jnp.stack([zero, jnp.ones((), dt)]), jnp.stack([-1.0 / ti**2, -2.0 / ti])])
        b = jnp.stack([zero, jnp.ones((), dt)])  # controllable canonical form
        c = g * jnp.stack([1.0 / ti**2, math.sqrt(3.0) / ti])
        return a, b, c

    (a_v, b_v, c_v), (a_w, b_w, c_w) = second(1), second(2)
    return jnp.stack([a_u, a_v, a_w]), jnp.stack([b_u, b_v, b_w]), jnp.stack([c_u, c_v, c_w])


class Dryden(NamedTuple):
    """The three discretised filters in scalar form (every entry a per-rollout scalar, so a
    vmapped step stays elementwise): per component ``(a11, a12, a21, a22)`` of ``e^{A T}``,
    ``(l11, l21, l22)`` of the Cholesky factor of ``Q_d``, ``(c1, c2)``, and the stationary
    factors ``(p11, p21, p22)`` for the initial state."""

    ad: tuple
    chol: tuple
    c: tuple
    p0: tuple
    heading_c: Any  # cos, sin of the mean wind's horizontal direction (the u axis)
    heading_s: Any


def _chol2(q):
    """Cholesky factor ``(l11, l21, l22)`` of a (possibly singular) PSD 2x2 matrix (nested
    tuples or an array), NaN-free."""
    l11 = jnp.sqrt(jnp.maximum(q[0][0], 0.0))
    l21 = jnp.where(l11 > 0, q[1][0] / jnp.where(l11 > 0, l11, 1.0), 0.0)
    l22 = jnp.sqrt(jnp.maximum(q[1][1] - l21 * l21, 0.0))
    return l11, l21, l22


def _gamma_p(k: int, a):
    """The regularised lower incomplete gamma ``P(k + 1, a) = 1 - e^{-a} sum_{j <= k} a^j / j!``
    for ``a >= 0``, without cancellation: for ``a < 1`` as the tail ``e^{-a} sum_{j > k} a^j / j!``
    (float32: 12 terms, float64: 20; the first omitted one is below the rounding). The tail runs
    on ``min(a, 1)``, so a large ``a`` (a filter much faster than the control period) gives
    finite values and gradients in the branch that is not taken."""
    terms = 20 if jnp.dtype(a.dtype).itemsize == 8 else 12
    small = jnp.minimum(a, 1.0)
    tail, term = jnp.zeros_like(a), jnp.ones_like(a)
    for j in range(k + 1 + terms):
        if j > k:
            tail = tail + term
        term = term * small / (j + 1)
    head, term = jnp.zeros_like(a), jnp.ones_like(a)
    for j in range(k + 1):
        head, term = head + term, term * a / (j + 1)
    return jnp.where(a < 1, exact.exp(-small) * tail, 1 - exact.exp(-a) * head)


def dryden_discrete(t, h):
    """Exact discretisation over ``h`` of the shaping filters of :func:`dryden_filters` with time
    constant ``t``, in closed form: ``(Ad, Qd)`` of the first-order u filter and of the
    second-order (v, w) one, as 2x2 nested tuples.

    u: ``e^{A h} = e^{-h/T} I``, ``Qd_11 = P(1, 2h/T) / (2T)``. v, w: ``A`` has the double
    eigenvalue ``-1/T`` and ``(A + I/T)^2 = 0``, so ``e^{A s} = e^{-s/T} (I + s (A + I/T))`` and
    ``e^{A s} B = e^{-s/T} (s, 1 - s/T)``; then ``Qd = int_0^h e^{A s} B B^T e^{A^T s} ds`` is made of
    ``J_k = int_0^h s^k e^{-2s/T} ds = k! (T/2)^{k+1} P(k + 1, 2h/T)``: ``Qd_11 = J_2``, ``Qd_12 =
    J_1 - J_2 / T``, ``Qd_22 = J_0 - 2 J_1 / T + J_2 / T^2``. Tested equal to Van Loan's matrix
    exponential, which it replaces: a batched 4x4 ``expm`` per rollout measured about a tenth
    of a 2 s all-on rollout, and it overflows once ``h / T`` is large."""
    a = 2 * h / t
    e = exact.exp(-h / t)
    zero = jnp.zeros_like(e)
    first = ((e, zero), (zero, e)), ((_gamma_p(0, a) / (2 * t), zero), (zero, zero))
    j0, j1, j2 = (math.factorial(k) * (t / 2) ** (k + 1) * _gamma_p(k, a) for k in range(3))
    q12 = j1 - j2 / t
    second = (
        ((e * (1 + h / t), e * h), (-e * h / t**2, e * (1 - h / t))),
        ((j2, q12), (q12, j0 - 2 * j1 / t + j2 / t**2)),
    )
    return first, second


def dryden(p: Params, dt: float) -> Dryden:
    tu = p.wind.turbulence
    mean = p.wind.air_velocity
    speed = jnp.maximum(jnp.linalg.norm(mean), tu.speed_floor)
    sigma = tu.sigma * tu.intensity
    _, _, c = dryden_filters(sigma, tu.length, speed)
    ad, chol, cc, p0 = [], [], [], []
    for k in range(3):
        t = tu.length[k] / speed
        (adk, qdk) = dryden_discrete(t, jnp.asarray(dt, t.dtype))[0 if k == 0 else 1]
        ad.append((adk[0][0], adk[0][1], adk[1][0], adk[1][1]))
        chol.append(_chol2(qdk))
        cc.append((c[k, 0], c[k, 1]))
        # the stationary covariance (h -> infinity above): u diag(1 / (2T), 0), v and w diag(T^3 / 4, T / 4)
        zero = jnp.zeros_like(t)
        p0.append((jnp.sqrt(1 / (2 * t)), zero, zero) if k == 0 else (jnp.sqrt(t**3 / 4), zero, jnp.sqrt(t / 4)))
    horiz = jnp.hypot(mean[0], mean[1])
    safe = jnp.where(horiz > 0, horiz, 1.0)
    return Dryden(tuple(ad), tuple(chol), tuple(cc), tuple(p0), jnp.where(horiz > 0, mean[0] / safe, 1.0), jnp.where(horiz > 0, mean[1] / safe, 0.0))


def dryden_init(dr: Dryden, key) -> tuple:
    """Filter states (6 scalars) drawn from the stationary distribution."""
    e = normals(key, jnp.uint32(2**32 - 1), 6, dr.c[0][0].dtype)
    x = []
    for k in range(3):
        l11, l21, l22 = dr.p0[k]
        x += [l11 * e[2 * k], l21 * e[2 * k] + l22 * e[2 * k + 1]]
    return tuple(x)


DRYDEN_NORMALS = 5  # per step: one for the first-order u filter, two each for v and w


def dryden_step(dr: Dryden, x: tuple, e: tuple) -> tuple[tuple, tuple]:
    """One exact step of the three filters driven by ``e`` (:data:`DRYDEN_NORMALS` normals):
    ``(x_next, (u, v, w) output of x)``."""
    e = (e[0], e[0] * 0, *e[1:])  # u's second state is padding (its noise factors are 0)
    nxt, y = [], []
    for k in range(3):
        x1, x2 = x[2 * k], x[2 * k + 1]
        a11, a12, a21, a22 = dr.ad[k]
        l11, l21, l22 = dr.chol[k]
        c1, c2 = dr.c[k]
        y.append(c1 * x1 + c2 * x2)
        nxt += [a11 * x1 + a12 * x2 + l11 * e[2 * k], a21 * x1 + a22 * x2 + l21 * e[2 * k] + l22 * e[2 * k + 1]]
    return tuple(nxt), tuple(y)


def turbulence_inertial(dr: Dryden, y) -> V3:
    """(u, v, w) of the filters in inertial axes: u along the mean wind's heading."""
    return V3(dr.heading_c * y[0] - dr.heading_s * y[1], dr.heading_s * y[0] + dr.heading_c * y[1], y[2])


# ----------------------------------------------------------------------------- gusts, steps


class AirModel(NamedTuple):
    """Per-rollout constants of the air-velocity model, in scalar form."""

    mean: V3
    step: V3
    step_time: Any
    step_ramp: Any
    gust_onset: Any
    gust_length: Any
    gust_peak: Any
    gust_dir: V3


def air_model(p: Params) -> AirModel:
    w, g = p.wind, p.wind.gust
    d = g.direction / jnp.maximum(jnp.linalg.norm(g.direction), 1e-12)
    return AirModel(V3.of(w.air_velocity), V3.of(w.step_velocity), w.step_time, w.step_ramp, g.onset, g.length, g.peak, V3.of(d))


def gust_of(am: AirModel, t) -> V3:
    tau = (t - am.gust_onset) / am.gust_length
    inside = (tau >= 0) & (tau <= 1)
    mag = jnp.where(inside, 0.5 * am.gust_peak * (1 - exact.sincos_turns(jnp.clip(tau, 0.0, 1.0))[1]), 0.0)
    return am.gust_dir * mag


def mean_of(am: AirModel, t) -> V3:
    """Mean air velocity with its step / ramp."""
    safe = jnp.where(am.step_ramp > 0, am.step_ramp, 1.0)
    ramp = jnp.where(am.step_ramp > 0, jnp.clip((t - am.step_time) / safe, 0.0, 1.0), (t >= am.step_time).astype(t.dtype))
    return am.mean + am.step * ramp


def gust_velocity(p: Params, t) -> V3:
    return gust_of(air_model(p), t)


def mean_wind(p: Params, t) -> V3:
    return mean_of(air_model(p), t)


def drag_force(v_rel: V3, k_lin: V3, k_quad: V3 | None) -> V3:
    """Drag at O_b in body axes for the air-relative body velocity ``v_rel`` (``k_quad`` None:
    no quadratic term, and no norm to compute)."""
    if k_quad is None:
        return V3(-k_lin.x * v_rel.x, -k_lin.y * v_rel.y, -k_lin.z * v_rel.z)
    speed = v_rel.norm()
    return V3(
        -(k_lin.x + k_quad.x * speed) * v_rel.x,
        -(k_lin.y + k_quad.y * speed) * v_rel.y,
        -(k_lin.z + k_quad.z * speed) * v_rel.z,
    )


# ----------------------------------------------------------------------------- payload


def with_payload(vehicle, payload):
    """The vehicle with the point mass rigidly attached (mass, CoM, inertia about O_b)."""
    import dataclasses

    m, mp, r, rp = vehicle.mass, payload.mass, vehicle.com, payload.position
    total = m + mp
    eye = jnp.eye(3, dtype=r.dtype)
    inertia = vehicle.inertia + mp * (jnp.dot(rp, rp) * eye - jnp.outer(rp, rp))
    return dataclasses.replace(vehicle, mass=total, com=(m * r + mp * rp) / total, inertia=inertia)


def generalized_mass(mass, com, inertia):
    """The rigid body's 6x6 generalized mass about O_b, ``[[m 1, -m S(r)], [m S(r), I_O]]``:
    ``M (v, omega)`` is (linear momentum, angular momentum about O_b), body axes."""
    x, y, z = com[0], com[1], com[2]
    zero = jnp.zeros_like(x)
    skew = jnp.stack([jnp.stack([zero, -z, y]), jnp.stack([z, zero, -x]), jnp.stack([-y, x, zero])])
    eye = jnp.eye(3, dtype=com.dtype)
    return jnp.block([[mass * eye, -mass * skew], [mass * skew, inertia]])


def attach_jump(vehicle, payload):
    """``J`` with ``nu+ = J nu-`` for a payload picked up at rest (see the module doc)."""
    after = with_payload(vehicle, payload)
    before_m = generalized_mass(vehicle.mass, vehicle.com, vehicle.inertia)
    after_m = generalized_mass(after.mass, after.com, after.inertia)
    return jnp.linalg.solve(after_m, before_m)


# ----------------------------------------------------------------------------- actuators


def motor_step(u, u_cmd, decay, mean_gain):
    """Exact first-order motor over one period: ``(u_next, mean u over the period)`` with
    ``decay = e^{-T/tau}`` and ``mean_gain = tau / T (1 - decay)`` (works on scalars and arrays)."""
    u_next = u_cmd + (u - u_cmd) * decay
    u_mean = u_cmd + (u - u_cmd) * mean_gain
    return u_next, u_mean


def motor_constants(tau, dt):
    decay = exact.exp(-dt / tau)
    return decay, tau / dt * (1 - decay)


def delay_push(buffer: tuple, u: tuple, n_delay):
    """Shift register, newest first: ``buffer[i] = u_{k-1-i}`` (a tuple of tuples, so the shift
    is a renaming); for the commands (4-tuples) and the measurements (12-tuples). Returns
    ``(buffer', u delayed by n_delay)``; ``n_delay = 0`` passes ``u`` through, ``n_delay <= len(buffer)``."""
    full = (tuple(u),) + tuple(buffer)
    out = tuple(sum(jnp.where(n_delay == i, full[i][j], 0.0) for i in range(len(full))) for j in range(len(u)))
    return full[:-1], out


# ----------------------------------------------------------------------------- keys and normals

# Threefry-2x32, 20 rounds (Salmon et al. 2011, "Parallel random numbers: as easy as 1, 2, 3"),
# the hash behind jax.random's default keys: rotation constants and key-schedule parity.
_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = 0x1BD11BDA


def threefry2x32(k1, k2, x1, x2):
    """Threefry-2x32 of the counter ``(x1, x2)`` under the key ``(k1, k2)`` (uint32, elementwise
    with broadcasting); equal bit for bit to ``jax.extend.random.threefry_2x32``.

    Written out here, unrolled with constant rotations, because that is what makes per-step
    noise cheap: JAX lowers its own hash to a rolled loop with variable shifts that does not
    fuse into the vmapped step (measured on one CPU core: 168 ns per rollout-step for 24
    words of ``jax.random.bits`` with a ``fold_in`` per step, 9 ns with this function)."""
    u32 = jnp.uint32
    ks = (k1, k2, k1 ^ k2 ^ u32(_PARITY))
    x1, x2 = x1 + k1, x2 + k2
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x1 = x1 + x2
            x2 = ((x2 << u32(r)) | (x2 >> u32(32 - r))) ^ x1
        x1, x2 = x1 + ks[(i + 1) % 3], x2 + ks[(i + 2) % 3] + u32(i + 1)
    return x1, x2


def rollout_key(p: Params, stream: int) -> tuple:
    """The two uint32 words of ``fold_in(fold_in(key(seed), sample), stream)``: one stream per
    scenario and rollout."""
    key = jax.random.fold_in(jax.random.key(p.noise.seed), p.noise.sample)
    words = jax.random.key_data(jax.random.fold_in(key, stream))
    return words[0], words[1]


def box_muller(a, b, dtype):
    """Two independent standard normals of two uint32 words: ``r (cos, sin)(2 pi u2)``,
    ``r = sqrt(-2 log u1)``, with ``u1`` on the grid ``(0, 1]`` and ``u2`` on ``[0, 1)`` of
    ``2^-b`` (b = 24 bits in float32, 32 in float64: exact, so the radius ends at 5.8 and 6.7
    sigma)."""
    bits = 24 if jnp.dtype(dtype).itemsize == 4 else 32
    scale = 2.0**-bits
    u1 = ((a >> jnp.uint32(32 - bits)).astype(dtype) + 1) * scale
    u2 = (b >> jnp.uint32(32 - bits)).astype(dtype) * scale
    r = jnp.sqrt(-2 * exact.log(u1))
    s, c = exact.sincos_turns(u2)
    return exact.together(r * c, r * s)


def noise_words(key: tuple, counter, n: int, need: tuple | None = None) -> tuple:
    """The Threefry words behind :func:`normals`: one ``(a, b)`` pair per two normals (None for a
    pair of which ``need`` wants neither)."""
    c = jnp.asarray(counter).astype(jnp.uint32)
    need = need or (True,) * n
    return tuple(exact.together(*threefry2x32(key[0], key[1], c, jnp.uint32(j))) if any(need[2 * j : 2 * j + 2]) else None for j in range((n + 1) // 2))


def normals_of(words: tuple, n: int, dtype, need: tuple | None = None) -> tuple:
    """The ``n`` normals of :func:`noise_words`'s pairs (Box-Muller); None where not needed."""
    need = need or (True,) * n
    out = []
    for w in words:
        out += [None, None] if w is None else box_muller(*w, dtype)
    return tuple(x if need[i] else None for i, x in enumerate(out[:n]))


def normals(key: tuple, counter, n: int, dtype, need: tuple | None = None) -> tuple:
    """``n`` standard normals of draw ``counter`` (the step) of a rollout's stream, as scalars.
    With ``need`` (n static bools), a pair of which neither normal is needed is not computed and
    its entries are None; the others have the same values as without ``need``."""
    return normals_of(noise_words(key, counter, n, need), n, dtype, need)
