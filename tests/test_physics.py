"""Physics invariants of the plant, the allocation and the rotations (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import spec_with
from scipy.integrate import solve_ivp

from qjax import config
from qjax.sim import allocation, exact, plant, rotations
from qjax.sim.params import GRAVITY
from qjax.sim.plant import PlantState
from qjax.sim.rotations import V3


def body_and_wind(com=(0.05, -0.02, 0.01), wind=(0.5, 0.6, -0.2), inertia=None):
    over = [f"vehicle.com={list(com)}", f"wind.force={list(wind)}", "wind.moment=[0.01, -0.02, 0.03]", "sim.dtype='float64'"]
    if inertia is not None:
        over.append(f"vehicle.inertia={inertia}")
    p = config.to_params(spec_with(*over))
    return p.vehicle, plant.body(p.vehicle), plant.disturbance(p.wind)


def state(position=(0.0, 0.0, 0.0), euler=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0)):
    a = lambda v: V3(*(jnp.asarray(x, jnp.float64) for x in v))  # noqa: E731
    return PlantState(a(position), rotations.euler_to_quat(*jnp.asarray(euler, jnp.float64)), a(velocity), a(omega))


def trim(bd, kind="exact"):
    return allocation.allocate(kind, bd.mass * GRAVITY, 0.0, 0.0, 0.0, bd.com.x, bd.com.y, bd.b, bd.d, bd.l)


def flat(s):
    return np.concatenate([np.asarray(jax.tree.leaves(x)) for x in s])


@pytest.mark.parametrize("kind", allocation.KINDS)
def test_allocation_inverse_is_exact(kind):
    rng = np.random.default_rng(0)
    for _ in range(20):
        rx, ry = (jnp.asarray(x) for x in rng.uniform(-0.08, 0.08, 2))
        b, d, l = (jnp.asarray(x) for x in rng.uniform(0.5, 2.0, 3))
        bv = allocation.matrix(kind, rx, ry, b, d, l)
        inv = jnp.stack([jnp.stack(allocation.allocate(kind, *col, rx, ry, b, d, l)) for col in jnp.eye(4)], axis=1)
        np.testing.assert_allclose(bv @ inv, np.eye(4), atol=1e-12)
        np.testing.assert_allclose(inv @ bv, np.eye(4), atol=1e-12)


def test_the_allocations_invert_their_matrices_where_the_printed_inverse_does_not():
    """qjax's closed-form allocations (``exact`` and ``paper``) are the inverses of their B_v(r):
    against numpy's solve on random offsets, gains and wrenches. Eq. (7)'s printed B_v^-1 is not
    the inverse of eq. (6)'s printed B_v for r_C != 0 (the erratum the closed forms replace)."""
    rng = np.random.default_rng(3)
    for kind in ("exact", "paper"):
        for _ in range(20):
            rx, ry = rng.uniform(-0.08, 0.08, 2)
            b, d, l = rng.uniform(0.5, 2.0), rng.uniform(0.05, 1.5), rng.uniform(0.1, 0.4)
            w = rng.normal(0, 3, 4) + np.array([15.0, 0, 0, 0])
            got = np.asarray(allocation.allocate(kind, *w, rx, ry, b, d, l), float)
            want = np.linalg.solve(np.asarray(allocation.matrix(kind, rx, ry, b, d, l), float), w)
            np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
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


def test_exact_allocation_is_what_the_physical_plant_does():
    """Rotor moments about O_b of the physical plant equal B_exact(r)'s moments about the CoM
    plus r x (total thrust): the exact allocation counts every rotor's arm."""
    _, bd, _ = body_and_wind()
    u = (3.0, 4.0, 3.5, 3.2)
    no_wind = plant.Disturbance(V3(0.0, 0.0, 0.0), V3(0.0, 0.0, 0.0))
    f, m_o = plant.wrench(state(), u, bd, no_wind, "physical")
    rotor_o = m_o - bd.com.cross(V3(0.0, 0.0, -bd.mass * GRAVITY))
    about_com = allocation.matrix("exact", bd.com.x, bd.com.y, bd.b, bd.d, bd.l) @ jnp.stack(u)
    r_xy = V3(bd.com.x, bd.com.y, 0.0)
    expected = V3(*about_com[1:]) + r_xy.cross(V3(0.0, 0.0, about_com[0]))
    np.testing.assert_allclose(rotor_o.array(), expected.array(), atol=1e-12)


