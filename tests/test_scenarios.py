"""Perturbations beyond the paper's assumptions, checked against closed forms and spectra."""

import math
import os
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import PAPER
from data.record_golden import mismatches

from qjax import config
from qjax.config import ConfigError
from qjax.rollout import rollout_batch, rollout_jit
from qjax.sim import exact, plant, scenarios
from qjax.sim.rotations import V3
from qjax.study import batch as batching
from qjax.study import sampling, sweep

HERE = os.path.dirname(__file__)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_paper_case_is_bit_identical_with_every_scenario_off(dtype):
    """Golden values recorded before the scenarios existed (configs/paper.toml, 3 s; re-recorded
    at deliberate numerical changes, each checked against the float64 reference)."""
    spec = config.load(PAPER, ["sim.horizon=3.0", f"sim.dtype='{dtype}'", "sim.trace_every=0"])  # the recorder's case
    feats = spec.features()
    assert not any(v for k, v in feats.items() if k not in ("sensor_period", "sensor_draws", "payload", "payload_velocity", "rotors")) and feats["payload"] == "none"
    assert feats["rotors"] == "plus" and not feats["rotor_aero"]  # the "+" closed forms
    assert not any(feats["sensor_draws"])
    assert mismatches(dtype) == {}  # recorded per vector ISA class (qjax.xla): the bits hold per class


# ----------------------------------------------------------------------------- Dryden


def _dryden_params(sigma, length, speed_floor):
    spec = config.load(PAPER, ["sim.dtype='float64'"])
    p = config.to_params(spec)
    tu = p.wind.turbulence
    import dataclasses

    tu = dataclasses.replace(tu, sigma=jnp.asarray(sigma, float), length=jnp.asarray(length, float), speed_floor=jnp.asarray(speed_floor, float))
    return dataclasses.replace(p, wind=dataclasses.replace(p.wind, turbulence=tu, air_velocity=jnp.zeros(3)))


def psd_dryden(f_hz, sigma, length, speed, component):
    """Analytic one-sided PSD per Hz of MIL-F-8785C's Dryden forms."""
    w = 2 * np.pi * f_hz
    x = (length * w / speed) ** 2
    if component == 0:
        phi = sigma**2 * 2 * length / (np.pi * speed) / (1 + x)
    else:
        phi = sigma**2 * length / (np.pi * speed) * (1 + 3 * x) / (1 + x) ** 2
    return 2 * np.pi * phi


def _van_loan(a, b, h):
    """``(Ad, Qd)`` of ``dx = A x dt + B dW`` over ``h`` by Van Loan's matrix exponential of
    ``[[-A, B B^T], [0, A^T]] h`` (the general method; the library uses a closed form)."""
    from scipy.linalg import expm

    n = a.shape[-1]
    e = expm(np.block([[-a, np.outer(b, b)], [np.zeros_like(a), a.T]]) * h)
    ad = e[n:, n:].T
    qd = ad @ e[:n, n:]
    return ad, 0.5 * (qd + qd.T)


def _lyapunov(a, b):
    """``P`` with ``A P + P A^T + B B^T = 0``, by vectorisation."""
    n = a.shape[-1]
    eye = np.eye(n)
    return np.linalg.solve(np.kron(eye, a) + np.kron(a, eye), -np.outer(b, b).reshape(-1)).reshape(n, n)


@pytest.mark.parametrize("t", [20.0, 2.0, 0.01, 1e-3, 4e-4])
def test_closed_form_dryden_discretisation_equals_van_loan(t):
    h = 1e-3
    a, b, _ = (np.asarray(x, float) for x in scenarios.dryden_filters(jnp.ones(3), jnp.full(3, t), 1.0))
    for k, (ad, qd) in enumerate(scenarios.dryden_discrete(jnp.asarray(t), jnp.asarray(h))):
        ad_ref, qd_ref = _van_loan(a[k], b[k], h)
        np.testing.assert_allclose(np.array(ad, float), ad_ref, rtol=1e-12, atol=1e-15 * np.abs(ad_ref).max())
        np.testing.assert_allclose(np.array(qd, float), qd_ref, rtol=1e-8, atol=1e-14 * np.abs(qd_ref).max())


