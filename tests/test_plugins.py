"""Laws from outside qjax: the public interface, the three ways to register one, and the
out-of-tree L1 example treated exactly like a built-in law (draws, report rows, gradients)."""

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from qjax import config, controllers, tune
from qjax.errors import ConfigError
from qjax.rollout import rollout
from qjax.study import sampling, sweep

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "qjax-l1quad"
BASE = ROOT / "configs" / "paper.toml"
REF = "qjax_l1quad:LAW"


@pytest.fixture(scope="module")
def l1():
    """The example importable by its module path (as after ``pip install``), registered by the
    ``"package.module:NAME"`` form of a config."""
    sys.path.insert(0, str(EXAMPLE / "src"))
    spec, _ = controllers.registry().lookup(REF)
    yield spec
    sys.path.remove(str(EXAMPLE / "src"))


def _sweep(tmp_path, names, body="", n=6, horizon=3.0):
    path = tmp_path / "s.toml"
    path.write_text(f'base = "{BASE}"\nn = {n}\nhorizon = {horizon}\nkeep_traces = 1\ncontrollers = {json.dumps(names)}\n' + textwrap.dedent(body))
    return path


def test_the_gains_table_is_validated_from_the_laws_own_schema(l1, tmp_path, monkeypatch):
    spec = config.validate({"sim": {"controllers": [REF]}, "l1": {"a_v": 2.5}})
    assert spec.l1.a_v == 2.5 and float(config.to_params(spec, REF).controller.plugins.l1.a_v) == 2.5
    for table, why in (({"a_v": -1.0}, "l1.a_v: Input should be greater than 0"), ({"a_x": 1.0}, "l1.a_x: not a gain of this controller (did you mean a_w?); allowed: a_v"),
                       ({"a_v": float("nan")}, "l1.a_v: Input should be a finite number")):  # fmt: skip
        with pytest.raises(ConfigError, match="^c.toml: " + re.escape(why)):
            config.validate({"sim": {"controllers": [REF]}, "l1": table}, "c.toml")
    with pytest.raises(ConfigError, match=r"sim.controllers.0: unknown 'nope' \(allowed adaptive, non_adaptive, .* or \"package.module:NAME\"\)$"):
        config.validate({"sim": {"controllers": ["nope"]}})
    with pytest.raises(ConfigError, match=r"cannot be imported \(ModuleNotFoundError"):
        config.validate({"sim": {"controllers": ["no_such_pkg:LAW"]}})
    (tmp_path / "broken_law.py").write_text("raise TypeError('a bug at import')\n")  # was a traceback, exit 1
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ConfigError, match=r"^c.toml: sim.controllers: 'broken_law:LAW' cannot be imported \(TypeError: a bug at import\)$"):
        config.validate({"sim": {"controllers": ["broken_law:LAW"]}}, "c.toml")
    with pytest.raises(ConfigError, match=r"^c.toml: sim.controllers.0: 'os:path' is a module, not a qjax.LawSpec$"):  # no stray ")"
        config.validate({"sim": {"controllers": ["os:path"]}}, "c.toml")
    assert [g["name"] for g in l1.tables["l1"].describe()] == ["a_v", "a_w", "cutoff_thrust", "cutoff_moment"]
    assert l1.tables["l1"].describe()[0]["unit"] == "1/s" and l1.tables["l1"].describe()[0]["bounds"] == {"gt": 0}


def test_a_swept_plugin_gain_draws_like_a_builtin_one_and_lands_in_the_table(l1, tmp_path):
    body = '[axes."l1.a_v"]\ndist = "uniform"\nlow = 2.0\nhigh = 8.0\n[axes."wind.force"]\ndist = "horizontal"\nmagnitude = { dist = "uniform", low = 0.0, high = 1.0 }\n'
    sw = sampling.load(_sweep(tmp_path, ["geometric", REF], body))
    res = sweep.run(sw, tmp_path / "out", quiet=True)
    t = res.table
    geo, plug = t[t.controller == "geometric"].reset_index(drop=True), t[t.controller == REF].reset_index(drop=True)
    assert len(plug) == 6 and np.array_equal(geo["wind.force.x"], plug["wind.force.x"])  # one set of draws for both
    assert "controller.plugins.l1.a_v" in t.columns and t["controller.plugins.l1.a_v"].between(2, 8).all()
    # a gain no listed law reads is refused as having no effect
    with pytest.raises(ConfigError, match="axes.l1.a_v: has no effect on any rollout: none of the sweep's controllers"):
        sampling.load(_sweep(tmp_path, ["geometric"], body))