def test_block_inverse_matches_full_mass_matrix():
    veh, bd, dist = body_and_wind(inertia="[[0.025, 0.001, 0.0], [0.001, 0.03, 0.002], [0.0, 0.002, 0.04]]")
    s = state(euler=(0.2, -0.1, 0.5), velocity=(0.3, -0.2, 0.1), omega=(1.0, -2.0, 0.5))
    d = plant.derivative(s, (3.0, 4.0, 3.5, 3.2), bd, dist, "physical")
    force, moment = plant.wrench(s, (3.0, 4.0, 3.5, 3.2), bd, dist, "physical")
    v, w, r, m = s.velocity.array(), s.omega.array(), bd.com.array(), bd.mass
    bias = np.concatenate([m * (np.cross(w, v) + np.cross(w, np.cross(w, r))), np.cross(w, veh.inertia @ w) + m * np.cross(r, np.cross(w, v))])
    acc = np.linalg.solve(plant.mass_matrix(veh), np.concatenate([force.array(), moment.array()]) - bias)
    np.testing.assert_allclose(np.concatenate([d.velocity.array(), d.omega.array()]), acc, rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("model", plant.MODELS)
def test_trimmed_hover_stays_put(model):
    _, bd, _ = body_and_wind(wind=(0.0, 0.0, 0.0))
    still = plant.Disturbance(V3(0.0, 0.0, 0.0), V3(0.0, 0.0, 0.0))
    u = trim(bd, "exact" if model == "physical" else "paper")
    assert min(u) > 0
    s0 = state(position=(1.0, 2.0, 3.0))

    def body(s, _):
        return plant.rk4_step(s, u, bd, still, model, 1e-3)[0], None

    s = jax.lax.scan(body, s0, length=3000)[0]
    np.testing.assert_allclose(flat(s), flat(s0), atol=1e-9)


def test_torque_free_body_conserves_energy_and_momentum():
    _, bd, _ = body_and_wind(com=(0.06, -0.03, 0.02), inertia="[[0.025, 0.001, 0.0], [0.001, 0.03, 0.002], [0.0, 0.002, 0.04]]")
    zero = V3(0.0, 0.0, 0.0)
    s0 = state((0.3, -0.2, 1.0), (0.2, -0.4, 1.0), (0.5, -0.2, 0.3), (3.0, -2.0, 5.0))
    f = lambda s: plant.rigid_body_derivative(s, zero, zero, bd)  # noqa: E731
    s = jax.lax.scan(lambda s, _: (plant.rk4(lambda s, _gate: f(s), s, 1e-3)[0], None), s0, length=2000)[0]
    e0, e1 = plant.energy(s0, bd), plant.energy(s, bd)
    (p0, h0), (p1, h1) = plant.momentum(s0, bd), plant.momentum(s, bd)
    # RK4's truncation at T = 1 ms with |omega| ~ 6 rad/s: ~1e-10 relative over 2 s
    assert abs(e1 - e0) / e0 < 1e-9
    assert np.linalg.norm((p1 - p0).array()) < 1e-9 * np.linalg.norm(p0.array())
    assert np.linalg.norm((h1 - h0).array()) < 1e-9 * np.linalg.norm(h0.array())


def test_rk4_matches_solve_ivp_with_fourth_order_convergence():
    """Open loop near hover with unequal rotors: climbs, rolls, pitches and yaws, with the CoM
    offset, wind force and moment."""
    _, bd, dist = body_and_wind()
    u = tuple(x + dx for x, dx in zip(trim(bd), (0.06, -0.03, 0.02, -0.04)))
    f = lambda s, gate=None: plant.derivative(s, u, bd, dist, "physical", gate)  # noqa: E731
    s0 = state(euler=(0.1, -0.05, 0.3), velocity=(0.2, 0.0, 0.1), omega=(0.1, -0.1, 0.2))
    treedef = jax.tree.structure(s0)
    unflat = lambda y: jax.tree.unflatten(treedef, list(jnp.asarray(y)))  # noqa: E731
    horizon = 1.0
    ref = solve_ivp(lambda _t, y: flat(f(unflat(y))), (0, horizon), flat(s0), method="DOP853", rtol=1e-13, atol=1e-13).y[:, -1]
    step = jax.jit(lambda s, h: plant.rk4(f, s, h)[0])
    errors = []
    for n in (25, 50, 100, 200):
        s = s0
        for _ in range(n):
            s = step(s, horizon / n)
        errors.append(np.abs(flat(s) - ref).max())
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all((orders > 3.7) & (orders < 4.3)), (errors, orders)
    # at the simulator's own T = 1 ms: agrees to rtol 1e-10
    s = jax.lax.scan(lambda s, _: (plant.rk4(f, s, 1e-3)[0], None), s0, length=1000)[0]
    np.testing.assert_allclose(flat(s), ref, rtol=1e-10, atol=1e-10)


def test_euler_conventions():
    rng = np.random.default_rng(1)
    for _ in range(20):
        eta = jnp.asarray(rng.uniform([-1.2, -1.2, -3], [1.2, 1.2, 3]))
        q = rotations.euler_to_quat(*eta)
        rot = rotations.quat_to_rot(q)
        att = rotations.attitude(rot)
        np.testing.assert_allclose([att.phi, att.theta, att.psi], eta, atol=1e-12)
        c, s = np.cos(eta), np.sin(eta)
        rz = np.array([[c[2], -s[2], 0], [s[2], c[2], 0], [0, 0, 1]])
        ry = np.array([[c[1], 0, s[1]], [0, 1, 0], [-s[1], 0, c[1]]])
        rx = np.array([[1, 0, 0], [0, c[0], -s[0]], [0, s[0], c[0]]])
        np.testing.assert_allclose(rot.array(), rz @ ry @ rx, atol=1e-12)
        np.testing.assert_allclose([att.cpsi, att.spsi, att.cphi, att.sphi], [c[2], s[2], c[0], s[0]], atol=1e-12)
        w = V3(*jnp.asarray(rng.normal(size=3)))
        np.testing.assert_allclose(rotations.euler_jacobian(eta[0], eta[1]) @ rotations.euler_rates(att, w).array(), w.array(), atol=1e-12)


def test_float32_atan2_is_accurate():
    rng = np.random.default_rng(2)
    y = (rng.normal(size=100_000) * 10 ** rng.uniform(-3, 3, 100_000)).astype(np.float32)
    x = (rng.normal(size=100_000) * 10 ** rng.uniform(-3, 3, 100_000)).astype(np.float32)
    got = np.asarray(rotations.atan2(jnp.asarray(y), jnp.asarray(x)))
    assert got.dtype == np.float32
    ref = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    assert (np.abs(got - ref) / np.spacing(np.abs(ref).astype(np.float32))).max() <= 3.5
    s = rng.uniform(-0.99, 0.99, 10_000).astype(np.float32)
    np.testing.assert_allclose(rotations.asin(jnp.asarray(s)), np.arcsin(s.astype(np.float64)), atol=3e-7)


def test_float32_atan2_and_asin_have_the_exact_functions_derivatives():
    """Their derivatives are arctan2's and arcsin's, not the polynomial's through its octant
    selects (whose transpose made tune's value_and_grad 1.22x slower): checked against the
    closed forms in every octant, zero (not NaN) at the origin, and with no select in the
    derivative's program."""
    rng = np.random.default_rng(3)
    y, x = (rng.normal(size=(2, 4096)) * 10 ** rng.uniform(-2, 2, (2, 4096))).astype(np.float32)
    dy, dx = jax.vmap(jax.grad(rotations.atan2, argnums=(0, 1)))(jnp.asarray(y), jnp.asarray(x))
    y64, x64 = y.astype(float), x.astype(float)
    r2 = x64 * x64 + y64 * y64
    np.testing.assert_allclose(np.asarray(dy), x64 / r2, rtol=2e-6)
    np.testing.assert_allclose(np.asarray(dx), -y64 / r2, rtol=2e-6)
    zero = jnp.float32(0.0)
    assert [float(g) for g in jax.grad(rotations.atan2, argnums=(0, 1))(zero, zero)] == [0.0, 0.0]
    s = rng.uniform(-0.99, 0.99, 4096).astype(np.float32)
    ds = jax.vmap(jax.grad(rotations.asin))(jnp.asarray(s))
    np.testing.assert_allclose(np.asarray(ds), 1 / np.sqrt(1 - s.astype(float) ** 2), rtol=2e-6)
    assert not _tangent_selects(rotations.atan2, jnp.float32(-0.3), jnp.float32(-2.0)) and not _tangent_selects(rotations.asin, jnp.float32(0.4))


def _no_select_in_tangent(fn, args):
    """The tangent's own equations (the jaxpr of the derivative, less the primal's) hold no
    select: only the primal (the polynomial) may branch."""
    closed = jax.make_jaxpr(jax.linearize(lambda *a: fn.__wrapped__(*a) if hasattr(fn, "__wrapped__") else fn(*a), *args)[1])(*args)
    return not any("select" in e.primitive.name for e in closed.jaxpr.eqns)


@pytest.mark.parametrize("dtype, tol", [(np.float32, 1.5 * 2.0**-24), (np.float64, 3 * 2.0**-53)])
def test_sincos_of_exact_operations_is_accurate(dtype, tol):
    """sincos (Cody-Waite reduction and Taylor kernels) and sincos_turns (an exact reduction)
    against long-double references, within a few units of 2^-p absolute."""
    rng = np.random.default_rng(4)
    x = np.concatenate([rng.uniform(-100, 100, 100_000), np.pi / 4 * np.arange(-8, 9)]).astype(dtype)
    s, c = (np.asarray(v) for v in exact.sincos(jnp.asarray(x)))
    assert s.dtype == dtype
    xl = x.astype(np.longdouble)
    assert np.abs(s - np.sin(xl)).max() <= tol and np.abs(c - np.cos(xl)).max() <= tol
    u = np.concatenate([rng.uniform(-3, 3, 100_000), np.arange(-8, 9) / 8]).astype(dtype)
    s, c = (np.asarray(v) for v in exact.sincos_turns(jnp.asarray(u)))
    pi = np.longdouble("3.14159265358979323846264338327950288")  # np.pi would be off by 1e-16
    ul = 2 * pi * u.astype(np.longdouble) if np.finfo(np.longdouble).eps < 1e-17 else None
    if ul is not None:
        # one more rounding: the reduced argument (4u - n) pi/2 is a rounded product
        assert np.abs(s - np.sin(ul)).max() <= 2 * tol and np.abs(c - np.cos(ul)).max() <= 2 * tol
    # quarter turns are exact: the "1 - cos" gust peaks at exactly its peak
    q = np.asarray(exact.sincos_turns(jnp.asarray(np.array([0, 0.25, 0.5, 0.75, 1.0], dtype))))
    np.testing.assert_array_equal(q, [[0, 1, 0, -1, 0], [1, 0, -1, 0, 1]])


def _tangent_selects(fn, *args):
    """The selects in the derivative's own program (``jax.linearize``'s linear map)."""
    return [e for e in jax.make_jaxpr(jax.linearize(fn, *args)[1])(*args).jaxpr.eqns if e.primitive.name == "select_n"]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_exact_functions_have_the_closed_forms_derivatives(dtype):
    """sincos, sincos_turns, exp and log are differentiated as the functions they compute
    (``sin' = cos``, ``exp' = exp``, ``log' = 1/x``), with no select in the derivative; the
    polynomial's own derivative through its reduction and quadrant selects costs more in a
    gradient (see qjax.sim.rotations.atan2)."""
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.uniform(-20, 20, 2048).astype(dtype))
    tol = 4e-7 if dtype == np.float32 else 1e-14  # float64: the references at |2 pi u| ~ 125 are good to ~1e-14
    for fn, d in ((exact.sincos, lambda x: (np.cos(x), -np.sin(x))), (exact.sincos_turns, lambda u: (2 * np.pi * np.cos(2 * np.pi * u),
                                                                                                     -2 * np.pi * np.sin(2 * np.pi * u)))):  # fmt: skip
        got = [np.asarray(jax.vmap(jax.grad(lambda v, i=i: fn(v)[i]))(x), float) for i in (0, 1)]
        want = d(np.asarray(x, float))
        scale = 2 * np.pi if fn is exact.sincos_turns else 1.0
        assert max(float(np.max(np.abs(g - w))) for g, w in zip(got, want)) <= 8 * tol * scale
        assert not _tangent_selects(lambda v: fn(v)[0], x[:4])
    y = jnp.asarray(rng.uniform(-30, 30, 2048).astype(dtype))
    np.testing.assert_allclose(np.asarray(jax.vmap(jax.grad(exact.exp))(y), float), np.exp(np.asarray(y, float)), rtol=8 * tol)
    z = jnp.exp(y)
    np.testing.assert_allclose(np.asarray(jax.vmap(jax.grad(exact.log))(z), float), 1 / np.asarray(z, float), rtol=8 * tol)
    assert not _tangent_selects(exact.exp, y[:4]) and not _tangent_selects(exact.log, z[:4])


def test_together_returns_both_arrays_bit_for_bit():
    """exact.together fuses two outputs into one XLA loop; the values must be untouched,
    signed zeros, infinities and NaN payloads included."""
    rng = np.random.default_rng(3)
    for dtype in (np.uint32, np.float32, np.float64):
        if dtype == np.uint32:
            a, b = (rng.integers(0, 2**32, 1000, dtype=np.uint64).astype(np.uint32) for _ in range(2))
        else:
            a, b = (np.concatenate([rng.normal(size=996), [-0.0, np.inf, -np.inf, np.nan]]).astype(dtype) for _ in range(2))
        ra, rb = jax.jit(jax.vmap(exact.together))(jnp.asarray(a), jnp.asarray(b))
        for got, want in ((ra, a), (rb, b)):
            got = np.asarray(got)
            assert got.dtype == want.dtype and got.tobytes() == want.tobytes()
