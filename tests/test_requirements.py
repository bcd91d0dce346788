"""Requirements in STL: the robustness streamed in the scan against rtamt's offline
discrete-time monitor on the same rollout's recorded signals, the smooth robustness's gradient
against central differences, negation, and the one-line errors."""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qjax import config
from qjax.errors import ConfigError
from qjax.rollout import rollout, summarize

with warnings.catch_warnings():  # antlr4 (rtamt's parser runtime) imports the deprecated typing.io
    warnings.simplefilter("ignore", DeprecationWarning)
    import rtamt  # the test extra's independent monitor

DT, HORIZON = 0.001, 0.3  # 300 samples: the paper's step, its fast transient (rtamt's offline monitor is O(samples x window))
# each signal's thresholds drawn across the range it sweeps in these 0.3 s (so atoms flip inside windows)
SIGNALS = {"pos_err": (1.67, 1.74), "tilt": (0.0, 10.0), "altitude": (0.0, 0.09), "err_x": (0.989, 1.0), "speed": (0.0, 0.57), "rate": (0.0, 88.0)}


def _random_state(rng, depth):
    if depth == 0 or rng.random() < 0.4:
        s = rng.choice(list(SIGNALS))
        lo, hi = SIGNALS[s]
        op = rng.choice(["<", "<=", ">", ">="])
        c = round(float(rng.uniform(lo, hi)), 4)
        return f"{s} {op} {c}", f"({s} {op} {c})"
    return _combine(rng, lambda: _random_state(rng, depth - 1), [("&", "and"), ("|", "or")])


def _combine(rng, child, ops):
    """``!`` of one random child, or a random binary operator of ``ops`` on two (qjax's and rtamt's text)."""
    (a, ra), (b, rb) = child(), child()
    kind = rng.integers(len(ops) + 1)
    if kind == 0:
        return f"!({a})", f"(not {ra})"
    op, rop = ops[kind - 1]
    return f"({a}) {op} ({b})", f"({ra} {rop} {rb})"


