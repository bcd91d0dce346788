"""Gradients through whole rollouts, and the tuning loop."""

import dataclasses
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qjax import bench, config, tune
from qjax.config import ConfigError

BASE = os.path.abspath("configs/paper.toml")


def tune_file(tmp_path, body="", sweep_extra=""):
    sweep = tmp_path / "perturb.toml"
    sweep.write_text(f"""
base = "{BASE}"
n = 4
[set]
"reference.kind" = "min_jerk"
"reference.duration" = 2.0
{sweep_extra}
[axes."wind.force"]
dist = "horizontal"
magnitude = {{ dist = "uniform", low = 0.2, high = 1.0 }}
[axes."vehicle.com"]
dist = "disk"
radius = 0.04
""")
    path = tmp_path / "tune.toml"
    path.write_text(f'sweep = "{sweep}"\n' + body)
    return path


@pytest.fixture(scope="module")
def fd_problem(tmp_path_factory):
    # float64, 0.3 s of a smooth (min_jerk) reference, so that no rotor command is clipped (clips
    # are straight-through in the gradient, so finite differences would differ there by design)
    path = tune_file(tmp_path_factory.mktemp("fd"), "horizon = 0.3\nn_train = 3\nn_val = 2\ncheckpoint_every = 0\nholdout_n = 0\n")
    return tune.problem(tune.load(path), dtype="float64")


# one jitted value_and_grad and one loss for the fd_problem tests: each (config, batch shape)
# compiles once and the tests below share it
VALUE_AND_GRAD = jax.jit(jax.value_and_grad(tune.batch_loss), static_argnums=(2, 3))
LOSS = jax.jit(tune.batch_loss, static_argnums=(2, 3))


def test_gradient_matches_central_finite_differences(fd_problem):
    pb = fd_problem
    f_jit = lambda th: LOSS(th, pb.train, pb.cfg, pb.spec.loss)  # noqa: E731
    res = jax.jit(jax.vmap(tune.rollout, in_axes=(0, None)), static_argnums=1)(tune.with_gains(pb.train, pb.theta0), pb.cfg)
    assert float(res.metrics.clipped_steps.max()) == 0.0
    grad = VALUE_AND_GRAD(pb.theta0, pb.train, pb.cfg, pb.spec.loss)[1]
    h = 1e-5
    for name, g in grad.items():
        g = np.atleast_1d(np.asarray(g))
        assert np.all(np.isfinite(g)) and np.all(g != 0), name  # finite and non-zero for every gain
        for i in range(g.size):
            def shifted(d):
                v = pb.theta0[name]
                return {**pb.theta0, name: v + d if v.ndim == 0 else v.at[i].add(d)}
            fd = (float(f_jit(shifted(h))) - float(f_jit(shifted(-h)))) / (2 * h)
            assert abs(g[i] - fd) <= 1e-4 * abs(fd), (name, i, g[i], fd)


def test_batch_gradient_is_mean_of_sample_gradients(fd_problem):
    pb = fd_problem
    g_batch = VALUE_AND_GRAD(pb.theta0, pb.train, pb.cfg, pb.spec.loss)[1]
    singles = [VALUE_AND_GRAD(pb.theta0, jax.tree.map(lambda x: x[i : i + 1], pb.train), pb.cfg, pb.spec.loss)[1] for i in range(3)]
    for k in g_batch:
        np.testing.assert_allclose(g_batch[k], np.mean([s[k] for s in singles], axis=0), rtol=1e-10)


