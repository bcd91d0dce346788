"""Failure probabilities: the standard-normal map, the rare-event estimators on limit states with
a known answer and against OpenTURNS, and qjax's own limit state against its closed form."""

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.special import ndtr

from qjax import cli
from qjax.errors import ConfigError
from qjax.study import distributions as s
from qjax.study import rare, standard

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import openturns as ot

ot.Log.Show(ot.Log.NONE)

AXES = {
    "box": (s.Uniform(dist="uniform", low=[0.0, 1.0], high=[2.0, 3.0]), (2,)),
    "normal": (s.Normal(dist="normal", mean=1.0, std=0.5), ()),
    "cut": (s.Normal(dist="normal", mean=1.0, std=0.5, low=0.2, high=1.5), ()),
    "spread": (s.Relative(dist="relative", spread=0.1), ()),
    "rel_std": (s.Relative(dist="relative", std=0.1), ()),
    "wind": (s.Horizontal(dist="horizontal", magnitude={"dist": "uniform", "low": 0.5, "high": 1.5}), (3,)),
    "disk": (s.Disk(dist="disk", radius=0.05), (3,)),
    "ball": (s.Disk(dist="ball", radius=0.05), (3,)),
    "heading": (s.Horizontal(dist="horizontal", magnitude={"dist": "fixed", "value": 1.0}), (3,)),
    "flat": (s.Normal(dist="normal", mean=[0.0, 0.0, 0.0], std=[0.3, 0.0, 0.3]), (3,)),
}
BASES = {"box": [0, 0], "normal": 0, "cut": 0, "spread": 1.5, "rel_std": 1.5, "wind": [0, 0, 0.3], "disk": [0, 0, 0.01], "ball": [0, 0, 0],
         "heading": [0, 0, 0], "flat": [0, 0, 0]}  # fmt: skip


def test_the_standard_normal_map_round_trips_and_its_jacobian_is_its_derivative():
    t = standard.Transform(AXES, BASES)
    assert t.dim == 16 and "flat[1]" not in t.names  # a zero-width component has no coordinate
    u = np.random.default_rng(0).standard_normal((300, t.dim))
    x, jac = t.forward(u)
    assert np.abs(t.inverse(x) - u).max() < 1e-9
    h = 1e-6
    for path, sl in t.slices.items():
        for j in range(sl.start, sl.stop):
            up, um = u.copy(), u.copy()
            up[:, j] += h
            um[:, j] -= h
            fd = (t.forward(up)[0][path] - t.forward(um)[0][path]).reshape(len(u), -1) / (2 * h)
            assert np.abs(fd - jac[path][:, :, j - sl.start]).max() < 1e-6 * max(1.0, np.abs(fd).max()), (path, j)


def test_standard_normals_map_to_the_sweeps_own_laws_and_to_openturns_rosenblatt():
    from scipy.stats import ks_2samp

    t = standard.Transform(AXES, BASES)
    rng = np.random.default_rng(1)
    x, _ = t.forward(rng.standard_normal((20_000, t.dim)))
    for path, (dist, shape) in AXES.items():
        drawn = s.draw_values(np.random.default_rng(2), dist, shape, np.asarray(BASES[path], float), 20_000).reshape(20_000, -1)
        mapped = x[path].reshape(20_000, -1)
        for k in range(mapped.shape[1]):
            if np.std(drawn[:, k]) > 0:
                assert ks_2samp(mapped[:, k], drawn[:, k]).pvalue > 1e-4, (path, k)
    # the elementwise laws: u = Phi^-1(F(x)), as OpenTURNS's iso-probabilistic transformation has it
    joint = ot.JointDistribution([ot.Uniform(0.0, 2.0), ot.Normal(1.0, 0.5), ot.TruncatedNormal(1.0, 0.5, 0.2, 1.5)])
    pts = np.array(joint.getSample(200))
    mine = standard.Transform({k: AXES[k] for k in ("normal", "cut")} | {"u": (s.Uniform(dist="uniform", low=0.0, high=2.0), ())},
                              {"normal": 0, "cut": 0, "u": 0}).inverse({"u": pts[:, 0], "normal": pts[:, 1], "cut": pts[:, 2]})  # fmt: skip
    theirs = np.array(joint.getIsoProbabilisticTransformation()(pts))
    assert np.abs(mine[:, [2, 0, 1]] - theirs).max() < 1e-8


def _linear(beta, a):
    a = np.asarray(a, float) / np.linalg.norm(a)
    return lambda: rare.LimitState(lambda u: beta - u @ a, len(a), lambda u: (beta - u @ a, -np.tile(a, (len(u), 1))))