def test_closed_form_dryden_discretisation_is_finite_far_beyond_the_filter_bandwidth():
    """h / T = 100, where Van Loan's expm overflows: e^{AT} -> 0 and Q_d -> the stationary
    covariance (1 / (2T) for u; diag(T^3 / 4, T / 4) for v, w), with finite gradients."""
    t, h = 1e-5, 1e-3
    (ad_u, qd_u), (ad_v, qd_v) = scenarios.dryden_discrete(jnp.asarray(t), jnp.asarray(h))
    assert np.abs(np.array(ad_u, float)).max() < 1e-40 and np.abs(np.array(ad_v, float)).max() < 1e-30
    np.testing.assert_allclose(np.array(qd_u, float), [[1 / (2 * t), 0], [0, 0]], rtol=1e-12)
    np.testing.assert_allclose(np.array(qd_v, float), [[t**3 / 4, 0], [0, t / 4]], rtol=1e-12, atol=1e-30)
    g = jax.grad(lambda x: sum(jax.tree.leaves(scenarios.dryden_discrete(x, jnp.asarray(h))[1][1])))(jnp.asarray(t))
    assert np.isfinite(float(g))


def test_discrete_dryden_has_the_continuous_stationary_covariance():
    sigma, length = np.array([1.5, 1.2, 0.8]), np.array([40.0, 12.0, 6.0])
    p = _dryden_params(sigma, length, 3.0)
    dr = scenarios.dryden(p, 1e-3)
    a, b, c = scenarios.dryden_filters(jnp.asarray(sigma), jnp.asarray(length), 3.0)
    for k in range(3):
        p_cont = _lyapunov(np.asarray(a[k], float), np.asarray(b[k], float))
        ad = np.asarray(dr.ad[k], float).reshape(2, 2)
        l11, l21, l22 = (float(x) for x in dr.chol[k])
        chol = np.array([[l11, 0.0], [l21, l22]])
        # the continuous stationary covariance is the fixed point of P = Ad P Ad^T + Qd
        np.testing.assert_allclose(ad @ p_cont @ ad.T + chol @ chol.T, p_cont, rtol=1e-9, atol=1e-14)
        q11, q21, q22 = (float(x) for x in dr.p0[k])
        np.testing.assert_allclose(np.array([[q11, 0], [q21, q22]]) @ np.array([[q11, q21], [0, q22]]), p_cont, rtol=1e-9, atol=1e-14)
        assert float(np.asarray(c[k]) @ p_cont @ np.asarray(c[k])) == pytest.approx(sigma[k] ** 2, rel=1e-9)  # Var y = sigma^2


def test_dryden_variance_and_spectrum_match_the_spec():
    from scipy.signal import welch

    sigma, length, speed, dt = np.array([1.5, 1.0, 0.7]), np.array([5.0, 5.0, 2.0]), 10.0, 0.01
    p = _dryden_params(sigma, length, speed)
    dr = scenarios.dryden(p, dt)
    n_keys, n_steps = 32, 40_000

    def run(key):
        words = jax.random.key_data(key)
        key = (words[0], words[1])
        x0 = scenarios.dryden_init(dr, key)

        def body(x, k):
            return scenarios.dryden_step(dr, x, scenarios.normals(key, k, scenarios.DRYDEN_NORMALS, x[0].dtype))

        return jnp.stack(jax.lax.scan(body, x0, jnp.arange(n_steps))[1], axis=-1)

    y = np.asarray(jax.jit(jax.vmap(run))(jax.random.split(jax.random.key(5), n_keys)))  # (keys, steps, 3)
    var = y.reshape(-1, 3).var(axis=0)
    np.testing.assert_allclose(var, sigma**2, rtol=0.05)
    f, s = welch(y, fs=1 / dt, nperseg=4096, axis=1)
    s = s.mean(axis=0)  # (freqs, 3)
    band = (f >= 0.05) & (f <= 5.0)  # two decades below the 100 Hz rate
    for k in range(3):
        db = 10 * np.log10(s[band, k] / psd_dryden(f[band], sigma[k], length[k], speed, k))
        assert np.max(np.abs(db)) < 1.5, (k, db.min(), db.max())