def test_a_diverged_rollout_adds_nothing_to_the_gradient(fd_problem):
    """A rollout that diverges scores the constant penalty, so its gradient is zero: the batch's
    gradient is the other rows' (here 2 of 3, each averaged over the batch). Its state runs on to
    NaN (no flag freezes it), and before qjax.rollout.no_derivative_once_stopped the reverse
    pass through those steps made the whole batch's gradient NaN."""
    from qjax.study import batch as batching

    pb = fd_problem
    force = np.array(pb.train.wind.force)
    force[0] = [1e3, 0.0, 1e3]  # 1000 N: diverges within the 0.3 s
    bad = batching.insert(pb.train, {"wind.force": jnp.asarray(force)})
    res = jax.jit(jax.vmap(tune.rollout, in_axes=(0, None)), static_argnums=1)(tune.with_gains(bad, pb.theta0), pb.cfg)
    assert list(np.asarray(res.metrics.diverged)) == [True, False, False] and not np.isfinite(float(res.final_position_error[0]))
    value, grad = VALUE_AND_GRAD(pb.theta0, bad, pb.cfg, pb.spec.loss)
    # each healthy row alone, as a batch of three copies of it: the same shapes, so the same compiled program
    singles = [VALUE_AND_GRAD(pb.theta0, jax.tree.map(lambda x: x[np.array([i, i, i])], pb.train), pb.cfg, pb.spec.loss) for i in (1, 2)]
    assert float(value) == pytest.approx((pb.spec.loss.diverged_penalty + sum(float(v) for v, _ in singles)) / 3, rel=1e-12)
    for k in grad:
        np.testing.assert_allclose(grad[k], sum(g[k] for _, g in singles) / 3, rtol=1e-10, atol=1e-14)


def test_the_stopped_rollouts_gate_stacks_only_what_is_differentiated():
    """Under the gate, a leaf with no derivative is the leaf itself, so the reverse pass reads
    it as the loop's constant. Until 2026-12-22 every floating leaf came out as
    ``select(stopped, x, x)``, a new value each step, which the reverse pass stacked per step:
    58 buffers in tune's loss, value_and_grad 1.09x slower. Here, against the loop without the
    gate, it adds only the flag and the differentiated constant ``g``, not ``mass``'s three."""
    import contextlib
    import io

    import jax.ad_checkpoint

    from qjax import rollout as rolling

    def stacked(gate):
        mass = (jnp.float32(1.5), jnp.float32(2.0), jnp.float32(0.5))

        def f(g):
            def body(x, _):
                x, m, k = gate((x, mass, g), x > 10.0)
                return jnp.sin(x) * m[0] * m[1] * m[2] * k, None

            return jax.lax.scan(body, jnp.float32(1.0), length=7)[0]

        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            jax.ad_checkpoint.print_saved_residuals(f, jnp.float32(0.5))
        return sorted(line.split(" ")[0] for line in out.getvalue().splitlines() if "[7]" in line)

    gated, plain = stacked(rolling.no_derivative_once_stopped), stacked(lambda tree, _: tree)
    assert gated == sorted(plain + ["bool[7]", "f32[7]"]), (gated, plain)


def test_checkpointed_and_plain_gradients_agree(fd_problem):
    pb = fd_problem
    cfg_ck = dataclasses.replace(pb.cfg, checkpoint_every=64)
    g0 = VALUE_AND_GRAD(pb.theta0, pb.train, pb.cfg, pb.spec.loss)[1]
    g1 = VALUE_AND_GRAD(pb.theta0, pb.train, cfg_ck, pb.spec.loss)[1]
    for k in g0:
        np.testing.assert_allclose(g1[k], g0[k], rtol=1e-11)


def test_the_held_adjoint_is_jaxs_own_gradient_with_fewer_kernels(fd_problem):
    """SimConfig.held_adjoint (the held values' cotangents computed once, plant.held) leaves
    the loss bit for bit and the float64 gradient to rounding, runs fewer kernels in the
    gradient under XLA's default fusion (the test process's class; under multi-output fusion
    0.87 as many), and must be off for forward mode, which cannot pass its custom_vjp."""
    pb = fd_problem
    on = dataclasses.replace(pb.cfg, checkpoint_every=64)
    off = dataclasses.replace(on, held_adjoint=False)
    runs, kernels = {}, {}
    for cfg in (on, off):
        kernels[cfg.held_adjoint] = bench.traffic_of(VALUE_AND_GRAD.lower(pb.theta0, pb.train, cfg, pb.spec.loss).compile().as_text())["kernels"]
        runs[cfg.held_adjoint] = VALUE_AND_GRAD(pb.theta0, pb.train, cfg, pb.spec.loss)
    (v_on, g_on), (v_off, g_off) = runs[True], runs[False]
    assert float(v_on) == float(v_off)
    for k in g_on:
        np.testing.assert_allclose(g_on[k], g_off[k], rtol=1e-11)
    assert kernels[True] < 0.8 * kernels[False], kernels
    f = lambda th, cfg: tune.batch_loss(th, pb.train, cfg, pb.spec.loss)  # noqa: E731
    ones = jax.tree.map(jnp.ones_like, pb.theta0)
    _, dv = jax.jit(lambda th: jax.jvp(lambda th: f(th, off), (th,), (ones,)))(pb.theta0)
    assert float(dv) == pytest.approx(sum(float(jnp.sum(g)) for g in g_off.values()), rel=1e-9)
    with pytest.raises(TypeError, match="custom_vjp"):
        jax.jvp(lambda th: f(th, on), (pb.theta0,), (ones,))


