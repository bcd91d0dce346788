"""Worst cases by gradient, stress boundaries, and sensitivity (gradient and Sobol')."""

import dataclasses
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qjax import cli, config
from qjax.sim import analysis
from qjax.study import sampling, sensitivity, stress, worst

PAPER = os.path.abspath("configs/paper.toml")


def _sweep(tmp_path, body, name="s.toml"):
    path = tmp_path / name
    path.write_text(f'base = "{PAPER}"\n' + body)
    return path


WORST = """n = 4096
seed = 3
horizon = 10.0
controllers = ["non_adaptive"]
[axes."wind.force"]
dist = "horizontal"
magnitude = { dist = "uniform", low = 0.0, high = 1.5 }
[axes."vehicle.com"]
dist = "disk"
radius = 0.05
"""


def test_worst_finds_the_baseline_offsets_analytic_maximum_with_less_budget_than_monte_carlo(tmp_path):
    """The non-adaptive law's steady offset (qjax.analysis) over |w| <= 1.5 N, |r| <= 5 cm is
    largest with the wind at its bound and the CoM at its bound, pointing so that the two add:
    0.8845 m (Newton through the plant, max over the wind direction). qjax worst must come within
    1 % of it; plain Monte-Carlo needs 1 / P(offset >= 0.99 max) draws on average to get as close,
    P from the small-angle closed form over 2e6 draws of the same distributions."""
    sw = sampling.load(_sweep(tmp_path, WORST))
    r = worst.search(sw, "final_position_error", budget=768, log=lambda *_: None)
    spec = config.load(PAPER, ["sim.dtype='float64'"])
    p = config.to_params(spec, "non_adaptive")
    psi = float(p.reference.yaw)
    best = 0.0
    for a in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        w = 1.5 * np.array([np.cos(a), np.sin(a), 0.0])
        wi = -0.05 * w[:2] / 1.5  # Rz(psi) r anti-aligned with the wind
        rc = np.array([np.cos(psi) * wi[0] + np.sin(psi) * wi[1], -np.sin(psi) * wi[0] + np.cos(psi) * wi[1], 0.0])
        q = dataclasses.replace(p, wind=dataclasses.replace(p.wind, force=jnp.asarray(w)), vehicle=dataclasses.replace(p.vehicle, com=jnp.asarray(rc)))
        best = max(best, float(analysis.steady_state(q)["position_error_norm"]))
    assert best == pytest.approx(0.8845, abs=2e-4)
    assert 0.99 * best <= r["value"] <= 1.005 * best
    assert r["used"] <= r["budget"] and r["gradient_cost_rollouts"] >= 1.0
    # Monte-Carlo: the closed form on the sweep's own distributions
    rng = np.random.default_rng(0)
    m = 2_000_000
    mag, th = 1.5 * rng.uniform(size=m), rng.uniform(0, 2 * np.pi, m)
    rr, ph = 0.05 * np.sqrt(rng.uniform(size=m)), rng.uniform(0, 2 * np.pi, m)
    k = (1.5 * 9.81) ** 2 / 40.0
    w = np.stack([mag * np.cos(th), mag * np.sin(th)], 1)
    rc = np.stack([rr * np.cos(ph), rr * np.sin(ph)], 1)
    ri = np.stack([np.cos(psi) * rc[:, 0] - np.sin(psi) * rc[:, 1], np.sin(psi) * rc[:, 0] + np.cos(psi) * rc[:, 1]], 1)
    off = np.linalg.norm(w - k * ri, axis=1) / 2.0
    hit = np.mean(off >= 0.99 * off.max())
    assert 1 / hit > r["budget"]  # Monte-Carlo needs more draws than the whole search budget
    assert r["monte_carlo_same_budget"]["max"] < 0.99 * best
    assert "qjax run" in r["replay"] and "sim.noise_sample=" in r["replay"]