def test_the_noise_hash_is_jax_threefry_and_its_normals_are_standard():
    from jax.extend.random import threefry_2x32

    rng = np.random.default_rng(3)
    k1, k2, x1, x2 = (jnp.asarray(rng.integers(0, 2**32, 1000, dtype=np.uint64).astype(np.uint32)) for _ in range(4))
    ours = scenarios.threefry2x32(k1, k2, x1, x2)
    for i in range(8):  # JAX's hash of one key over a counter array (its own pairing of the words)
        key = jnp.stack([k1[i], k2[i]])
        ref = threefry_2x32(key, jnp.concatenate([x1, x2]))
        mine = scenarios.threefry2x32(k1[i], k2[i], x1, x2)
        assert bool(jnp.all(ref[:1000] == mine[0])) and bool(jnp.all(ref[1000:] == mine[1]))
    assert ours[0].dtype == jnp.uint32
    # the log of exact operations: within 2 ulp of the correctly rounded one over (0, 1]
    for dt, ulp in ((np.float32, 2.0**-23), (np.float64, 2.0**-52)):
        x = np.concatenate([np.geomspace(2.0**-33, 1.0, 20_001), np.linspace(0.5, 1.0, 20_001)]).astype(dt)
        got = np.asarray(exact.log(jnp.asarray(x)), float)
        want = np.log(x.astype(np.float64))
        assert np.max(np.abs(got - want) / np.maximum(np.abs(want), 2.0**-10)) < 2 * ulp
        # and its exp (Dryden and motor constants): within 2 ulp over the normal range
        y = np.linspace(-80.0, 80.0, 40_001).astype(dt)
        got = np.asarray(exact.exp(jnp.asarray(y)), float)
        assert np.max(np.abs(got / np.exp(y.astype(np.float64)) - 1)) < 2 * ulp
    # the normals of many steps of one key: standard (Kolmogorov-Smirnov), pairs uncorrelated
    from scipy import stats

    e = jax.jit(jax.vmap(lambda k: jnp.stack(scenarios.normals((k1[0], k2[0]), k, 4, jnp.float32))))(jnp.arange(50_000))
    e = np.asarray(e, float)
    for col in e.T:
        assert stats.kstest(col, "norm").pvalue > 1e-3
    assert np.max(np.abs(np.corrcoef(e.T) - np.eye(4))) < 4 / math.sqrt(50_000)


def test_named_levels_follow_the_low_altitude_forms():
    sig, length = scenarios.dryden_level("moderate", 6.0)
    h = 6.0 / 0.3048
    assert sig[2] == pytest.approx(0.1 * 30 * 0.514444)  # sigma_w = 0.1 W20
    assert sig[0] == pytest.approx(sig[2] / (0.177 + 0.000823 * h) ** 0.4) and sig[0] == sig[1]
    assert length[2] == pytest.approx(6.0) and length[0] == pytest.approx(h / (0.177 + 0.000823 * h) ** 1.2 * 0.3048)


# ----------------------------------------------------------------------------- gust, motors, latency


def test_one_minus_cos_gust_has_its_peak_and_timing():
    spec = config.load(PAPER, ["sim.dtype='float64'", "wind.gust.peak=3.0", "wind.gust.onset=2.0", "wind.gust.length=0.8", "wind.gust.direction=[0,2,0]"])
    p = config.to_params(spec)
    g = lambda t: scenarios.gust_velocity(p, jnp.asarray(t, float))  # noqa: E731
    assert float(g(2.4).y) == pytest.approx(3.0, abs=1e-12) and float(g(2.4).x) == 0.0
    for t in (0.0, 1.999, 2.0, 2.8, 2.801, 10.0):
        assert float(g(t).y) == pytest.approx(0.0, abs=1e-9)
    assert float(g(2.2).y) == pytest.approx(1.5, abs=1e-12)  # quarter length: half the peak
    ts = np.linspace(2.0, 2.8, 801)
    assert ts[np.argmax([float(g(t).y) for t in ts])] == pytest.approx(2.4)