def test_l1_removes_the_vertical_error_of_a_wrong_mass_estimate(l1):
    """A 15 % low mass estimate leaves the geometric law (no integral) a steady altitude error
    of about dm g / k_x,z; the L1 loop estimates the missing thrust along b3 and cancels it."""

    spec = config.validate({"sim": {"controllers": ["geometric", REF], "horizon": 16.0, "trace_every": 0}, "controller": {"mass_estimate": 1.275},
                            "wind": {"force": [0.0, 0.0, 0.0]}, "vehicle": {"com": [0.0, 0.0, 0.0]}})  # fmt: skip
    cfg = spec.sim_config()
    out = {}
    for name in ("geometric", REF):
        res = jax.jit(rollout, static_argnums=1)(config.to_params(spec, name), dataclasses.replace(cfg, controller=controllers.family_of(name)))
        out[name] = (float(res.final_position_error), float(res.gamma_z))
    dz = 0.225 * 9.81 / (3.3 + 1 / 0.3)
    assert out["geometric"][0] == pytest.approx(dz, rel=0.01) and out[REF][0] < 0.01 * dz
    assert out[REF][1] == pytest.approx(1.5 * 9.81, rel=2e-3)  # its estimate of the force the thrust must supply: the true m g


def test_tune_differentiates_through_a_plugin_gain(l1):
    """jax.grad of the loss with respect to an L1 gain matches central differences (with the
    rotor clip's exact derivative; straight-through is 1e-4 off here)."""

    spec = config.validate({"sim": {"controllers": [REF], "horizon": 1.0, "trace_every": 0, "dtype": "float64"}, "controller": {"mass_estimate": 1.3}})
    p = config.stack([config.to_params(spec, REF)] * 2)
    cfg = dataclasses.replace(spec.sim_config(), controller="l1_geometric", clip_grad="exact")  # rotors clip in the first steps
    loss = tune.LossSpec()
    theta = {"a_v": jnp.log(jnp.float64(5.0)), "cutoff_thrust": jnp.log(jnp.float64(35.0))}
    g = jax.jit(jax.grad(tune.batch_loss), static_argnums=(2, 3))(theta, p, cfg, loss)
    batch_loss = jax.jit(tune.batch_loss, static_argnums=(2, 3))  # one compile for every shifted gain
    for k in theta:
        h = 1e-4
        f = lambda d: float(batch_loss({**theta, k: theta[k] + d}, p, cfg, loss))  # noqa: E731
        fd = (f(h) - f(-h)) / (2 * h)
        assert float(g[k]) == pytest.approx(fd, rel=1e-6), k
    assert tune.tunable(REF) == ("k_x", "k_v", "k_r", "k_w", "a_v", "cutoff_thrust")
    assert tune.section_of("a_v", "l1_geometric") == "l1" and tune.section_of("k_x", "l1_geometric") == "geometric"