@pytest.mark.parametrize("beta", [3.0, 4.75, 6.0])
def test_every_estimator_covers_a_linear_limit_state_in_90_percent_of_50_runs(beta):
    """P = Phi(-beta) exactly. FORM is exact and SORM adds nothing (zero curvature); the 95 %
    intervals of importance sampling and subset simulation (small sizes: 512 to 2048, and 500 per level)
    and of Monte-Carlo (beta = 3) must cover the truth in at least 45 of 50 independent runs."""
    truth = float(ndtr(-beta))
    make = _linear(beta, [0.6, 0.8, 0.0])
    hits = {"is": 0, "subset": 0, "mc": 0}
    for run in range(50):
        rng = np.random.default_rng(run)
        ls = make()
        f = rare.form(ls, rng.standard_normal((2, 3)))
        assert f["p"] == pytest.approx(truth, rel=1e-9) and len(f["design_points"]) == 1
        if run == 0:
            so = rare.sorm_all(ls, f)
            assert so["p"] == pytest.approx(truth, rel=1e-6) and np.abs(so["points"][0]["curvatures"]).max() < 1e-6
        for name, est in (("is", lambda: rare.importance(ls, f["design_points"], rng, 0.1, 2048, batch=512)),
                          ("subset", lambda: rare.subset(ls, rng, 500, 0.1, 0.3, 6000))):  # fmt: skip
            e = est()
            hits[name] += e["ci"][0] <= truth <= e["ci"][1]
            assert 0 < e["rollouts"] <= (2048 if name == "is" else 6000)
        if beta == 3.0:
            e = rare.monte_carlo(ls, rng, 0.5, 20_000, batch=5000)
            hits["mc"] += e["ci"][0] <= truth <= e["ci"][1]
    assert hits["is"] >= 45 and hits["subset"] >= 45, hits
    assert beta != 3.0 or hits["mc"] >= 45, hits


def test_form_and_sorm_equal_openturns_on_a_curved_limit_state():
    expr = "3.5 - (u0+u1)/sqrt(2) + 0.08*(u0-u1)^2 + 0.05*u2^2 - 0.03*u0*u2"
    f = ot.SymbolicFunction(["u0", "u1", "u2"], [expr])
    grad = ot.SymbolicFunction(["u0", "u1", "u2"], [expr]).getGradient()
    value = lambda u: np.array(f(u)).ravel()  # noqa: E731
    ls = rare.LimitState(value, 3, lambda u: (value(u), np.array([np.array(grad.gradient(p)).ravel() for p in u])))
    mine = rare.form(ls, np.array([[0.1, 0.0, 0.0], [0.0, 0.2, 0.1]]), tol=1e-7)
    so = rare.sorm_all(ls, mine, step=1e-4)
    solver = ot.AbdoRackwitz()
    solver.setStartingPoint([0.0, 0.0, 0.0])
    for tol in (solver.setMaximumAbsoluteError, solver.setMaximumRelativeError, solver.setMaximumResidualError, solver.setMaximumConstraintError):
        tol(1e-12)  # its defaults stop 2.6e-3 from the optimality condition
    event = ot.ThresholdEvent(ot.CompositeRandomVector(f, ot.RandomVector(ot.Normal(3))), ot.LessOrEqual(), 0.0)
    algo = ot.SORM(solver, event)
    algo.run()
    r = algo.getResult()
    assert mine["beta"] == pytest.approx(r.getHasoferReliabilityIndex(), rel=1e-9)
    assert np.allclose(mine["design_points"][0]["u"], np.array(r.getStandardSpaceDesignPoint()), atol=1e-6)
    assert so["p"] == pytest.approx(r.getEventProbabilityBreitung(), rel=1e-4)
    assert so["p_hohenbichler"] == pytest.approx(r.getEventProbabilityHohenbichler(), rel=1e-4)
    assert sorted(so["points"][0]["curvatures"]) == pytest.approx(sorted(np.array(r.getSortedCurvatures())[1:]), abs=1e-5)


@pytest.mark.parametrize("beta", [3.0, 4.75])
def test_openturns_nais_on_the_batched_limit_state_finds_a_linear_limit_states_probability(beta):
    from qjax.study import reliability

    calls = []
    ls = _linear(beta, [0.6, 0.8, 0.0])()
    value = ls.value_fn
    ls.value_fn = lambda u: calls.append(len(u)) or value(u)
    e = reliability.nais(ls, 0, 0.1, 20_000)
    truth = float(ndtr(-beta))
    assert abs(e["p"] - truth) <= 3 * e["cov"] * truth and e["rollouts"] == sum(calls) <= 20_000
    assert min(calls) == 2000  # one batch per adaptation level