def test_motor_lag_step_response_is_exact():
    tau, dt = 0.03, 1e-3
    decay, gain = scenarios.motor_constants(jnp.asarray(tau, float), dt)
    u, k = jnp.zeros(4), np.arange(1, 201)
    out, means = [], []
    for _ in k:
        u, mean = scenarios.motor_step(u, jnp.ones(4), decay, gain)
        out.append(float(u[0]))
        means.append(float(mean[0]))
    np.testing.assert_allclose(out, 1 - np.exp(-k * dt / tau), atol=1e-6)
    # the plant gets the period's mean: the exact integral of 1 - e^{-t/tau} over the period
    exact = 1 - tau / dt * (np.exp(-(k - 1) * dt / tau) - np.exp(-k * dt / tau))
    np.testing.assert_allclose(means, exact, atol=1e-9)


def test_a_delayed_open_loop_rollout_is_the_undelayed_one_shifted():
    spec = config.load(PAPER, ["sim.dtype='float64'", "vehicle.com=[0,0,0]", "wind.force=[0,0,0]"])
    p = config.to_params(spec)
    bd, dist = plant.body(p.vehicle), plant.disturbance(p.wind)
    hover = 1.5 * 9.81 / 4
    n, n_delay = 300, 7
    k = jnp.arange(n)
    cmds = hover + 0.05 * jnp.stack([jnp.sin(0.05 * k), jnp.cos(0.03 * k), -jnp.sin(0.02 * k), jnp.zeros(n)], axis=1)
    zero = jnp.zeros(())
    s0 = plant.PlantState(V3(zero, zero, zero), scenarios_quat(), V3(zero, zero, zero), V3(zero, zero, zero))

    def run(delay):
        def body(c, u):
            s, buf = c
            buf, ud = scenarios.delay_push(buf, tuple(u[i] for i in range(4)), delay)
            s, _ = plant.rk4_step(s, ud, bd, dist, "physical", 1e-3)
            return (s, buf), jnp.stack([s.position.x, s.position.y, s.position.z, s.omega.x, s.omega.y])

        h = jnp.asarray(hover)
        return jax.lax.scan(body, (s0, ((h,) * 4,) * 10), cmds)[1]

    plain, delayed = np.asarray(run(0)), np.asarray(run(n_delay))
    np.testing.assert_allclose(delayed[n_delay:], plain[:-n_delay], rtol=0, atol=1e-12)
    np.testing.assert_allclose(delayed[:n_delay], 0.0, atol=1e-12)  # hover: nothing moves until the first command lands


def scenarios_quat():
    from qjax.sim.rotations import Quat

    one, zero = jnp.ones(()), jnp.zeros(())
    return Quat(one, zero, zero, zero)


# ----------------------------------------------------------------------------- payload


def test_payload_changes_mass_and_com_at_its_step_and_keeps_momentum():
    base = ["sim.dtype='float64'", "sim.trace_every=0", "sim.horizon=0.4", "payload.mass=0.3", "payload.position=[0.02,0,-0.08]"]
    rel = config.load(PAPER, base + ["payload.mode='release'", "payload.time=0.2"])
    cfg_rel = rel.sim_config()
    p_rel = config.to_params(rel)
    with_p = scenarios.with_payload(p_rel.vehicle, p_rel.payload)
    assert float(with_p.mass) == pytest.approx(1.8)
    np.testing.assert_allclose(np.asarray(with_p.com), (1.5 * np.array([0.05, 0, 0]) + 0.3 * np.array([0.02, 0, -0.08])) / 1.8)
    import dataclasses

    carried = dataclasses.replace(p_rel, vehicle=with_p)  # the combined vehicle, never released
    none = config.load(PAPER, base[:3]).sim_config()
    half = dataclasses.replace(none, n_steps=200)
    a = rollout_jit(p_rel, dataclasses.replace(cfg_rel, n_steps=200))  # released at step 200 = the end
    b = rollout_jit(carried, half)
    np.testing.assert_allclose(np.asarray(a.position), np.asarray(b.position), rtol=0, atol=1e-14)  # not before its step (to rounding)
    full_rel, full_carried = rollout_jit(p_rel, cfg_rel), rollout_jit(carried, none)
    assert not np.allclose(np.asarray(full_rel.position), np.asarray(full_carried.position), atol=1e-9)  # and at it
    # momentum of vehicle + payload across the event: the state is continuous and the payload
    # leaves with the velocity of its attachment point
    st = plant.PlantState(V3.of(b.position), type(scenarios_quat())(*b.quat), V3.of(b.velocity), V3.of(b.omega))
    p_before, _ = plant.momentum(st, plant.body(with_p))
    p_after, _ = plant.momentum(st, plant.body(p_rel.vehicle))
    from qjax.sim.rotations import quat_to_rot

    v_point = quat_to_rot(st.quat) @ (st.velocity + st.omega.cross(V3.of(p_rel.payload.position)))
    np.testing.assert_allclose(p_before.array(), (p_after + v_point * 0.3).array(), rtol=1e-12)
    # a release after the horizon changes nothing: the rollout is the combined vehicle's
    late = dataclasses.replace(p_rel, payload=dataclasses.replace(p_rel.payload, time=jnp.asarray(5.0)))
    np.testing.assert_allclose(np.asarray(rollout_jit(late, cfg_rel).position), np.asarray(full_carried.position), rtol=0, atol=1e-14)