def test_stress_recovers_a_known_boundary_within_its_ci(tmp_path):
    """The non-adaptive offset with the CoM at O_b is exactly w / (k_pxy lambda_xy); with
    k_pxy ~ N(2, 0.1) the rate of |offset| <= 2 cm is Phi((2 - w / (lambda tol)) / 0.1): the 50 %
    boundary is at 0.04 N and the 95 % one at (2 - 1.645 * 0.1) * 0.02 = 0.03671 N."""
    body = """n = 64
seed = 5
horizon = 20.0
controllers = ["non_adaptive"]
on_invalid = "resample"
[set]
"vehicle.com" = [0.0, 0.0, 0.0]
"reference.yaw_deg" = 0.0
[axes."wind.force"]
dist = "fixed"
value = [1.0, 0.0, 0.0]
[axes."gains.k_pxy"]
dist = "relative"
std = 0.05
"""
    out = tmp_path / "out"
    r = stress.run(str(_sweep(tmp_path, body)), "wind.force", str(out), 0.02, 0.06, levels=8, n=32, rounds=2, log=lambda *_: None)
    b = r["controllers"]["non_adaptive"]["boundaries"]
    truth = {"0.5": 0.04, "0.95": (2 - 0.1 * 1.6448536269514722) * 0.02}
    for q, want in truth.items():
        assert b[q]["ci_low"] <= want <= b[q]["ci_high"], (q, b[q], want)
        assert b[q]["ci_high"] - b[q]["ci_low"] < 0.004
    assert (out / "stress.png").stat().st_size > 10_000 and (out / "stress.csv").is_file()


def test_sobol_indices_of_the_ishigami_function_match_the_analytic_values(tmp_path):
    """Through the sweep's own Saltelli path (design, mapping through the axes, SALib analysis),
    with the Ishigami function standing in for the rollout: S1 = (0.3139, 0.4424, 0),
    ST = (0.5576, 0.4424, 0.2437) for a = 7, b = 0.1."""
    axes = {"reference.yaw": (-math.pi, math.pi), "reference.start_yaw": (-math.pi, math.pi), "reference.duration": (1.0, 1.0 + 2 * math.pi)}
    body = 'n = 16384\nsampling = "saltelli"\ncontrollers = ["adaptive"]\n[set]\n"reference.kind" = "min_jerk"\n' + "".join(
        f'[axes."{p}"]\ndist = "uniform"\nlow = {lo}\nhigh = {hi}\n' for p, (lo, hi) in axes.items()
    )  # three axes a min-jerk reference reads (an axis no rollout reads is refused); x3 = duration - 1 - pi
    sw = sampling.load(_sweep(tmp_path, body))
    assert sw.n_samples == 16384 * 5
    values, _ = sampling.draw(sw, np.arange(sw.n_samples))
    x1, x2, x3 = values["reference.yaw"], values["reference.start_yaw"], values["reference.duration"] - 1.0 - math.pi
    y = np.sin(x1) + 7 * np.sin(x2) ** 2 + 0.1 * x3**4 * np.sin(x1)
    s = sensitivity.sobol_indices(sw.axes, y, resamples=100)
    np.testing.assert_allclose(s.S1, [0.3139, 0.4424, 0.0], atol=0.02)
    np.testing.assert_allclose(s.ST, [0.5576, 0.4424, 0.2437], atol=0.02)