BROKEN = """
from typing import Any, NamedTuple
import jax.numpy as jnp
import qjax
from qjax.controllers.common import Command, Estimates
from qjax.schema import Positive, gain

class S(NamedTuple):
    a: Any

def law(c):
    return (c.gamma_z0,)

def good(state, lw, ref, meas, dt, ref_at, t):
    z = jnp.zeros_like(lw[0])
    return Command(lw[0], z, z, z, z, z, ref.yaw), S(state.a + dt)

def estimates(state, lw):
    z = jnp.zeros_like(lw[0])
    return Estimates(lw[0], z, z, z, z, z)

def two_states(state, *a):
    return good(state, *a)[0], (state.a, state.a)

def no_command(state, *a):
    cmd, nxt = good(state, *a)
    return tuple(cmd), nxt

def raises(state, *a):
    return undefined_name

def vector(state, *a):
    cmd, nxt = good(state, *a)
    return cmd._replace(z=jnp.stack([cmd.z, cmd.z])), nxt

def wrong_dtype(state, *a):
    cmd, nxt = good(state, *a)
    return cmd, S(jnp.int32(1))

def spec(name, control, est=estimates, needs=("mass",), reads_gain=True):
    class Gains(qjax.GainTable):
        k: Positive = gain(1.0, "1")
    own = (lambda c: (c.gamma_z0 * getattr(c.plugins, name).k,)) if reads_gain else law
    return qjax.LawSpec(name, own, lambda c: S(jnp.zeros_like(c.gamma_z0)), control, est, tables={name: Gains},
                        variants={name: qjax.Variant()}, needs=needs)

GOOD = spec("c_good", good)
TWO_STATES = spec("c_two", two_states)
NO_COMMAND = spec("c_nocmd", no_command)
RAISES = spec("c_raises", raises)
VECTOR = spec("c_vector", vector)
WRONG_DTYPE = spec("c_dtype", wrong_dtype)
NO_ESTIMATES = spec("c_noest", good, lambda s, lw: lw)
UNREAD_NEED = spec("c_unread", good, needs=("mass", "inertia"))
UNDECLARED = spec("c_undeclared", good, needs=())
UNREAD_GAIN = spec("c_idle", good, reads_gain=False)

class Thrust(qjax.GainTable):
    k: Positive = gain(14.6, "N")

NO_MASS = qjax.LawSpec("c_nomass", lambda c: (c.plugins.c_nomass.k,), lambda c: S(jnp.zeros_like(c.plugins.c_nomass.k)), good, estimates,
                       tables={"c_nomass": Thrust}, variants={"c_nomass": qjax.Variant()}, needs=())
"""