def test_form_keeps_both_design_points_of_a_two_sided_failure():
    value = lambda u: 3.0 - np.abs(u[:, 0])  # noqa: E731
    ls = rare.LimitState(value, 2, lambda u: (value(u), np.stack([-np.sign(u[:, 0]), np.zeros(len(u))], 1)))
    f = rare.form(ls, np.array([[1.0, 0.5], [-1.0, -0.2], [2.0, 0.0]]))
    assert len(f["design_points"]) == 2 and f["p"] == pytest.approx(2 * ndtr(-3.0), rel=1e-9)
    assert sorted(round(p["u"][0], 9) for p in f["design_points"]) == [-3.0, 3.0]


def test_a_sampling_estimators_rollouts_are_a_whole_number_after_fractional_gradients():
    """Regression: the rollouts spent were one float sum, a gradient row counted as its
    fractional cost, so that plain Monte-Carlo after FORM reported 1999.9999999999998 rollouts
    (``qjax reliability --method form,mc --budget 2000``) and its budget was a float compare."""
    value = lambda u: 2.0 - u[:, 0]  # noqa: E731
    ls = rare.LimitState(value, 2, lambda u: (value(u), np.tile([-1.0, 0.0], (len(u), 1))), grad_cost=4.368476962126268)
    f = rare.form(ls, np.array([[0.1, 0.0], [0.3, 0.2], [0.7, -0.1]]))
    assert f["rollouts"] == pytest.approx(ls.grad_rows * 4.368476962126268 + ls.runs) and f["rollouts"] != int(f["rollouts"])
    mc = rare.monte_carlo(ls, np.random.default_rng(0), 0.01, 2000, batch=700)
    assert type(mc["rollouts"]) is int and mc["rollouts"] == mc["samples"] == 2000 and mc["failures"] > 0

def test_form_on_a_flat_limit_state_stays_finite_and_gives_up():
    """Regression: a failure that never happens (``qjax reliability --threshold 1e30``) has a
    flat limit state; HL-RF's step was ~1e300 long, no step passed the line search, the
    shortest was taken anyway, the iterates ran off to inf and NaN (rollouts evaluated there),
    and the figure's axes raised (a traceback after every rollout had run)."""
    value = lambda u: np.full(len(u), 1e30)  # noqa: E731
    ls = rare.LimitState(value, 3, lambda u: (value(u), np.zeros_like(u)), record=10_000)
    f = rare.form(ls, np.array([[0.5, 0.0, 0.0], [0.0, -1.0, 0.2]]))
    assert f["design_points"] == [] and f["converged"] == 0 and math.isnan(f["p"])
    u, _ = ls.seen()
    assert np.all(np.isfinite(u)) and f["iterations"] == [0, 0] and f["rollouts"] == 2  # given up at the first gradient
    # where a step is finite but no halving of it lowers the merit, the start stays where it is and
    # is given up: it took the shortest step anyway, 60 times over (151 rollouts, out to |u| = 5e5)
    value = lambda u: 1.0 + 1e-3 * u[:, 0] ** 2  # noqa: E731  (no failure; its HL-RF steps overshoot)
    ls = rare.LimitState(value, 1, lambda u: (value(u), 2e-3 * u))
    f = rare.form(ls, np.array([[1e-3]]), halvings=2)
    assert f["design_points"] == [] and f["iterations"] == [0] and f["rollouts"] == 3  # the gradient, then two halvings