# ----------------------------------------------------------------------------- sensors


def test_sensor_noise_has_the_asked_statistics_and_independent_keys():
    from qjax import rollout as ro

    spec = config.load(PAPER, ["sim.dtype='float64'", "sensors.noise_std=[0.01, [0.02, 0.03, 0.04], 0.5, 1.0]", "sensors.bias=[0.1, 0, 0, 0]"])
    cfg = spec.sim_config()
    assert cfg.sensors
    p = config.to_params(spec)
    import dataclasses

    def errors(sample):
        q = dataclasses.replace(p, noise=dataclasses.replace(p.noise, sample=jnp.asarray(sample, jnp.uint32)))
        md = ro.model(q, cfg)
        ex = ro.initial_carry(q, cfg, md).extra
        truth = (jnp.zeros(()),) * 12
        return jax.vmap(lambda k: jnp.stack(ro._measure(cfg, md, ro._draw_ahead(cfg, md, ex, k), k, truth)[0]).reshape(4, 3))(jnp.arange(20_000))

    e0, e1 = np.asarray(jax.jit(errors)(0)), np.asarray(jax.jit(errors)(1))
    want_std, want_bias = np.asarray(p.sensors.noise_std), np.asarray(p.sensors.bias)
    np.testing.assert_allclose(e0.mean(0), want_bias, atol=4 * want_std.max() / math.sqrt(20_000))
    np.testing.assert_allclose(e0.std(0), want_std, rtol=0.03)
    r = np.corrcoef(e0[:, 0, 0], e1[:, 0, 0])[0, 1]
    assert abs(r) < 4 / math.sqrt(20_000)  # samples 0 and 1 draw independent noise
    assert not np.array_equal(e0, e1)


def test_a_sensor_period_holds_each_measurement_for_its_periods():
    """sensors.period = 3: the controller sees sample k at steps k, k + 1, k + 2 (zero-order
    hold); with period 1 nothing is held and no measurement is carried."""
    from qjax import rollout as ro

    spec = config.load(PAPER, ["sim.dtype='float64'", "sensors.noise_std=[0.01, 0.01, 0.1, 0.1]", "sensors.period=3"])
    cfg, p = spec.sim_config(), config.to_params(spec)
    assert cfg.sensor_period == 3
    md = ro.model(p, cfg)
    ex = ro.initial_carry(p, cfg, md).extra
    truth = (jnp.zeros(()),) * 12
    seen = []
    for k in range(7):
        y, ex = ro._measure(cfg, md, ex, k, truth)
        seen.append(np.asarray(jnp.stack(y)))
        ex = ro._draw_ahead(cfg, md, ex, k + 1)
    for k in range(7):
        np.testing.assert_array_equal(seen[k], seen[k - k % 3])
    assert not np.array_equal(seen[0], seen[3]) and not np.array_equal(seen[3], seen[6])
    one = config.load(PAPER, ["sensors.noise_std=[0.01, 0.01, 0.1, 0.1]"])
    assert ro.initial_carry(config.to_params(one), one.sim_config()).extra.measurement is None