def test_the_blocked_gradient_is_the_batch_gradient(fd_problem, monkeypatch):
    """Tune's training gradient in blocks of rows (tune.grad_blocks: each block's value_and_grad
    whole, the sums added) equals value_and_grad of the batch's mean loss, and the layout is
    chosen only where it can be and pays: a mean loss, rows that the devices and blocks
    divide, XLA's multi-output fusion."""
    pb = fd_problem
    v0, g0 = VALUE_AND_GRAD(pb.theta0, pb.train, pb.cfg, pb.spec.loss)
    v1, g1 = jax.jit(tune.blocked_value_and_grad, static_argnums=(2, 3, 4))(pb.theta0, pb.train, pb.cfg, pb.spec.loss, (1, 1))
    assert float(v1) == pytest.approx(float(v0), rel=1e-13)
    for k in g0:
        np.testing.assert_allclose(g1[k], g0[k], rtol=1e-11)
    monkeypatch.setattr(tune.batching, "rows_per_device", lambda: 256)
    nd, mean, cvar = len(jax.devices()), pb.spec.loss, pb.spec.loss.model_copy(update={"aggregate": "cvar"})
    monkeypatch.setattr(tune.xla, "multi_output_fusion", lambda: False)
    assert tune.grad_blocks(nd * 1024, mean) is None  # slower than one batch under XLA's default fusion
    monkeypatch.setattr(tune.xla, "multi_output_fusion", lambda: True)
    assert tune.grad_blocks(nd * 1024, mean) == (nd, 256)
    assert tune.grad_blocks(nd * 1024, cvar) is None and tune.grad_blocks(nd * 256, mean) is None  # CVaR sorts; one block is the batch
    assert tune.grad_blocks(nd * 1000, mean) is None  # 256 does not divide a device's rows


def test_cvar_is_the_mean_of_the_tail():
    x = jnp.arange(10.0)
    assert float(tune.aggregate(x, tune.LossSpec(aggregate="cvar", alpha=0.8))) == pytest.approx(8.5)
    assert float(tune.aggregate(x, tune.LossSpec())) == pytest.approx(4.5)


def test_tuning_lowers_validation_loss_and_gains_round_trip(tmp_path):
    path = tune_file(tmp_path, "horizon = 2.0\nn_train = 4\nn_val = 4\nsteps = 4\neval_every = 2\npatience = 5\nholdout_n = 0\nlearning_rate = 0.1\n")
    out = tmp_path / "out"
    summary = tune.run(path, out, log=lambda *_: None)
    assert summary["final"]["val"] < summary["initial"]["val"]
    assert summary["skipped_steps"] == 0 and summary["gains_after"] != summary["gains_before"]
    assert (out / "loss_curve.png").stat().st_size > 10_000
    # tuned_gains.toml is a config override that reproduces the final loss
    spec = tune.load(path)
    pb = tune.problem(spec)
    run_spec = config.load(BASE, ["reference.kind='min_jerk'", "reference.duration=2.0"], [out / "tuned_gains.toml"])
    theta = tune.initial_theta(config.to_params(run_spec), spec.gains)
    loss = float(jax.jit(tune.batch_loss, static_argnums=(2, 3))(theta, pb.val, pb.cfg, spec.loss))
    assert loss == pytest.approx(summary["final"]["val"], rel=1e-5)