def _random_formula(rng, depth=3, budget=None):
    """qjax's text and rtamt's for one random formula: boolean combinations and G / F / U
    nested up to ``depth`` levels, random intervals whose look-ahead fits in ``budget`` samples."""
    budget = int(HORIZON / DT) - 1 if budget is None else budget
    if depth == 0 or budget < 2 or rng.random() < 0.25:
        return _random_state(rng, 2)
    if rng.random() < 0.35:
        return _combine(rng, lambda: _random_formula(rng, depth - 1, budget), [("&", "and"), ("|", "or"), ("->", "implies")])
    b = int(rng.integers(1, budget + 1)) if depth == 1 else int(rng.integers(1, max(2, budget // 2)))
    a = int(rng.integers(0, b + 1))
    kind = rng.choice(["G", "F", "U"])
    f, rf = _random_formula(rng, depth - 1, budget - b)
    ta, tb = f"{a * DT:.3f}", f"{b * DT:.3f}"
    if kind == "U":
        g, rg = _random_formula(rng, depth - 1, budget - b)
        return f"({f}) U[{ta},{tb}] ({g})", f"({rf} until[{a},{b}] {rg})"
    word = {"G": "always", "F": "eventually"}[kind]
    return f"{kind}[{ta},{tb}] ({f})", f"({word}[{a},{b}] {rf})"


# a program of a hundred random requirements runs 300 steps, and its compile is most of the
# test's time: XLA's cheapest optimisation compiles it a third faster, and XLA's older fusion
# emitters, which emit its thousands of small fusions at a lower cost each, 2.5 times faster
# again (31.7 s -> 12.8 s for one hundred, the same results bit for bit). The monitor and the
# recorded signals it is checked against come from the same program.
QUICK = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True, "xla_cpu_use_fusion_emitters": False}


def _run(formulas, beta=10.0, overrides=None):
    raw = {"sim": {"dtype": "float64", "horizon": HORIZON, "trace_every": 1, "controllers": ["adaptive"]},
           "requirement": [{"name": f"r{i}", "formula": f, "temperature": beta} for i, f in enumerate(formulas)], **(overrides or {})}  # fmt: skip
    spec = config.validate(raw)
    cfg = spec.sim_config()
    p = config.to_params(spec, "adaptive")
    return jax.jit(rollout, static_argnums=1).lower(p, cfg).compile(QUICK)(p), cfg


def _rtamt(text: str, signals: dict) -> float:
    spec = rtamt.StlDiscreteTimeSpecification()
    for name in signals:
        spec.declare_var(name, "float")
    spec.spec = text
    spec.parse()
    data = {"time": list(range(len(next(iter(signals.values())))))}
    data.update({k: [float(x) for x in v] for k, v in signals.items()})
    return float(spec.evaluate(data)[0][1])


def test_streamed_robustness_equals_rtamt_on_300_random_formulas():
    """About half of the formulas nest temporal operators (G[a,b] F[0,c] ..., up to three levels)."""
    rng = np.random.default_rng(2026)
    pairs = [_random_formula(rng) for _ in range(300)]
    checked = 0
    for start in range(0, len(pairs), 100):  # one compile per hundred requirements
        chunk = pairs[start:start + 100]
        res, cfg = _run([f for f, _ in chunk])
        signals = {k: np.asarray(v) for k, v in res.trace.signals.items()}
        s = summarize(res, cfg)
        for i, (text, rtext) in enumerate(chunk):
            used = {k: v for k, v in signals.items() if k in rtext}
            want = _rtamt(rtext, used)
            assert float(s[f"req.r{i}"]) == pytest.approx(want, abs=1e-12), (text, rtext)
            checked += 1
    assert checked == 300


def test_a_formula_and_its_negation_have_opposite_robustness():
    rng = np.random.default_rng(5)
    texts = [_random_formula(rng)[0] for _ in range(16)]
    res, cfg = _run(texts + [f"!({t})" for t in texts])
    s = summarize(res, cfg)
    for i in range(16):
        assert float(s[f"req.r{i}"]) == -float(s[f"req.r{i + 16}"])
        assert float(s[f"req.r{i}.smooth"]) == pytest.approx(-float(s[f"req.r{i + 16}.smooth"]), rel=1e-12, abs=1e-12)


def test_smooth_robustness_gradient_matches_central_differences():
    """d(smooth robustness)/d(mass estimate, wind) by jax.grad through the whole rollout, with
    nested operators (rings) and a top-level until."""
    formula = ("G[0.1,0.2] (F[0,0.09] (pos_err < 1.72)) & F[0,0.25](tilt > 5) | (altitude > 0.01) U[0.05,0.25] (speed > 0.4)"
               " | G[0,0.1] ((tilt > 1) U[0,0.05] (rate > 30))")
    spec = config.validate({"sim": {"dtype": "float64", "horizon": HORIZON, "trace_every": 0, "controllers": ["adaptive"]},
                            "requirement": [{"name": "r", "formula": formula, "temperature": 5.0}]})  # fmt: skip
    cfg = dataclasses.replace(spec.sim_config(), clip_grad="exact")  # the step's first commands clip the rotors
    p0 = config.to_params(spec, "adaptive")

    def smooth(x):
        c = dataclasses.replace(p0.controller, gamma_z0=x[0])
        w = dataclasses.replace(p0.wind, force=p0.wind.force.at[0].set(x[1]))
        return rollout(dataclasses.replace(p0, controller=c, wind=w), cfg).requirements[0][1]

    x0 = jnp.array([float(p0.controller.gamma_z0), 0.5])
    g = jax.jit(jax.grad(smooth))(x0)
    f = jax.jit(smooth)
    for j, h in ((0, 1e-4), (1, 1e-4)):
        e = jnp.zeros(2).at[j].set(h)
        fd = (f(x0 + e) - f(x0 - e)) / (2 * h)
        assert float(g[j]) == pytest.approx(float(fd), rel=1e-5, abs=1e-9)
    assert float(jnp.abs(g).max()) > 0


@pytest.mark.parametrize(
    "formula, needle",
    [
        ("G[0,0.5](pos_er < 1)", "requirement.r.formula: column 10: unknown signal 'pos_er'"),
        ("G[0,0.2] F (pos_err < 1)", "requirement.r.formula: column 10: F inside another operator needs an interval"),
        ("G[0,2](pos_err < 1)", "requirement.r.formula: column 1: interval [0, 2] s reaches past the horizon (0.299 s)"),
        ("G[0,0.0005](pos_err < 1)", "requirement.r.formula: column 1: 0.0005 s is not a whole number of control periods"),
        ("(pos_err < 1", "requirement.r.formula: column 13: expected ')' at the end"),
        ("pos_err = 1", "requirement.r.formula: column 9: unexpected character '='"),
        ("(pos_err < 1) U (pos_err < 2)", "requirement.r.formula: column 17: U needs an interval: f U[a,b] g"),  # was a TypeError
        ("G[0,0.2](pos_err < 1) U", "requirement.r.formula: column 24: U needs an interval: f U[a,b] g"),
        ("G[0,1e308](pos_err < 1)", "requirement.r.formula: column 1: 1e+308 s reaches past the horizon"),  # was an OverflowError
        ("G[0,0.2](pos_err < 1e400)", "requirement.r.formula: column 20: 1e400 is not a finite number"),  # was accepted as inf
        ("G[0,0.2](pos_err < 1e39)", "requirement.r.formula: 1e+39 is beyond float32's range (0 or 1.175e-38 <= |x| <= 3.403e+38)"),
        ("(" * 64 + "pos_err < 1" + ")" * 64, "requirement.r.formula: column 65: nested deeper than 64 operators"),  # was a RecursionError
        ("!" * 1900 + "(pos_err < 1)", "requirement.r.formula: column 65: nested deeper than 64 operators"),
    ],
)
def test_bad_formulas_are_one_line_naming_the_requirement_and_column(formula, needle):
    with pytest.raises(ConfigError) as e:
        config.validate({"sim": {"horizon": HORIZON}, "requirement": [{"name": "r", "formula": formula}]}, "c.toml")
    assert str(e.value).startswith("c.toml: " + needle) and "\n" not in str(e.value)


def test_a_sweeps_bad_requirement_is_refused_naming_the_sweep_not_its_base(tmp_path):
    """A sweep's own [[requirement]] was refused as "s.toml: configs/paper.toml: requirement.r...",
    which sent the reader to the base config, where no such requirement is."""
    from qjax.study import sampling

    base = config.Path(__file__).resolve().parent.parent / "configs" / "paper.toml"
    path = tmp_path / "s.toml"
    path.write_text(f'base = "{base}"\nn = 2\nhorizon = 0.3\n[[requirement]]\nname = "r"\nformula = "G[0,2](pos_err < 1)"\n'
                    '[axes."wind.force"]\ndist = "horizontal"\nmagnitude = { dist = "uniform", low = 0.0, high = 1.0 }\n')  # fmt: skip
    with pytest.raises(ConfigError) as e:
        sampling.load(path)
    assert str(e.value) == f"{path}: requirement.r.formula: column 1: interval [0, 2] s reaches past the horizon (0.299 s)"
    path.write_text(path.read_text().replace("G[0,2]", "G[0,0.2]").replace("[[requirement]]", '[set]\n"vehicle.mass" = -1.0\n[[requirement]]'))
    with pytest.raises(ConfigError) as e:  # a key of the base config, set by the sweep, names the sweep's [set]
        sampling.load(path)
    assert str(e.value) == f"{path}: set: vehicle.mass: Input should be greater than 0 (got -1.0)"


def test_no_requirement_compiles_nothing_in():
    spec = config.validate({"sim": {"horizon": HORIZON}})
    assert spec.sim_config().requirements == ()


def test_a_requirement_is_a_sweeps_criterion_and_gets_its_report_section(tmp_path):
    from qjax.study import report, sampling, sweep

    path = tmp_path / "s.toml"
    path.write_text(f'base = "{config.Path(__file__).resolve().parent.parent / "configs" / "paper.toml"}"\nn = 6\nhorizon = 3.0\n'
                    'criterion = "requirement:close"\ncontrollers = ["adaptive", "non_adaptive"]\nkeep_traces = 1\n'
                    '[[requirement]]\nname = "close"\nformula = "G[2,2.999](pos_err < 0.6) & G(tilt < 40)"\n'
                    '[axes."wind.force"]\ndist = "horizontal"\nmagnitude = { dist = "uniform", low = 0.0, high = 1.5 }\n')  # fmt: skip
    sw = sampling.load(path)
    t = sweep.run(sw, tmp_path / "out", quiet=True).table
    ran = t.status.isin(["ok", "not_settled"])
    assert (t.converged == (ran & (t["req.close"] > 0))).all() and 0 < t.converged.sum() < len(t)  # both verdicts occur
    report.build(tmp_path / "out")
    req = config.Path(tmp_path / "out" / "requirements.csv").read_text()
    assert "close,adaptive,6," in req and "Requirements" in (tmp_path / "out" / "report.html").read_text()
    with pytest.raises(ConfigError, match="criterion: 'requirement:nope' names no \\[\\[requirement\\]\\]; the requirements: close"):
        sampling.load(path.write_text(path.read_text().replace("requirement:close", "requirement:nope")) and path)


def test_worst_refuses_an_unknown_requirement_in_one_line():
    from qjax.study import objectives

    with pytest.raises(ConfigError, match=r"^--requirement: 'nope' is not a \[\[requirement\]\] of the sweep; its requirements: track$"):
        objectives.check_metric("requirement:nope", ["track"])
    assert objectives.column_of("requirement:track") == "req.track" and objectives.true_value("requirement:track", {"req.track": 0.25}) == -0.25


def test_worst_compares_a_requirement_with_monte_carlo_on_the_same_sign(tmp_path):
    """Regression: the same-budget Monte-Carlo of ``qjax worst --requirement`` took the largest
    robustness (the safest draw) for the worst; it must take the smallest, as the ascent does."""
    from qjax.study import batch, sampling, worst

    path = tmp_path / "s.toml"
    path.write_text(f'base = "{config.Path(__file__).resolve().parent.parent / "configs" / "paper.toml"}"\nn = 16\nhorizon = 2.0\n'
                    'controllers = ["non_adaptive"]\n[[requirement]]\nname = "near"\nformula = "G[1,1.999](pos_err < 1.0)"\n'
                    '[axes."wind.force"]\ndist = "horizontal"\nmagnitude = { dist = "uniform", low = 0.0, high = 1.5 }\n')  # fmt: skip
    sw = sampling.load(path)
    cfg = dataclasses.replace(sw.sim_config(), controller="adaptive")
    mc = worst.monte_carlo(sw, cfg, "requirement:near", 16)
    _, host, _ = batch.draw_batch(sw, np.arange(16))
    res = jax.vmap(rollout, in_axes=(0, None))(jax.tree.map(jnp.asarray, host), cfg)
    robustness = np.asarray(summarize(res, cfg)["req.near"])
    assert mc["max"] == pytest.approx(-robustness.min()) and mc["sample"] == int(robustness.argmin())
    # the search's baseline: its first draws are the Monte-Carlo phase's (here 5), the rest run
    # through the phase's program in chunks of its size, the last one padded (10 + 1 of 5)
    status = np.asarray(res.status)

    def run(b):  # the phase's forward pass gives the true value and the status last
        s = summarize(jax.vmap(rollout, in_axes=(0, None))(b, cfg), cfg)
        return -s["req.near"], s["status"]

    reused = worst.monte_carlo(sw, cfg, "requirement:near", 16, seen=(run, -robustness[:5], status[:5]))
    assert reused["sample"] == mc["sample"] and reused["diverged"] == mc["diverged"] == 0
    np.testing.assert_allclose(reused["running_max"], mc["running_max"], rtol=1e-6)


def test_tunes_loss_takes_a_hinge_on_a_requirements_smooth_robustness():
    from qjax import tune

    spec = config.validate({"sim": {"dtype": "float64", "horizon": HORIZON, "trace_every": 0, "controllers": ["adaptive"]},
                            "requirement": [{"name": "near", "formula": "G[0.1,0.299](pos_err < 1.72)"}]})  # fmt: skip
    cfg = spec.sim_config()
    batch = config.stack([config.to_params(spec, "adaptive")] * 2)
    theta = {"k_pxy": jnp.log(jnp.float64(2.0))}
    plain = tune.LossSpec()
    hinged = tune.LossSpec(requirement="near", requirement_margin=0.5, requirement_weight=3.0)
    res = jax.jit(jax.vmap(rollout, in_axes=(0, None)), static_argnums=1)(tune.with_gains(batch, theta, "adaptive"), cfg)
    smooth = res.requirements[0][1]
    value_and_grad = jax.jit(jax.value_and_grad(tune.batch_loss), static_argnums=(2, 3))  # one compile per loss
    (v_plain, g_plain), (v_hinged, g_hinged) = (value_and_grad(theta, batch, cfg, loss) for loss in (plain, hinged))
    want = float(v_plain) + 3.0 * float(jnp.mean(jnp.maximum(0.5 - smooth, 0.0)))
    assert float(v_hinged) == pytest.approx(want, rel=1e-12) and float(jnp.max(0.5 - smooth)) > 0
    assert np.isfinite(float(g_hinged["k_pxy"])) and float(g_hinged["k_pxy"]) != float(g_plain["k_pxy"])


def test_stress_refuses_an_unknown_requirement_before_computing(tmp_path):
    from qjax.study import stress

    path = tmp_path / "s.toml"
    path.write_text(f'base = "{config.Path(__file__).resolve().parent.parent / "configs" / "paper.toml"}"\nn = 4\nhorizon = 1.0\n'
                    '[axes."wind.force"]\ndist = "horizontal"\nmagnitude = { dist = "uniform", low = 0.0, high = 1.5 }\n')  # fmt: skip
    with pytest.raises(ConfigError, match="criterion: 'requirement:nope' names no \\[\\[requirement\\]\\]; the requirements: \\(none\\)"):
        stress.run(str(path), "wind.force", str(tmp_path / "out"), requirement="nope")
    assert not (tmp_path / "out").exists()


def test_memory_per_rollout_is_the_nested_windows_not_the_horizon():
    """stl.memory counts what the carry holds: 6 scalars per top-level operator plus 2 per
    sample of each nested window, the same for any horizon."""
    from qjax.rollout import start
    from qjax.sim import stl

    formula = "G[0,0.2] (F[0,0.03] (pos_err < 1.7)) & (tilt < 9) U[0,0.1] (G[0.01,0.02] (speed > 0.1))"
    sizes = []
    for horizon in (0.3, 0.6):
        spec = config.validate({"sim": {"dtype": "float64", "horizon": horizon, "trace_every": 0}, "requirement": [{"name": "r", "formula": formula}]})
        cfg = spec.sim_config()
        carry = start(config.to_params(spec, "adaptive"), cfg)
        held = sum(int(np.size(x)) for x in jax.tree.leaves(carry.extra.monitor))
        assert held == stl.memory(spec.requirements()[0][1], cfg.dt, cfg.n_steps)
        sizes.append(held)
    assert sizes[0] == sizes[1] == 6 + 2 * 31 + 6 + 2 * 11 + 2 * 20  # G and U at the top; F's ring, G's ring, the delay of U's left side


def test_worst_falsifies_a_requirement_that_monte_carlo_with_the_same_budget_satisfies():
    """sweeps/falsify.toml: the adaptive law's error after 4 s stays under 0.335 m in 1024 plain
    Monte-Carlo draws, but not in the corner of the supports the falsifier ascends to. The point
    found is re-flown with a full trace and checked without the STL monitor."""
    from qjax.study import batch, sampling, worst

    sw = sampling.load("sweeps/falsify.toml")
    r = worst.search(sw, "requirement:settled_after_4s", budget=1024, log=lambda *_: None)
    assert r["found_by"] == "gradient ascent" and r["value"] > 0 > r["monte_carlo_same_budget"]["max"]
    assert r["used"] <= r["budget"] == r["monte_carlo_same_budget"]["n"]
    _, host, _ = batch.draw_batch_at(sw, np.array([r["start_sample"]]))
    p = batch.insert(jax.tree.map(jnp.asarray, host), {k: jnp.asarray([v], jnp.float32) for k, v in r["params"].items()})
    cfg = dataclasses.replace(sw.sim_config(trace_every=1), controller="adaptive")
    tr = jax.vmap(rollout, in_axes=(0, None))(p, cfg).trace
    t, err = np.asarray(tr.t[0]), np.asarray(tr.position_error[0])
    window = (t >= 4.0 - 1e-6) & (t <= 9.9 + 1e-6)
    assert err[window].max() - 0.335 == pytest.approx(r["value"], abs=1e-5)