def test_zero_terms_are_skipped_and_change_nothing(tmp_path):
    """Sensor groups whose std (or walk) is zero draw no normals (SimConfig.sensor_draws), and
    with no quadratic drag its norm is not computed (SimConfig.quadratic_drag): the rollout is
    bit for bit the one that computes everything."""
    import dataclasses

    spec = config.load(PAPER, ["sim.dtype='float32'", "sim.horizon=0.3", "sim.trace_every=0", "sensors.noise_std=[0, 0.01, 0.1, 0]",
                               "sensors.bias_walk=[0, 0, 0.01, 0.01]", "wind.air_velocity=[2.0, 1.0, 0.0]"])  # fmt: skip
    cfg = spec.sim_config()
    assert cfg.sensor_draws == (False, True, True, False, False, False, True, True)
    assert cfg.air and not cfg.quadratic_drag
    p = config.to_params(spec)
    skip = rollout_jit(p, cfg)
    every = rollout_jit(p, dataclasses.replace(cfg, sensor_draws=(True,) * 8, quadratic_drag=True))
    for a, b in zip(jax.tree.leaves(skip), jax.tree.leaves(every)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a swept noise axis turns every noise group on (the drawn values may be > 0)
    f = tmp_path / "s.toml"
    f.write_text(f'base = "{os.path.abspath(PAPER)}"\nn = 2\n[axes."sensors.noise_std"]\ndist = "uniform"\nlow = 0.0\nhigh = 0.01\n')
    assert sampling.load(f).sim_config().sensor_draws == (True,) * 4 + (False,) * 4


# ----------------------------------------------------------------------------- sweeps, replay, gradients

STOCHASTIC = """
n = 4
horizon = 1.0
keep_traces = 0
[set]
"wind.turbulence.level" = "moderate"
"sensors.noise_std" = [0.002, 0.01, 0.1, 0.2]
[axes."wind.turbulence.intensity"]
dist = "uniform"
low = 0.5
high = 1.5
"""


def test_stochastic_sweeps_do_not_depend_on_chunks_and_replay_exactly(tmp_path):
    base = os.path.abspath(PAPER)
    a_file, b_file = tmp_path / "a.toml", tmp_path / "b.toml"
    a_file.write_text(f'base = "{base}"\nchunk_size = 1\n' + textwrap.dedent(STOCHASTIC))
    b_file.write_text(f'base = "{base}"\nchunk_size = 4\n' + textwrap.dedent(STOCHASTIC))
    a = sweep.run(sampling.load(a_file), tmp_path / "a", quiet=True).table
    b = sweep.run(sampling.load(b_file), quiet=True).table
    import pandas as pd

    pd.testing.assert_frame_equal(a, b, check_exact=True)  # bit for bit, not to a tolerance
    assert a.final_position_error_m.nunique() == len(a)  # every rollout saw its own noise
    sw, _ = sweep.from_manifest(tmp_path / "a")
    for s in range(4):  # every draw: a row computed alone once differed by an ulp
        rows = sweep.replay_row(sw, s)
        table = a[a["sample"] == s].set_index("controller")
        for c, row in rows.items():
            assert row["final_position_error_m"] == table.loc[c, "final_position_error_m"], (s, c)
            assert row["ise_position"] == table.loc[c, "ise_position"], (s, c)
    # one controller alone (`qjax replay --controller`): its family runs half the rows, same bits
    alone = sweep.replay_row(sw, 3, ["non_adaptive"])
    assert list(alone) == ["non_adaptive"] and alone["non_adaptive"]["ise_position"] == rows["non_adaptive"]["ise_position"]
    with pytest.raises(ConfigError, match="must be some of the sweep's"):
        sweep.replay_row(sw, 3, ["pid"])
    # a plain rollout_batch of the replayed params (another program) agrees to rounding
    host = batching.replay_params(sw, 2)
    res = jax.device_get(rollout_batch(jax.tree.map(jnp.asarray, host), sw.sim_config()))
    row = a[a["sample"] == 2]
    np.testing.assert_allclose(np.asarray(res.final_position_error, float), row.final_position_error_m.to_numpy(), rtol=1e-5)


def test_gradients_flow_through_a_stochastic_rollout_with_the_key_fixed():
    import dataclasses

    spec = config.load(PAPER, ["sim.dtype='float64'", "sim.trace_every=0", "sim.horizon=0.5", "reference.kind='min_jerk'", "wind.turbulence.level='severe'",
                               "sensors.noise_std=[0.002, 0.01, 0.1, 0.2]"])  # fmt: skip
    cfg = spec.sim_config()
    p = config.to_params(spec)

    def loss(k_pxy):
        g = dataclasses.replace(p.controller.gains, k_pxy=k_pxy)
        q = dataclasses.replace(p, controller=dataclasses.replace(p.controller, gains=g))
        return rollout_jit(q, cfg).metrics.ise_position

    k0 = jnp.asarray(2.0)
    grad = float(jax.jit(jax.grad(loss))(k0))
    h = 1e-5
    fd = (float(loss(k0 + h)) - float(loss(k0 - h))) / (2 * h)
    assert np.isfinite(grad) and grad != 0
    assert grad == pytest.approx(fd, rel=1e-4)


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "override, needle",
    [
        ("wind.turbulence.intensity=-1.0", "wind.turbulence.intensity: Input should be greater than or equal to 0"),
        ("wind.turbulence.length=[-5.0, 5.0, 5.0]", "wind.turbulence.length"),
        ("actuator.tau_m=0.0", "actuator.tau_m: Input should be greater than 0"),
        ("actuator.tau_m=-0.01", "actuator.tau_m"),
        ("actuator.delay_steps=-1", "actuator.delay_steps: Input should be greater than or equal to 0"),
        ("actuator.delay_steps=70000", "actuator.delay_steps"),
        ("actuator.effectiveness=[0.5, 1, 1]", "actuator.effectiveness: needs 4 values"),
        ("wind.gust.onset=100.0", "wind.gust.onset: must lie inside the horizon"),
        ("payload.time=100.0", "payload.time: must lie inside the horizon"),
        # a point mass added to a valid body always leaves the inertia about the new CoM positive
        # definite; the only way to an indefinite one is a negative payload mass
        ("payload.mass=-0.1", "payload.mass: Input should be greater than or equal to 0"),
        ("wind.model='force'", "wind.model: turbulence, gusts, air_velocity and wind steps act through drag"),
        # a setting that its partner leaves without effect was accepted and not simulated
        ("actuator.effectiveness=[0.5, 1, 1, 1]", "actuator.effectiveness: has no effect: actuator.fault_time is inf: set actuator.fault_time"),
        ("actuator.fault_time=1.0", "actuator.fault_time: has no effect: actuator.effectiveness is 1 for every rotor: set actuator.effectiveness"),
        ("wind.step_velocity=[1.0, 0.0, 0.0]", "wind.step_velocity: has no effect: wind.step_time is inf: set wind.step_time"),
        ("wind.step_time=1.0", "wind.step_time: has no effect: wind.step_velocity is 0: set wind.step_velocity"),
        ("wind.step_ramp=0.5", "wind.step_ramp: has no effect: wind.step_time is inf: set wind.step_time"),
    ],
)
def test_bad_scenario_values_name_the_key(override, needle):
    extra = ["wind.gust.peak=2.0"] if "gust" in override else []
    extra += ["payload.mode='release'", "payload.mass=0.5"] if "payload.time" in override else ["payload.mode='release'"] if "payload" in override else []
    extra += ["wind.turbulence.level='light'"] if "model" in override else []
    with pytest.raises(ConfigError) as e:
        config.load(PAPER, [*extra, override])
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_a_wind_step_under_the_force_model_and_inert_partners_in_a_sweep(tmp_path):
    """Under ``wind.model = "force"`` a wind step was ignored without a word; a sweep that draws
    a setting's partner gives it its effect, one that does not is refused naming both files."""
    with pytest.raises(ConfigError, match="wind.model: turbulence, gusts, air_velocity and wind steps act through drag"):
        config.load(PAPER, ["wind.model='force'", "wind.step_time=1.0", "wind.step_velocity=[1.0, 0.0, 0.0]"])
    base = tmp_path / "base.toml"
    base.write_text("[actuator]\neffectiveness = [0.5, 1.0, 1.0, 1.0]\n")
    head = f'base = "{base}"\nn = 4\nhorizon = 1.0\n'
    drawn = tmp_path / "drawn.toml"
    drawn.write_text(head + '[axes."actuator.fault_time"]\ndist = "uniform"\nlow = 0.2\nhigh = 0.8\n')
    assert sampling.load(drawn).features()["rotor_fault"]
    alone = tmp_path / "alone.toml"
    alone.write_text(head + '[axes."vehicle.mass"]\ndist = "relative"\nspread = 0.1\n')
    with pytest.raises(ConfigError, match=rf"^{alone}: {base}: actuator.effectiveness: has no effect: actuator.fault_time is inf"):
        sampling.load(alone)