@pytest.mark.parametrize(
    "body, needle",
    [
        ("steps = 0\n", "steps: Input should be greater than 0"),
        ('gains = ["k_pxy", "k_foo"]\n', "gains"),
        ("[loss]\naggregate = 'max'\n", "loss.aggregate: Input should be 'mean' or 'cvar'"),
        ("learning_rate = -1.0\n", "learning_rate: Input should be greater than 0"),
        ("stepz = 3\n", "stepz: unknown key (did you mean steps?); allowed: sweep,"),
        ('controller = "pid"\ngains = ["k_p", "k_rc"]\n', "gains: 'k_rc' is not a tunable gain of pid; allowed: k_p, k_d, k_i, k_p_att, k_v_att"),
        ('controller = "lqr"\n', "controller: unknown 'lqr' (allowed adaptive, non_adaptive"),
        # every validation rollout was "within the margin" of the bound: no step's gains could be kept
        ("tilt_bound_deg = 40.0\ntilt_margin_deg = 45.0\n", "tilt_margin_deg: must be below tilt_bound_deg (40), got 45"),
        ("steps = 60\neval_every = 1000\n", "eval_every: must be at most steps (60), got 1000"),  # no validation ever ran
        # accepted, and not what was tuned: a setting its partner leaves without effect
        ("[loss]\nalpha = 0.8\n", 'loss.alpha: has no effect: aggregate is "mean": set aggregate = "cvar"'),
        ("[loss]\nrequirement_weight = 5.0\n", "loss.requirement_weight: has no effect: no requirement is named: set loss.requirement"),
        ("holdout_n = 0\nholdout_horizon = 5.0\n", "holdout_horizon: has no effect: holdout_n is 0 (no held-out comparison): set holdout_n"),
        # one seed draws the same perturbations: validation on the training draws, a "held-out" comparison on them
        ("seed_train = 7\nseed_val = 7\n", "seed_val: must differ from seed_train (7): the same seed draws the same perturbations"),
        ("holdout_seed = 200\n", "holdout_seed: must differ from seed_val (200): the same seed draws the same perturbations"),
    ],
)
def test_bad_tune_config_names_the_key(tmp_path, body, needle):
    with pytest.raises(ConfigError) as e:
        tune.load(tune_file(tmp_path, body))
    assert needle in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("body, needle", [
    # named the sweep and its base config, though the key is the tune file's
    ("horizon = 1e-9\n", "horizon: must be a positive multiple of sim.dt=0.001, got 1e-09"),
    # refused by the held-out comparison only, after the whole tuning had run
    ("holdout_horizon = 1e9\n", "holdout_horizon: at most 10000000 control periods (10000 s at dt = 0.001 s)"),
    ("holdout_horizon = 0.0015\n", "holdout_horizon: must be a positive multiple of sim.dt=0.001, got 0.0015"),
    # shorter than the sweep's base config's trace interval: it named the sweep and its base config's sim.trace_every
    ("horizon = 0.005\n", "horizon: must be at least 0.01 s for its sweep "),
    # a chunk longer than the rollout: no checkpoints (and none of the memory they save)
    ("horizon = 2.0\ncheckpoint_every = 100000000\n", "checkpoint_every: must be at most the horizon's 2000 steps (0: no checkpoints)"),
])  # fmt: skip