@pytest.mark.parametrize("args, needle", [
    (["--requirement", "x_within", "--method", "form,magic"], "--method: unknown magic; allowed: form, sorm, is, subset, nais, mc"),
    (["--requirement", "x_within", "--target-cov", "0"], "--target-cov: must be in (0, 1), got 0.0"),
    (["--requirement", "x_within", "--budget", "3"], "--budget: must be a whole number of rollouts in [16, 10000000]"),
    (["--metric", "final_position_error"], "--threshold: --metric final_position_error needs a finite threshold"),
    (["--metric", "final_position_error", "--threshold", "nan"], "--threshold: --metric final_position_error needs a finite threshold"),
    (["--requirement", "nope"], "--requirement: 'nope' is not a [[requirement]] of the sweep"),
    (["--requirement", "x_within", "--metric", "ise"], "--requirement / --metric: give exactly one"),
    # the sweep draws no noise, so every sample's key gave the same rollouts (range: the next test)
    (["--requirement", "x_within", "--noise-sample", "5000"], "--noise-sample: has no effect: the sweep draws no noise"),
    (["--requirement", "x_within", "--noise-sample", "0"], "--noise-sample: has no effect: the sweep draws no noise"),
    (["--requirement", "x_within", "--seed", "-1"], "--seed: must be a whole number in [0, 4294967295], got -1"),  # was numpy's traceback, and an empty --out
    (["--requirement", "x_within", "--level-size", "1"], "--level-size: must be a whole number in [100, 1000000], got 1"),
    (["--requirement", "x_within", "--starts", "65"], "--starts: must be a whole number in [1, 64], got 65"),
    # every rollout fails a threshold <= 0 (FORM compiled, then ran until it was stopped), and in
    # float32 1e39 was inf: nothing failed, and subset simulation ran to its budget
    (["--metric", "final_position_error", "--threshold", "-1"], "--threshold: must be > 0 (final_position_error is >= 0, so a threshold of -1 fails"),
    (["--metric", "ise", "--threshold", "1e39"], "--threshold: 1e+39 is beyond float32's range (0 or 1.175e-38 <= |x| <= 3.403e+38)"),
    (["--requirement", "x_within", "--method", "form,is,form"], "--method: form listed twice (each method runs once)"),
    # accepted and used by none of the methods asked for
    (["--requirement", "x_within", "--method", "mc", "--kernel", "acs"], "--kernel: has no effect: it is used by subset alone, and --method is mc"),
    (["--requirement", "x_within", "--method", "form,sorm", "--budget", "5000"], "--budget: has no effect: it is used by is, subset, nais or mc, and --method is form,sorm"),
    (["--requirement", "x_within", "--method", "subset", "--starts", "8"], "--starts: has no effect: it is used by form, sorm or is, and --method is subset"),
    (["--requirement", "x_within", "--threshold", "0.3"], "--threshold: has no effect with --requirement"),
    # given at its default, it was taken as not given, since the check compared it with a copy of the defaults
    (["--requirement", "x_within", "--method", "mc", "--kernel", "mma"], "--kernel: has no effect: it is used by subset alone, and --method is mc"),
])  # fmt: skip
def test_bad_reliability_input_is_one_line_and_leaves_nothing(tmp_path, capsys, args, needle):
    out = tmp_path / "out"
    assert cli.main(["reliability", "sweeps/reliability_offset.toml", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()


def test_a_noisy_sweeps_noise_sample_is_checked_against_its_draws(tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["reliability", "sweeps/turbulence.toml", "--metric", "ise", "--threshold", "1", "--noise-sample", "100000000", "--out", str(out)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "--noise-sample: must be a sample of the sweep in [0, " in err and len(err.splitlines()) == 1 and not out.exists()


def test_the_estimator_options_defaults_are_stated_once_and_the_help_names_them():
    """The defaults of --starts, --level-size, --kernel, --target-cov and --budget were written
    in four places (the check of unused options, run, estimate and the command line)."""
    import inspect

    from qjax.study import reliability as rel

    actions = {a.dest: a for a in cli.build_parser().verbs["reliability"]._actions}
    for key, default in rel.DEFAULTS.items():
        assert actions[key].default is None and f"(default {default})" in actions[key].help, key
        assert inspect.signature(rel.run).parameters[key].default is None
        assert inspect.signature(rel.estimate).parameters[key].default == default


def test_a_limit_state_pads_its_calls_to_few_sizes_and_little():
    """Each estimator's batch was padded to its own next power of two, up to 4096: a cold run
    compiled a program per size, and 3000 Monte-Carlo rows ran 1096 padding rows. Now every
    size is a power of two from 8 to 512, or 4096, and above 512 rows less than 512 are padding."""
    from qjax.study import reliability as rel

    allowed = {8 << i for i in range(7)} | {rel.CHUNK}
    for n in range(1, 3 * rel.CHUNK + 2, 7):
        calls = rel._calls(n)
        assert sum(rows for rows, _ in calls) == n and all(0 < rows <= m and m in allowed for rows, m in calls), n
        pad = sum(m for _, m in calls) - n
        assert pad < (rel.SPLIT if n > rel.SPLIT else max(8, n)), (n, calls)
    assert rel._calls(3000) == [(512, 512)] * 5 + [(440, 512)] and rel._calls(4000) == [(4000, 4096)]


def test_a_discrete_axis_is_refused_naming_it(tmp_path):
    with pytest.raises(ConfigError, match=r"axes.mass: a choice axis has no density to map to standard normals.*make it fixed"):
        standard.Transform({"mass": (s.Choice(dist="choice", values=[1.0, 2.0]), ())}, {"mass": 1.0}, "s.toml")


def test_the_offset_probability_equals_its_closed_form_from_the_cli(tmp_path):
    """sweeps/reliability_offset.toml: P = 2 Phi(-0.45 k / 0.3) with k = w / e from
    qjax.analysis.steady_state. FORM finds both design points at w_x = -+0.45 k; every sampling
    estimator's CI covers the truth; the report page and figure are written. The file is flown
    at a 4 ms control period rather than its 1 ms: the steady state, and so the closed form, does
    not depend on it, and its 20 s flights (a slow transient) then take a quarter of the time.
    (2026-12-24: every estimate and interval the same to the printed digits as at 1 ms, FORM
    1.7e-4 from the truth against 1.5e-4; the test alone 50 s against 97 s.)"""
    import dataclasses

    import jax.numpy as jnp

    from qjax import config
    from qjax.sim import analysis

    spec = config.load("configs/paper.toml", ["sim.dtype='float64'", "vehicle.com=[0.0,0.0,0.0]", "controller.mass_estimate=1.5"])
    p = config.to_params(spec, "non_adaptive")
    e = float(analysis.steady_state(dataclasses.replace(p, wind=dataclasses.replace(p.wind, force=jnp.asarray([1.0, 0.0, 0.0]))))["position_error"][0])
    w_star = 0.45 / e
    truth = 2 * ndtr(-w_star / 0.3)
    out, sweep_file = tmp_path / "rel", tmp_path / "offset.toml"
    text = Path("sweeps/reliability_offset.toml").read_text()
    sweep_file.write_text(text.replace('base = "../configs/paper.toml"', f'base = "{Path("configs/paper.toml").resolve()}"')
                          .replace("[set]", '[set]\n"sim.dt" = 0.004'))  # fmt: skip
    assert sweep_file.read_text().count('"sim.dt" = 0.004') == 1
    assert cli.main(["reliability", str(sweep_file), "--requirement", "x_within", "--method", "form,sorm,is,subset,mc",
                     "--budget", "3000", "--target-cov", "0.2", "--level-size", "500", "--out", str(out)]) == 0  # fmt: skip
    r = json.loads((out / "reliability.json").read_text())
    est = r["estimates"]
    assert est["form"]["p"] == pytest.approx(truth, rel=2e-3) and est["sorm"]["p"] == pytest.approx(truth, rel=2e-3)
    points = sorted(d["params"]["wind.force"][0] for d in est["form"]["design_points"])
    assert points == pytest.approx([-w_star, w_star], rel=1e-3) and len(points) == 2
    for name in ("is", "subset", "mc"):
        assert est[name]["ci"][0] <= truth <= est[name]["ci"][1], (name, est[name]["p"], est[name]["ci"])
        assert est[name]["rollouts"] <= 3000 + 4096
    html = (out / "reliability.html").read_text()
    assert "How likely is a failure?" in html and "reliability.png" in html and (out / "reliability.png").stat().st_size > 10_000
    assert math.isclose(est["form"]["design_points"][0]["importance"]["wind.force[0]"], 1.0, rel_tol=1e-6)


def test_a_failure_that_is_no_rare_event_says_why_sorm_and_is_did_not_run(tmp_path, capsys):
    """Regression: when the median draw fails, FORM has no design point; it printed "P = nan",
    and the requested SORM and importance sampling were left out of the output without a word."""
    import pathlib

    base = pathlib.Path("configs/paper.toml").resolve()
    sweep = tmp_path / "s.toml"
    sweep.write_text(f'base = "{base}"\nn = 16\nhorizon = 0.5\ncontrollers = ["non_adaptive"]\n[[requirement]]\nname = "near"\n'
                     'formula = "G[0.2,0.4](pos_err < 5)"\n[axes."wind.force"]\ndist = "horizontal"\n'
                     'magnitude = { dist = "uniform", low = 0.0, high = 400.0 }\n')  # fmt: skip
    out = tmp_path / "rel"
    assert cli.main(["reliability", str(sweep), "--requirement", "near", "--method", "form,sorm,is", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    r = json.loads((out / "reliability.json").read_text())
    assert list(r["estimates"]) == ["form"] and r["estimates"]["form"]["design_points"] == []
    assert "the origin (every coordinate at its median) fails already" in r["estimates"]["form"]["note"]
    assert set(r["skipped"]) == {"sorm", "is"} and "P = nan" not in printed
    assert printed.count("not run, it starts from a design point, and FORM found none") == 2
    assert (out / "reliability.html").read_text().count("not run: it starts from a design point") == 2


def test_a_result_without_design_points_gets_its_figure_and_page(tmp_path):
    """Regression: with Monte-Carlo alone (no FORM, so no design point) the figure raised a
    TypeError after every rollout had run, and nothing was written."""
    from qjax.study import reliability, report, storage

    rng = np.random.default_rng(0)
    u = rng.standard_normal((500, 3))
    ls = rare.LimitState(lambda x: 2.0 - x[:, 0], 3)
    result = {"failure": "x > 2", "controller": "adaptive", "coordinates": ["a[0]", "a[1]", "b[0]"], "conditioned_on": "nothing",
              "sweep_file": "s.toml", "estimates": {"mc": rare.monte_carlo(ls, rng, 0.2, 4096)}}  # fmt: skip
    result["figure"] = reliability.figure(result, (u, 2.0 - u[:, 0]), tmp_path / "reliability.png")
    assert result["figure"] == "reliability.png" and (tmp_path / "reliability.png").stat().st_size > 10_000
    storage.write_json(result, tmp_path / "reliability.json")
    html = report.reliability_page(tmp_path).read_text()
    assert "Monte-Carlo (Clopper-Pearson)" in html and "Design points" not in html


def test_forward_mode_gives_worst_and_the_limit_state_the_reverse_gradient(tmp_path):
    """Forward mode (one jvp per tangent, ``objectives.forward_mode``) is the cheaper derivative
    of a narrow batch, so ``qjax worst`` and the limit state's gradient take it there
    (``objectives.forward_cheaper``). It must be the same derivative: each is checked against
    reverse mode, on a sweep with a vector, a disk and a scalar axis, in float64."""
    import jax.numpy as jnp

    from qjax import config
    from qjax.study import batch as batching
    from qjax.study import objectives, reliability, sampling, worst

    body = ('base = "{}"\nn = 8\nseed = 3\nhorizon = 0.3\ncontrollers = ["adaptive"]\n[set]\n"sim.dtype" = "float64"\n'
            '[axes."wind.force"]\ndist = "horizontal"\nmagnitude = {{ dist = "uniform", low = 0.0, high = 1.5 }}\n'
            '[axes."vehicle.com"]\ndist = "disk"\nradius = 0.05\n[axes."vehicle.mass"]\ndist = "relative"\nspread = 0.1\n'
            ).format(Path(config.MAIN_SWEEP).parent.parent / "configs" / "paper.toml")
    (tmp_path / "s.toml").write_text(body)
    sw = sampling.load(tmp_path / "s.toml")
    sw1, _, cfg, sup, _, _ = worst._problem(sw, "ise", None, 3.0, 25)
    values, host, _ = batching.draw_batch_at(sw1, np.arange(4))
    batch, scales, u, _, objective, mode = worst._programs(cfg, "ise", sup, values, host)
    assert mode == "forward"  # 4 starts, 7 tangents: the cheaper one
    grads = {}
    for mode in ("forward", "reverse"):
        vg = worst.gradient_program(cfg, "ise", u, scales, mode)
        (value, (vals, _, _)), grads[mode] = vg(u, batch)
        assert float(value) == pytest.approx(float(objective(u, batch)[0]), rel=1e-12)
    for p in u:
        np.testing.assert_allclose(grads["forward"][p], grads["reverse"][p], rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(grads["reverse"][p]))))
    assert any(float(jnp.max(jnp.abs(g))) > 0 for g in grads["forward"].values())
    pb = reliability.problem(sw, "ise", 1.0)
    rows = np.random.default_rng(0).standard_normal((5, pb.transform.dim))
    out = {mode: reliability.limit_state(pb, mode).grad_fn(rows) for mode in ("forward", "reverse")}
    np.testing.assert_allclose(out["forward"][0], out["reverse"][0], rtol=1e-13)  # two programs: the last bits may differ
    np.testing.assert_allclose(out["forward"][1], out["reverse"][1], rtol=1e-9, atol=1e-12 * np.abs(out["reverse"][1]).max())
    assert objectives.forward_cheaper(4, 7) and objectives.forward_cheaper(4096, 1) and not objectives.forward_cheaper(1024, 4)