@pytest.mark.parametrize("name, why", [
    ("TWO_STATES", r"c_two.control\(\) returned a next state of structure PyTreeDef\(\(\*, \*\)\), where the state it was given "
                   r"\(initial_state\(\)'s\) is PyTreeDef\(CustomNode\(namedtuple\[S\], \[\*\]\)\)"),
    ("NO_COMMAND", r"c_nocmd.control\(\) must return first a qjax.controllers.common.Command, got a tuple"),
    ("RAISES", r"c_raises.control\(\) raised NameError: name 'undefined_name' is not defined \(at broken_laws.py:\d+, in raises\)"),
    ("VECTOR", r"c_vector.control\(\) returned Command.z as float32\[2\]; each field is one floating-point scalar per rollout"),
    ("WRONG_DTYPE", r"c_dtype.control\(\) returned the next state's .a as int32\[\], where the state it was given has float32\[\]"),
    ("NO_ESTIMATES", r"c_noest.estimates\(\) must return a qjax.controllers.common.Estimates, got a tuple"),
    # what a law declares it reads is checked against what its step reads (a need or gain it
    # declares but never reads was accepted in a sweep, which then changed nothing)
    ("UNREAD_NEED", r"c_unread's needs declare inertia, but its step never reads controller.inertia \(so "
                    r"controller.inertia_estimate would change nothing\): drop 'inertia' from its needs"),
    ("UNDECLARED", r"c_undeclared's step reads controller.gamma_z0 \(mass of the vehicle estimate\), which its needs do not declare "
                   r"\(so controller.mass_estimate would be refused as having no effect\): add 'mass' to its needs"),
    ("UNREAD_GAIN", r"c_idle's table \[c_idle\] declares k, but its step never reads it \(a sweep of c_idle.k would change nothing\): "
                    r"read it, or remove it from the table"),
])  # fmt: skip
def test_a_law_that_breaks_its_contract_is_refused_in_one_line_before_anything_runs(tmp_path, monkeypatch, capsys, name, why):
    """Each of these ended in a JAX traceback of 70-106 lines (exit 1), after the sweep had made
    its folder (manifest, lock, chunks)."""
    import re

    from qjax.cli import main

    (tmp_path / "broken_laws.py").write_text(BROKEN)
    monkeypatch.syspath_prepend(str(tmp_path))
    body = '[axes."vehicle.mass"]\ndist = "relative"\nspread = 0.1\n'
    out = tmp_path / "out"
    rc = main(["sweep", str(_sweep(tmp_path, [f"broken_laws:{name}"], body, n=2, horizon=0.1)), "--out", str(out), "--no-report"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and re.fullmatch(rf"qjax: error: \S*s.toml: controllers: broken_laws:{name}: {why}", err), err
    assert not out.exists()


def test_the_contract_passes_every_builtin_law_and_a_good_plugin_and_guards_a_traced_rollout(tmp_path, monkeypatch):
    """The checker accepts what the rollout can run: the four built-in families, held to the
    plug-ins' contract here, and a minimal good law, which then runs. Its guard also holds
    inside a traced rollout (not only in the pre-flight of a config)."""
    from qjax import rollout as rolling
    from qjax.controllers import contract
    from qjax.errors import LawError

    spec = config.validate({"sim": {"trace_every": 0, "horizon": 0.05}})
    cfg = spec.sim_config()
    for name in ("adaptive", "adaptive_full", "pid", "geometric"):
        law = controllers.spec_of(name)
        monkeypatch.setattr(controllers, "family", lambda f, law=law: contract.checked(law))
        unread = rolling.check_law(config.to_params(spec, name), dataclasses.replace(cfg, controller=law.family))
        assert config.declared_reads(law, unread) is None  # its needs and gains are what its step reads
    monkeypatch.undo()
    (tmp_path / "broken_laws.py").write_text(BROKEN)
    monkeypatch.syspath_prepend(str(tmp_path))
    good = config.validate({"sim": {"controllers": ["broken_laws:GOOD"], "trace_every": 0, "horizon": 0.05}})
    res = rollout(config.to_params(good, "broken_laws:GOOD"), dataclasses.replace(good.sim_config(), controller="c_good"))
    assert float(res.gamma_z) == pytest.approx(1.49 * 9.81, rel=1e-6)
    bad = config.validate({"sim": {"controllers": ["broken_laws:VECTOR"], "trace_every": 0, "horizon": 0.05}}, alone=False)
    with pytest.raises(LawError, match=r"^c_vector.control\(\) returned Command.z as float32\[2\]"):
        jax.jit(rollout, static_argnums=1)(config.to_params(bad, "broken_laws:VECTOR"), dataclasses.replace(bad.sim_config(), controller="c_vector"))


def test_register_controller_refuses_a_clash_and_non_specs():
    with pytest.raises(ConfigError, match="registered already"):
        controllers.register_controller(controllers.LawSpec("pid", *[None] * 4, tables={}, variants={"x": controllers.Variant()}))
    with pytest.raises(ConfigError, match="expected a qjax.LawSpec"):
        controllers.register_controller(object())


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """``pip install`` of the example into a target folder: its entry point is what makes
    ``l1_geometric`` known to a fresh qjax process."""
    target, source = tmp_path_factory.mktemp("site"), tmp_path_factory.mktemp("src") / "pkg"
    shutil.copytree(EXAMPLE, source, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))  # pip builds in the tree it is given
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(source)],
                   check=True, capture_output=True)  # fmt: skip
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(target), str(ROOT)]), "QJAX_NO_CACHE": "1"}


def _qjax(env, *args, cwd):
    return subprocess.run([sys.executable, "-m", "qjax", *args], env=env, cwd=cwd, capture_output=True, text=True, timeout=900)