def test_tune_values_checked_against_the_sweep_name_the_tune_file_before_anything_runs(tmp_path, capsys, body, needle):
    from qjax.cli import main

    path, out = tune_file(tmp_path, body), tmp_path / "out"
    assert main(["tune", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"qjax: error: {path}: {needle}" or err.startswith(f"qjax: error: {path}: {needle}"), err
    assert "\n" not in err and not out.exists()


def test_a_sweep_that_draws_nothing_at_random_is_refused_and_a_held_out_seed_need_not_differ_without_one(tmp_path):
    """A grid sweep gave tune the same rollouts for every seed: it validated on its training
    draws and called them held out."""
    grid = tmp_path / "grid.toml"
    grid.write_text(f'base = "{BASE}"\nn = 1\n[axes."vehicle.mass"]\ndist = "grid"\nvalues = [1.4, 1.6]\n')
    (tmp_path / "t.toml").write_text(f'sweep = "{grid}"\nhorizon = 0.5\n')
    with pytest.raises(ConfigError, match=r"^t.toml: sweep: .*grid.toml draws nothing at random \(its axes are grids or fixed values"):
        tune.problem(tune.load(tmp_path / "t.toml"), source="t.toml")
    noisy = "\n[set]\n\"wind.turbulence.level\" = \"light\"\n\"wind.model\" = \"air\"\n"
    grid.write_text(grid.read_text().replace("\n[axes", noisy + "[axes"))  # a grid with noise: each seed its own turbulence
    assert tune.problem(tune.load(tmp_path / "t.toml"), source="t.toml").cfg.turbulence
    assert tune.load(tune_file(tmp_path, "holdout_n = 0\nseed_val = 300\n")).seed_val == 300  # the held-out seed's 300, unused


def test_a_tune_horizon_shorter_than_the_sweeps_trace_period_is_accepted(tmp_path):
    """Tune records no traces, but a horizon under the sweep's trace_every (20 steps, with
    keep_traces > 0) was refused for the sweep's trace_every, a key the tune file does not have."""
    sweep = tmp_path / "s.toml"
    sweep.write_text(f'base = "{BASE}"\nn = 4\nkeep_traces = 2\ntrace_every = 20\n[axes."vehicle.mass"]\ndist = "relative"\nspread = 0.1\n')
    (tmp_path / "t.toml").write_text(f'sweep = "{sweep}"\nhorizon = 0.015\ncheckpoint_every = 5\n')
    assert tune.problem(tune.load(tmp_path / "t.toml"), source="t.toml").cfg.n_steps == 15


@pytest.mark.parametrize("controller", ["pid", "geometric_integral"])
def test_any_controller_tunes_its_own_gains_and_they_round_trip(tmp_path, controller):
    """qjax tune on another law: its gains are the ones that move (the Table II gains it does
    not use stay), and tuned_gains.toml writes them into that law's own table."""
    path = tune_file(tmp_path, f'controller = "{controller}"\nhorizon = 2.0\nn_train = 4\nn_val = 4\nsteps = 3\neval_every = 3\n'
                     "holdout_n = 0\nlearning_rate = 0.1\n")  # fmt: skip
    out = tmp_path / "out"
    summary = tune.run(path, out, log=lambda *_: None)
    spec = tune.load(path)
    assert set(summary["gains_after"]) == set(tune.tunable(controller)) and summary["final"]["val"] < summary["initial"]["val"]
    section = "pid" if controller == "pid" else "geometric"
    text = (out / "tuned_gains.toml").read_text()
    assert f"[{section}]" in text
    run_spec = config.load(BASE, ["reference.kind='min_jerk'", "reference.duration=2.0"], [out / "tuned_gains.toml"])
    pb = tune.problem(spec)
    theta = tune.initial_theta(config.to_params(run_spec, controller), spec.gains, pb.cfg.controller)
    loss = float(jax.jit(tune.batch_loss, static_argnums=(2, 3))(theta, pb.val, pb.cfg, spec.loss))
    assert loss == pytest.approx(summary["final"]["val"], rel=1e-5)


def test_bench_grad_builds_its_problem_without_a_gains_list(monkeypatch):
    """Regression: ``qjax bench --grad`` built a TuneSpec with no gains list, which the registry
    round had made an error (``'NoneType' object is not iterable``) in every run."""
    from qjax import tune

    # the profile test's problem (N = 256 over 0.05 s, chunks of 25): its two programs then come from the compilation cache
    lines = []
    monkeypatch.setattr(tune, "GRAD_GOAL", tune.GradGoal(n=256, horizon=0.05, at_most=1e6))  # the goal's case, made this one: the verdict is printed
    out = tune.bench_grad(n=256, horizon=0.05, checkpoint_every=25, vjp_steps=10, log=lines.append)
    assert out["grad_over_forward"] > 0 and out["value_and_grad_temp_mb"] is not None
    assert math.isfinite(out["step_vjp_over_step"]) and out["grad_over_forward_bound"] == 1 + out["step_vjp_over_step"]
    assert out["goal_met"] is True and lines[-1] == "the goal for this case, at most 1e+06x: met"


def test_qjax_bench_grad_measures_the_goals_case(monkeypatch):
    """Regression: ``qjax bench --grad`` timed N = 256 over 20 s, one round, so the gradient's
    goal (N = 4096 over 10 s) could be checked only from Python."""
    from qjax import cli

    calls = []
    monkeypatch.setattr(bench, "run", lambda **kw: {})
    monkeypatch.setattr(tune, "bench_grad", lambda **kw: calls.append(kw) or {})
    assert cli.main(["bench", "--grad", "--devices", "1"]) == 0
    assert calls == [{"n": 4096, "horizon": 10.0, "rounds": 3}] and tune.GRAD_GOAL == tune.GradGoal(n=4096, horizon=10.0, at_most=3.0)


def test_the_timed_step_vjp_pulls_the_gains_cotangent_back_as_value_and_grad_does():
    """Regression: ``step_vjp_ratio`` timed each step's vjp into the carry alone, leaving out
    the gains' cotangents that value_and_grad of tune's loss also pays (2.74x where they give
    3.17x). Its summed log-gain cotangent must be the gradient of the steps' outputs, each step
    from its input carry held fixed."""
    from qjax import config
    from qjax import rollout as rolling

    spec = tune.TuneSpec(sweep=config.MAIN_SWEEP, horizon=0.05, n_train=2, n_val=1)
    pb = tune.problem(spec, dtype="float64")
    cfg, theta = pb.cfg, pb.theta0
    carry = jax.vmap(lambda p: rolling.start(p, cfg))(tune.with_gains(pb.train, theta, cfg.controller))
    floats = lambda tree: sum(jnp.sum(a) for a in jax.tree.leaves(tree) if jnp.issubdtype(a.dtype, jnp.floating))  # noqa: E731

    def outputs(th):
        def row(p, c):
            md, total = rolling.model(p, cfg), 0.0
            for _ in range(2):
                c = rolling.step(cfg, p, md, jax.lax.stop_gradient(c), rolling.gate_of(cfg, True))[0]
                total = total + floats(c)
            return total

        return jnp.sum(jax.vmap(row)(tune.with_gains(pb.train, th, cfg.controller), carry))

    want = jax.jit(jax.grad(outputs))(theta)
    _, got = jax.jit(lambda th: tune.vjp_steps(cfg, th, pb.train, carry, 2, True))(theta)
    assert set(got) == set(theta) and all(float(jnp.max(jnp.abs(want[k]))) > 0 for k in want)
    for k in theta:
        np.testing.assert_allclose(got[k], want[k], rtol=1e-9, atol=1e-12, err_msg=k)


def test_the_gradients_profile_finds_the_plant_and_the_reverse_passes_work():
    """``qjax bench --profile``: in tune's loss the plant's RK4 line is the largest part of the
    step forward, and the gradient's time splits into the forward pass, its recompute and its
    transpose, all charged to the step's lines (under 30 % elsewhere), the reverse pass (recompute
    and transpose) costing more than the forward pass. The shares are timings: the forward pass's
    was 9-13 % on a 2-core machine and 5.0 % on a faster CI machine, so only its presence (> 1 %)
    is asserted, not a share."""
    from qjax import tune

    out = tune.profile_grad(n=256, horizon=0.05, log=lambda *_: None)
    step_lines = lambda parts: {k: v for k, v in parts.items() if k.startswith("rollout.py:")}  # noqa: E731
    fwd = step_lines(out["forward"]["parts"])
    assert "plant.rk4_step(" in max(fwd, key=lambda k: fwd[k]["forward"])
    grad = out["value_and_grad"]["parts"]
    total = {d: sum(v[d] for v in step_lines(grad).values()) for d in ("forward", "recompute", "transpose")}
    assert all(share > 0.01 for share in total.values()), total
    assert total["recompute"] + total["transpose"] > total["forward"], total
    elsewhere = sum(sum(v.values()) for k, v in grad.items() if k.startswith("elsewhere"))
    assert elsewhere < 0.3, {k: v for k, v in grad.items() if k.startswith("elsewhere")}
    # anchored in the RK4 stage: its derivative's line (with the stage's input) is its largest part
    stage = tune.profile_grad(n=256, horizon=0.05, log=lambda *_: None, anchor="rk4.<locals>.stage", programs=("forward",))
    assert "value_and_grad" not in stage
    stage = stage["forward"]["parts"]
    lines = {k: v["forward"] for k, v in stage.items() if k.startswith("plant.py:")}
    assert lines and "k = f(_axpy(offset, k_prev, s0)" in max(lines, key=lines.get), lines