def test_gradient_sensitivity_agrees_with_central_finite_differences(tmp_path):
    body = """n = 3
horizon = 0.3
controllers = ["adaptive"]
[set]
"sim.dtype" = "float64"
"reference.kind" = "min_jerk"
"reference.duration" = 2.0
"actuator.effectiveness" = [0.8, 1.0, 1.0, 1.0]
[axes."wind.force"]
dist = "horizontal"
magnitude = { dist = "uniform", low = 0.2, high = 1.0 }
[axes."vehicle.mass"]
dist = "relative"
spread = 0.1
[axes."actuator.fault_time"]
dist = "uniform"
low = 0.05
high = 0.25
"""
    sw = sampling.load(_sweep(tmp_path, body))
    df = sensitivity.gradient(sw, "adaptive", 3, "ise", checkpoint_every=0)
    fault = df[df.parameter == "actuator.fault_time"]  # a step at a period: no gradient, where it was reported as a measured 0
    assert len(fault) == 1 and fault.mean_abs_gradient.isna().all() and fault.sensitivity.isna().all() and df.mean_abs_gradient.notna().sum() == 3
    from qjax.rollout import rollout
    from qjax.study import batch as batching

    idx = np.arange(3)
    values, _ = sampling.draw(sw, idx)
    batch = jax.tree.map(jnp.asarray, batching.params_for(sw, values, idx))
    cfg = sw.sim_config()
    f = jax.jit(lambda b: jax.vmap(rollout, in_axes=(0, None))(b, cfg).metrics.ise_position)
    h = 1e-6

    def moved(v, kind, d):  # the wind drawn as magnitude and direction: move one of them
        v = np.array(v, float)
        if kind is None:
            return v + d
        r, t = np.hypot(v[:, 0], v[:, 1]), np.arctan2(v[:, 1], v[:, 0])
        r, t = (r + d, t) if kind == "magnitude" else (r, t + np.radians(d))
        v[:, 0], v[:, 1] = r * np.cos(t), r * np.sin(t)
        return v

    every = sampling.draw(sw, np.arange(sw.n_samples))[0]
    for path, kind, name in (("wind.force", "magnitude", "wind.force.magnitude"), ("wind.force", "direction", "wind.force.direction_deg"),
                             ("vehicle.mass", None, "vehicle.mass")):  # fmt: skip
        grads = [np.asarray(f(batching.insert(batch, {path: jnp.asarray(moved(values[path], kind, d))}))) for d in (h, -h)]
        fd = (grads[0] - grads[1]) / (2 * h)
        w = np.asarray(every[path], float).reshape(3, -1)
        spread = (w[:, 0] if kind is None else np.hypot(w[:, 0], w[:, 1]) if kind == "magnitude" else np.degrees(np.arctan2(w[:, 1], w[:, 0]))).std()
        row = df[df.parameter == name].iloc[0]
        assert row.mean_abs_gradient == pytest.approx(np.mean(np.abs(fd)), rel=1e-5), name
        assert row.sensitivity == pytest.approx(np.mean(np.abs(fd)) * spread, rel=1e-5)


@pytest.mark.parametrize("mode", ["forward", "reverse"])
def test_the_controllers_of_one_family_share_one_compiled_gradient(tmp_path, monkeypatch, mode):
    """The main job's gradient sensitivity compiled its gradient once per controller (the batch
    was a constant of the program): adaptive and non_adaptive now share one, in either mode
    (forward for a narrow batch, objectives.forward_cheaper)."""
    from qjax.study import objectives

    monkeypatch.setattr(objectives, "forward_cheaper", lambda *a: mode == "forward")
    body = """n = 4
horizon = 0.05
controllers = ["adaptive", "non_adaptive"]
[axes."vehicle.mass"]
dist = "relative"
spread = 0.1
"""
    sw = sampling.load(_sweep(tmp_path, body))
    program = sensitivity._forward_program if mode == "forward" else sensitivity._gradient_program
    program.cache_clear()
    a, b = (sensitivity.gradient(sw, c, 4, "ise", checkpoint_every=0) for c in ("adaptive", "non_adaptive"))
    assert program().cache_size() == 1
    assert a.mean_abs_gradient.iloc[0] != b.mean_abs_gradient.iloc[0]  # each ran its own batch


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["stress", "{s}", "--axis", "wind.torque", "--out", "{o}"], "--axis: 'wind.torque' is not an axis of this sweep; allowed: wind.force, vehicle.com"),
        (["worst", "{s}", "--metric", "settling_time", "--out", "{o}"], "--metric: 'settling_time' is not differentiable"),
        (["worst", "{s}", "--budget", "0", "--out", "{o}"], "--budget: must be a whole number of rollouts in [1, 1000000], got 0"),
        (["worst", "{s}", "--budget", "-5", "--out", "{o}"], "--budget"),
    ],
)
def test_bad_study_input_is_one_line(tmp_path, capsys, argv, needle):
    s = _sweep(tmp_path, WORST)
    code = cli.main([a.format(s=s, o=tmp_path / "o") for a in argv])
    err = capsys.readouterr().err.strip()
    assert code == 2 and needle in err and "\n" not in err and "Traceback" not in err