def test_a_rotor_fault_is_a_weaker_rotor_from_its_time_on():
    """A uniform loss ``e`` from t = 0 flies as a vehicle whose thrust and drag coefficients are
    ``e`` times those the allocation assumes (a second path through the code: the body, not the
    actuator); a fault on one rotor at 0.5 s leaves the flight before it bit for bit."""
    sets = ["sim.dtype='float64'", "sim.horizon=2.0", "sim.trace_every=1"]
    run = lambda *more: rollout_jit(config.to_params(spec := config.load(PAPER, sets + list(more))), spec.sim_config())  # noqa: E731
    faulted = run("actuator.effectiveness=[0.8, 0.8, 0.8, 0.8]", "actuator.fault_time=0.0")
    weaker = run("vehicle.thrust_coeff=0.8", "vehicle.drag_coeff=0.8", "controller.assumed_thrust_coeff=1.0", "controller.assumed_drag_coeff=1.0")
    for a, b in ((faulted.trace.position, weaker.trace.position), (faulted.trace.euler, weaker.trace.euler), (faulted.gamma_z, weaker.gamma_z)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)
    nominal, one = run(), run("actuator.effectiveness=[0.7, 1, 1, 1]", "actuator.fault_time=0.5")
    t = np.asarray(nominal.trace.t)
    before, after = t <= 0.5, t > 0.5 + 1e-9
    assert np.array_equal(np.asarray(nominal.trace.position)[before], np.asarray(one.trace.position)[before])
    assert np.all(np.asarray(nominal.trace.position)[after][:1] != np.asarray(one.trace.position)[after][:1])
    dz = np.asarray(one.trace.position)[:, 2] - np.asarray(nominal.trace.position)[:, 2]
    assert dz[t > 0.6].min() < -1e-4  # the lost thrust drops the vehicle before the law's altitude adaptation answers