def test_an_installed_law_runs_through_sweep_tune_and_worst_from_the_cli(installed, tmp_path):
    """The example law, pip-installed, through the command line. Its ``qjax worst`` takes forward
    mode (one start): that failed to lower (JAX 0.10.2, a multiply of an f32[1] by an f32[])
    until ``rollout.for_jvp`` gave the stopped gate's zero tangents their batched value."""
    body = '[axes."wind.force"]\ndist = "horizontal"\nmagnitude = { dist = "uniform", low = 0.0, high = 1.0 }\n[axes."vehicle.mass"]\ndist = "relative"\nspread = 0.1\n'
    sw = _sweep(tmp_path, ["geometric", "l1_geometric"], body, n=8, horizon=2.0)
    r = _qjax(installed, "sweep", str(sw), "--out", str(tmp_path / "sweep"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    import pandas as pd

    t = pd.read_parquet(tmp_path / "sweep" / "results.parquet")
    assert sorted(t.controller.unique()) == ["geometric", "l1_geometric"] and len(t) == 16
    assert "l1_geometric" in (tmp_path / "sweep" / "report.html").read_text()
    r = _qjax(installed, "replay", str(tmp_path / "sweep"), "--sample", "1", "--controller", "l1_geometric", cwd=tmp_path)
    assert r.returncode == 0 and "l1_geometric" in r.stdout + r.stderr, r.stderr[-2000:]
    r = _qjax(installed, "controllers", "l1_geometric", cwd=tmp_path)
    assert r.returncode == 0 and "[l1] a_v = 5.0 1/s (gt 0) tunable" in r.stdout and "[geometric] k_x" in r.stdout, r.stdout
    tune_file = tmp_path / "t.toml"
    tune_file.write_text(f'sweep = "{sw}"\ncontroller = "l1_geometric"\ngains = ["a_v", "k_x"]\nhorizon = 1.0\nn_train = 4\nn_val = 4\nsteps = 2\n'
                         "eval_every = 1\ncheckpoint_every = 0\nholdout_n = 4\nholdout_horizon = 1.0\n")  # fmt: skip
    r = _qjax(installed, "tune", str(tune_file), "--out", str(tmp_path / "tune"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "[l1]" in (tmp_path / "tune" / "tuned_gains.toml").read_text()
    r = _qjax(installed, "worst", str(sw), "--out", str(tmp_path / "worst"), "--controller", "l1_geometric", "--budget", "64", "--starts", "1", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((tmp_path / "worst" / "worst.json").read_text())["controller"] == "l1_geometric"
    # the example's own sweep and tune files (docs/byo-controller.md) load once it is installed
    check = f"from qjax import tune; from qjax.study import sampling; sampling.load({str(EXAMPLE / 'l1_vs_geometric.toml')!r}); tune.load({str(EXAMPLE / 'tune.toml')!r})"
    r = subprocess.run([sys.executable, "-c", check], env=installed, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]


def test_a_law_that_does_not_need_the_mass_may_sweep_the_mass_estimate_that_starts_the_lagged_motors(tmp_path, monkeypatch):
    """Regression: under motor lag (or a command delay) the motors start at the hover of the
    mass estimate, whatever the law. For a plug-in law that does not need the mass, a sweep of
    ``controller.mass_estimate`` was refused as having no effect, although it set that start."""
    (tmp_path / "broken_laws.py").write_text(BROKEN)
    monkeypatch.syspath_prepend(str(tmp_path))
    axis = '[axes."controller.gamma_z0"]\ndist = "grid"\nvalues = [12.0, 17.0]\n'  # the mass estimate times g, N
    with pytest.raises(ConfigError, match=r"axes.controller.gamma_z0: has no effect on any rollout: none of the controllers \(broken_laws:NO_MASS\) reads it"):
        sampling.load(_sweep(tmp_path, ["broken_laws:NO_MASS"], axis, n=2, horizon=0.05))
    for lag in ('"actuator.tau_m" = 0.05\n', '"actuator.delay_steps" = 2\n'):
        sw = sampling.load(_sweep(tmp_path, ["broken_laws:NO_MASS"], "[set]\n" + lag + axis, n=1, horizon=0.05))
        sweep.run(sw, tmp_path / "o", quiet=True)
        z = pd.read_parquet(tmp_path / "o" / "results.parquet").sort_values("controller.gamma_z0")["ise_position"].to_numpy()
        assert z[0] != z[1], lag  # the two starts fly apart
        shutil.rmtree(tmp_path / "o")

