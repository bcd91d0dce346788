"""The controller family: tracking against derived bounds, the feedforward at zero error,
integral action, the full law's mass estimate, and bad input."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import PAPER

from qjax import config, controllers
from qjax.config import ConfigError
from qjax.controllers.common import Measured
from qjax.rollout import rollout_mixed, summarize
from qjax.sim import analysis, reference
from qjax.sim.params import GRAVITY
from qjax.sim.rotations import M3, V3, attitude

NAMES = list(controllers.BUILTIN)
NOMINAL = ["sim.dtype='float64'", "wind.force=[0,0,0]", "vehicle.com=[0,0,0]", "controller.mass_estimate=1.5", "sim.trace_every=0"]
CIRCLE = ["reference.kind='circle'", "reference.centre=[0,0,1]", "reference.radius=1.0", "reference.period=6.283185307179586"]


def _run(spec, names):
    params = config.stack([config.to_params(spec, n) for n in names])
    cfg = spec.sim_config()
    res = rollout_mixed(params, cfg, [controllers.family_of(n) for n in names])
    return res, {k: np.asarray(v) for k, v in summarize(res, cfg).items()}


def test_every_controller_tracks_the_circle_as_its_linearised_loop_predicts():
    """1 m radius, 2 pi s period, no wind, CoM at O_b, true mass; the vehicle starts at rest on
    the circle (1 m/s off its velocity). The bound per controller is the steady |e_p| of its
    linearised loop (qjax.sim.analysis.circle_tracking_rms): 0.506 m for the reduced law (no
    feedforward; its CoM estimate acts as an attitude integral), 0.909 m without adaptation,
    0.148 m for the PID (acceleration feedforward, but the attitude PD lags), and 0 for the laws
    with full feedforward, which must stay under 1 cm."""
    spec = config.load(PAPER, NOMINAL + CIRCLE + ["initial.position=[1,0,1]", "sim.horizon=80.0", "sim.final_window=6.283"])
    _, s = _run(spec, NAMES)
    for i, name in enumerate(NAMES):
        pred = analysis.circle_tracking_rms(name, config.to_params(spec, name))
        rms = s["final_window_rms_m"][i]
        if name in ("adaptive_full", "geometric", "geometric_integral"):
            assert pred == pytest.approx(0.0, abs=1e-12) and rms <= 0.01, name
        else:
            assert pred > 0.1 and abs(rms - pred) <= 0.03 * pred, (name, rms, pred)


def _flat_attitude(kind, ref_p, yaw_mode):
    """R(t) from (p'', psi) by ZYX angles (a construction of its own, not the controllers')."""

    def rot(t):
        r = reference.evaluate(kind, ref_p, t, yaw_mode)
        n = r.acceleration.array() + jnp.array([0.0, 0.0, GRAVITY])
        n = n / jnp.linalg.norm(n)
        c, s = jnp.cos(r.yaw), jnp.sin(r.yaw)
        phi = jnp.arcsin(s * n[0] - c * n[1])
        theta = jnp.arctan2(c * n[0] + s * n[1], n[2])
        cf, sf, ct, st = jnp.cos(phi), jnp.sin(phi), jnp.cos(theta), jnp.sin(theta)
        rz = jnp.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        ry = jnp.array([[ct, 0, st], [0, 1.0, 0], [-st, 0, ct]])
        rx = jnp.array([[1.0, 0, 0], [0, cf, -sf], [0, sf, cf]])
        return rz @ ry @ rx

    def omega(t):
        w = rot(t).T @ jax.jacfwd(rot)(t)
        return jnp.array([w[2, 1], w[0, 2], w[1, 0]])

    return rot, omega


@pytest.mark.parametrize("name", ["geometric", "adaptive_full"])
@pytest.mark.parametrize("kind,yaw_mode", [("figure8", "tangent"), ("circle", "constant")])
def test_at_zero_error_the_feedforward_wrench_is_commanded_exactly(name, kind, yaw_mode):
    spec = config.load(PAPER, NOMINAL + CIRCLE + [f"reference.kind='{kind}'", "reference.period=4.0", "reference.radius=1.3"])
    p = config.to_params(spec, name)
    fam = controllers.family(controllers.family_of(name))
    rot, omega = _flat_attitude(kind, p.reference, yaw_mode)
    m, j = 1.5, np.asarray(p.controller.inertia)
    for t in (0.7, 2.9):
        t = jnp.asarray(t)
        r = reference.evaluate(kind, p.reference, t, yaw_mode)
        acc = np.asarray(r.acceleration.array()) + [0, 0, GRAVITY]
        w, dw = np.asarray(omega(t)), np.asarray(jax.jacfwd(omega)(t))
        moment = j * dw + np.cross(w, j * w)
        assert np.linalg.norm(moment) > 1e-3  # the check is not trivial
        rm = M3.of(rot(t))
        meas = Measured(r.position, r.velocity, attitude(rm), V3.of(jnp.asarray(w)), rm)
        ref_at = lambda s: reference.evaluate(kind, p.reference, s, yaw_mode)  # noqa: E731
        cmd, _ = fam.control(fam.initial_state(p.controller), fam.law(p.controller), r, meas, 1e-3, ref_at, t)
        assert abs(float(cmd.z) - m * np.linalg.norm(acc)) < 1e-9
        np.testing.assert_allclose([float(cmd.k), float(cmd.m), float(cmd.n)], moment, rtol=0, atol=1e-9)


WIND = ["sim.horizon=150.0", "wind.force=[1.0,-0.6,0.4]", "reference.yaw_deg=20.0"]


def test_pid_removes_a_constant_wind_offset_and_leaves_an_attitude_error_for_a_com_offset():
    """Constant wind, CoM at O_b: the integral removes the offset and becomes the wind force.
    With a CoM offset and no CoM estimate, the position offset still goes (the integral tilts the
    thrust), but the attitude error that holds the gravity moment ~ m g |r| / k_p stays; it and
    the integral are the equilibrium of qjax.sim.analysis.steady_state (which the non-adaptive
    law's offset tests pin down). Its slowest mode is lightly damped (-0.086 +- 1.64j, see
    analysis.horizontal_loop), hence the long horizon."""
    sets = [s for s in NOMINAL if not s.startswith(("wind", "vehicle.com"))] + WIND + ["sim.trace_every=100"]
    for com in ([0, 0, 0], [0.05, 0.02, 0]):
        spec = config.load(PAPER, sets + [f"vehicle.com={com}"])
        res, s = _run(spec, ["pid"])
        p = config.to_params(spec, "pid")
        ss = analysis.steady_state(p)
        assert s["final_position_error_m"][0] < 1e-3
        np.testing.assert_allclose(s["gamma_xy_hat"][0], np.asarray(ss["gamma_xy_hat"]), rtol=0, atol=2e-3)
        att_err = np.asarray(res.trace.euler_d[0, -1] - res.trace.euler[0, -1])[:2]
        np.testing.assert_allclose(att_err, np.asarray(ss["attitude_error"]), rtol=0.02, atol=1e-5)
        if com[0] == 0:
            np.testing.assert_allclose(s["gamma_xy_hat"][0], [1.0, -0.6], atol=2e-3)
            assert np.abs(att_err).max() < 1e-5
        else:
            r = np.hypot(*com[:2])
            assert np.linalg.norm(att_err) == pytest.approx(1.5 * GRAVITY * r / 40.0, rel=0.05)


def test_adaptive_full_learns_the_mass_on_a_tracking_trajectory_not_in_a_hover():
    sets = NOMINAL + ["controller.mass_estimate=1.2", "wind.force=[0.5,-0.3,0.2]", "sim.horizon=60.0", "initial.position=[1,0,1]"]
    _, circle = _run(config.load(PAPER, sets + CIRCLE + ["sim.final_window=6.283"]), ["adaptive_full"])
    _, hover = _run(config.load(PAPER, sets + ["reference.position=[1,0,1]"]), ["adaptive_full"])
    assert circle["mass_hat_kg"][0] == pytest.approx(1.5, rel=0.01)
    assert circle["final_window_rms_m"][0] < 0.01
    assert abs(hover["mass_hat_kg"][0] - 1.5) > 0.05  # a hover does not excite the mass


@pytest.mark.parametrize(
    "sets,key",
    [
        (["sim.controllers=['adaptive','lqr']"], "sim.controllers"),
        (["pid.lambda_xy=1.0"], "pid.lambda_xy: not a gain of this controller; allowed: k_p, k_d, k_i, i_max"),
        (["geometric.k_rc=1.0"], "geometric.k_rc: not a gain"),
        (["reference.kind='circle'", "reference.period=0.0"], "reference.period: Input should be greater than 0"),
        (["reference.kind='circle'", "reference.radius=-1.0"], "reference.radius: Input should be greater than 0"),
    ],
)
def test_bad_controller_input_is_one_line_naming_the_key(sets, key):
    with pytest.raises(ConfigError) as e:
        config.load(PAPER, sets)
    assert key in str(e.value) and "\n" not in str(e.value)


def test_static_dispatch_keeps_rows_in_order_and_families_apart():
    """A mixed batch comes back in row order and equals each family run on its own. Every
    program holds two rows or more, as a sweep's do (qjax.study.sweep.MIN_ROWS_PER_DEVICE: XLA's
    code for one row rounds differently; on AVX-512, geometric's float64 error moved an ulp)."""
    spec = config.load(PAPER, NOMINAL + ["sim.horizon=0.5"])
    names = ["pid", "adaptive", "geometric", "non_adaptive", "geometric_integral"]
    mixed, _ = _run(spec, names * 2)
    for i, n in enumerate(names):
        alone, _ = _run(spec, [n, n])
        for j in (0, 1):
            assert float(mixed.final_position_error[i + j * len(names)]) == float(alone.final_position_error[j]), n
    cfg = dataclasses.replace(spec.sim_config(), controller="lqr")
    with pytest.raises(ValueError, match="sim.controller: unknown family 'lqr'"):
        rollout_mixed(config.stack([config.to_params(spec)]), cfg, ["lqr"])


def _metrics(name, sets):
    spec = config.load(PAPER, ["sim.horizon=3.0", "sim.trace_every=0", "sim.dtype='float64'", f"sim.controllers=['{name}']", *sets], alone=False)
    res, _ = _run(spec, [name])
    return np.concatenate([np.ravel(np.asarray(x, float)) for x in jax.tree.leaves(res.metrics)])


def test_a_variants_idle_gains_change_nothing_and_act_in_the_variant_that_uses_them():
    """``Variant.idle`` (a sweep refuses an axis idle in every listed controller): each built-in
    variant's idle gains, scaled up, leave its flight the same bit for bit, and change the
    flight of a variant of the same law that uses them (so a wrong declaration fails here)."""
    checked = 0
    for name in NAMES:
        law = controllers.spec_of(name)
        users = [v for v in law.variants if v != name and not law.variants[v].idle]
        for path in law.idle_paths(law.variants[name]):
            table, gain = path.removeprefix("controller.").split(".")
            default = np.max(np.asarray(law.tables[table].model_fields[gain].default, float))
            sets = [f"{table}.{gain}={0.01 if gain == 'i_max' else 3.0 * default}"]  # i_max: small, so that the clamp acts
            assert np.array_equal(_metrics(name, sets), _metrics(name, []), equal_nan=True), (name, path)
            assert users and not np.array_equal(_metrics(users[0], sets), _metrics(users[0], [])), (users, path)
            checked += 1
    assert checked == 4  # non_adaptive: k_gamma_xy, k_rc; geometric: k_i, i_max