def test_final_window_metrics_equal_those_of_the_full_trace():
    sets = ["sim.dtype='float64'", "sim.horizon=0.5", "sim.final_window=0.2", "wind.turbulence.level='light'"]
    from qjax.rollout import summarize

    spec = config.load(PAPER, sets + ["sim.trace_every=1"])
    cfg = spec.sim_config()
    p = config.to_params(spec)
    r = rollout_jit(p, cfg)
    e = np.asarray(r.trace.position_error)[-200:]  # |e_p| at the 200 steps of the window
    s = summarize(r, cfg)
    assert float(s["final_window_rms_m"]) == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-12)
    assert float(s["final_window_max_m"]) == pytest.approx(e.max(), rel=1e-12)
    assert float(s["final_window_p95_m"]) == pytest.approx(np.percentile(e, 95), rel=1e-12)
    # without traces the window is a scan segment of its own, sampled for the p95: same numbers
    cfg0 = config.load(PAPER, sets + ["sim.trace_every=0"]).sim_config()
    s0 = summarize(rollout_jit(p, cfg0), cfg0)
    for k in ("final_window_rms_m", "final_window_max_m", "final_window_p95_m", "min_altitude_m"):
        assert float(s0[k]) == pytest.approx(float(s[k]), rel=1e-9), k
