"""Physics invariants of the plant, the allocation and the rotations (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from qjax import allocation, config, plant, rotations
from qjax.params import GRAVITY
from qjax.plant import PlantState

from conftest import spec_with


def vehicle_and_wind(com=(0.05, -0.02, 0.01), wind=(0.5, 0.6, -0.2)):
    spec = spec_with(f"vehicle.com={list(com)}", f"wind.force={list(wind)}", "sim.dtype='float64'")
    p = config.to_params(spec)
    return p.vehicle, p.wind


@pytest.mark.parametrize("kind", allocation.KINDS)
def test_allocation_inverse_is_exact(kind):
    rng = np.random.default_rng(0)
    for _ in range(20):
        r = jnp.asarray(rng.uniform(-0.08, 0.08, 2))
        b, d, l = (jnp.asarray(x) for x in rng.uniform(0.5, 2.0, 3))
        bv = allocation.matrix(kind, r, b, d, l)
        inv = jax.vmap(lambda w: allocation.allocate(kind, w, r, b, d, l), out_axes=1)(jnp.eye(4))
        np.testing.assert_allclose(bv @ inv, np.eye(4), atol=1e-12)
        np.testing.assert_allclose(inv @ bv, np.eye(4), atol=1e-12)


def test_paper_printed_inverse_is_not_the_inverse():
    # eq. (7)'s printed B_v^-1, with eq. (6)'s printed B_v: their product is not I for r_C != 0
    b = d = 1.0
    l, rx, ry = 0.3, 0.05, 0.02
    bv = np.array([[b, b, b, b], [0, b * (l + ry), 0, -b * (l - ry)], [b * (l + rx), 0, -b * (l - rx), 0], [-d, d, -d, d]])
    inv = np.array(
        [
            [(l - rx) / (4 * b * l), 0, 1 / (2 * b * l), (l - rx) / (4 * d * l)],
            [(l - ry) / (4 * b * l), 1 / (2 * b * l), 0, (l - ry) / (4 * d * l)],
            [(l + rx) / (4 * b * l), 0, -1 / (2 * b * l), -(l + rx) / (4 * d * l)],
            [(l + ry) / (4 * b * l), -1 / (2 * b * l), 0, (l + ry) / (4 * d * l)],
        ]
    )
    assert np.abs(bv @ inv - np.eye(4)).max() > 0.1


def test_exact_allocation_matches_plant_moments_about_com():
    """The exact B_v(r) is what the physical plant does: rotor moments about O_b equal the
    moments about the CoM plus r x (total thrust)."""
    veh, wind = vehicle_and_wind()
    u = jnp.array([3.0, 4.0, 3.5, 3.2])
    state = PlantState(jnp.zeros(3), jnp.array([1.0, 0, 0, 0]), jnp.zeros(3), jnp.zeros(3))
    no_wind = wind.__class__(jnp.zeros(3), jnp.zeros(3))
    f, m_o = plant.wrench(state, u, veh, no_wind, "physical")
    gravity_moment = rotations.cross(veh.com, jnp.array([0, 0, -veh.mass * GRAVITY]))
    rotor_o = m_o - gravity_moment
    bv = allocation.matrix("exact", veh.com[:2], veh.thrust_coeff, veh.drag_coeff, veh.arm_length)
    about_com = bv @ u
    thrust = jnp.array([0.0, 0.0, about_com[0]])
    np.testing.assert_allclose(rotor_o, about_com[1:] + rotations.cross(veh.com.at[2].set(0), thrust), atol=1e-12)


@pytest.mark.parametrize("model", plant.MODELS)
def test_trimmed_hover_stays_put(model):
    veh, wind = vehicle_and_wind(wind=(0.0, 0.0, 0.0))
    kind = "exact" if model == "physical" else "paper"
    u = allocation.allocate(kind, jnp.array([veh.mass * GRAVITY, 0, 0, 0]), veh.com[:2], veh.thrust_coeff, veh.drag_coeff, veh.arm_length)
    assert jnp.all(u > 0)
    s0 = PlantState(jnp.array([1.0, 2.0, 3.0]), jnp.array([1.0, 0, 0, 0]), jnp.zeros(3), jnp.zeros(3))
    m_inv = jnp.linalg.inv(plant.mass_matrix(veh))

    def body(s, _):
        return plant.rk4_step(s, u, veh, wind, m_inv, model, 1e-3)[0], None

    s = jax.lax.scan(body, s0, length=3000)[0]
    np.testing.assert_allclose(s.position, s0.position, atol=1e-9)
    np.testing.assert_allclose(s.quat, s0.quat, atol=1e-9)
    np.testing.assert_allclose(s.velocity, 0, atol=1e-9)


def test_torque_free_body_conserves_energy_and_momentum():
    veh, _ = vehicle_and_wind(com=(0.06, -0.03, 0.02))
    veh = veh.__class__(**{**veh.__dict__, "inertia": jnp.array([[0.025, 0.001, 0.0], [0.001, 0.03, 0.002], [0.0, 0.002, 0.04]])})
    m_inv = jnp.linalg.inv(plant.mass_matrix(veh))
    zero = jnp.zeros(3)
    s0 = PlantState(jnp.array([0.3, -0.2, 1.0]), rotations.euler_to_quat(jnp.array([0.2, -0.4, 1.0])), jnp.array([0.5, -0.2, 0.3]), jnp.array([3.0, -2.0, 5.0]))
    f = lambda s: plant.rigid_body_derivative(s, zero, zero, veh, m_inv)  # noqa: E731
    s = jax.lax.scan(lambda s, _: (plant.rk4(f, s, 1e-3)[0], None), s0, length=2000)[0]
    e0, e1 = plant.energy(s0, veh), plant.energy(s, veh)
    p0, h0 = plant.momentum(s0, veh)
    p1, h1 = plant.momentum(s, veh)
    # RK4's truncation at T = 1 ms with |omega| ~ 6 rad/s: ~1e-10 relative over 2 s
    assert abs(e1 - e0) / e0 < 1e-9
    assert np.linalg.norm(p1 - p0) < 1e-9 * np.linalg.norm(p0)
    assert np.linalg.norm(h1 - h0) < 1e-9 * np.linalg.norm(h0)


def _open_loop(veh, wind, model="physical"):
    """A manoeuvre with unequal rotor commands near hover: climbs, rolls, pitches and yaws."""
    trim = allocation.allocate("exact", jnp.array([veh.mass * GRAVITY, 0, 0, 0]), veh.com[:2], veh.thrust_coeff, veh.drag_coeff, veh.arm_length)
    u = trim + jnp.array([0.06, -0.03, 0.02, -0.04])
    m_inv = jnp.linalg.inv(plant.mass_matrix(veh))
    s0 = PlantState(jnp.zeros(3), rotations.euler_to_quat(jnp.array([0.1, -0.05, 0.3])), jnp.array([0.2, 0.0, 0.1]), jnp.array([0.1, -0.1, 0.2]))
    f = lambda s: plant.derivative(s, u, veh, wind, m_inv, model)  # noqa: E731
    return f, s0


def _flat(s):
    return np.concatenate([np.asarray(x) for x in (s.position, s.quat, s.velocity, s.omega)])


def test_rk4_matches_solve_ivp_with_fourth_order_convergence():
    veh, wind = vehicle_and_wind()
    f, s0 = _open_loop(veh, wind)
    horizon = 1.0

    def rhs(_t, y):
        s = PlantState(y[:3], y[3:7], y[7:10], y[10:])
        return _flat(f(s))

    ref = solve_ivp(rhs, (0, horizon), _flat(s0), method="DOP853", rtol=1e-13, atol=1e-13).y[:, -1]
    step = jax.jit(lambda s, h: plant.rk4(f, s, h)[0])
    errors = []
    for n in (25, 50, 100, 200):
        s = s0
        for _ in range(n):
            s = step(s, horizon / n)
        errors.append(np.abs(_flat(s) - ref).max())
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all((orders > 3.7) & (orders < 4.3)), (errors, orders)
    # at the simulator's own T = 1 ms: agrees to rtol 1e-10
    s = jax.lax.scan(lambda s, _: (plant.rk4(f, s, 1e-3)[0], None), s0, length=1000)[0]
    np.testing.assert_allclose(_flat(s), ref, rtol=1e-10, atol=1e-10)


def test_euler_conventions():
    rng = np.random.default_rng(1)
    for _ in range(20):
        eta = jnp.asarray(rng.uniform([-1.2, -1.2, -3], [1.2, 1.2, 3]))
        q = rotations.euler_to_quat(eta)
        np.testing.assert_allclose(rotations.quat_to_euler(q), eta, atol=1e-12)
        c, s = np.cos(eta), np.sin(eta)
        rz = np.array([[c[2], -s[2], 0], [s[2], c[2], 0], [0, 0, 1]])
        ry = np.array([[c[1], 0, s[1]], [0, 1, 0], [-s[1], 0, c[1]]])
        rx = np.array([[1, 0, 0], [0, c[0], -s[0]], [0, s[0], c[0]]])
        np.testing.assert_allclose(rotations.quat_to_rot(q), rz @ ry @ rx, atol=1e-12)
        w = jnp.asarray(rng.normal(size=3))
        np.testing.assert_allclose(rotations.euler_jacobian(eta) @ rotations.euler_rates(eta, w), w, atol=1e-12)
