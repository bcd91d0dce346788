"""Sampling, sweeps (chunked, sharded, resumable) and the NumPy twin."""

import json
import math
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from qjax import config
from qjax.config import ConfigError
from qjax.numpy_twin import Twin
from qjax.rollout import rollout_batch, rollout_jit, summarize
from qjax.study import batch as batching
from qjax.study import sampling, sweep

BASE = os.path.abspath("configs/paper.toml")


def write_sweep(tmp_path, body, name="s.toml"):
    path = tmp_path / name
    path.write_text(f'base = "{BASE}"\n' + textwrap.dedent(body))
    return path


TINY = """
n = 5
horizon = 0.5
keep_traces = 2
trace_every = 50
[axes."wind.force"]
dist = "horizontal"
magnitude = { dist = "uniform", low = 0.0, high = 1.5 }
[axes."vehicle.com"]
dist = "disk"
radius = 0.05
[axes."gains.k_pxy"]
dist = "relative"
spread = 0.2
"""


def tiny(extra: str) -> str:
    return TINY.replace("n = 5\n", f"n = 5\n{extra}\n")


def parse(d):
    return pytest.importorskip("pydantic").TypeAdapter(sampling.Dist).validate_python(d)


def test_distributions_support_and_moments():
    n, base3 = 40_000, np.array([0.1, 0.2, 0.3])
    u = sampling.draw_axis("a", parse({"dist": "uniform", "low": [0, -1, 2], "high": [1, 1, 2]}), (3,), base3, n, 1)
    assert u.min(0)[0] >= 0 and u.max(0)[0] <= 1 and np.all(u[:, 2] == 2)
    np.testing.assert_allclose(u.mean(0), [0.5, 0.0, 2.0], atol=0.01)
    np.testing.assert_allclose(u.var(0)[:2], [1 / 12, 4 / 12], rtol=0.03)
    g = sampling.draw_axis("b", parse({"dist": "normal", "mean": 1.0, "std": 0.5}), (), 0.0, n, 1)
    assert abs(g.mean() - 1.0) < 0.01 and abs(g.std() - 0.5) < 0.01
    t = sampling.draw_axis("c", parse({"dist": "normal", "mean": 0.0, "std": 1.0, "low": 0.0}), (), 0.0, n, 1)
    assert t.min() >= 0 and abs(t.mean() - np.sqrt(2 / np.pi)) < 0.01  # half-normal mean
    h = sampling.draw_axis("d", parse({"dist": "horizontal", "magnitude": {"dist": "uniform", "low": 0.5, "high": 1.5}}), (3,), base3, n, 1)
    mag = np.hypot(h[:, 0], h[:, 1])
    assert mag.min() >= 0.5 and mag.max() <= 1.5 and np.all(h[:, 2] == 0.3)
    ang = np.arctan2(h[:, 1], h[:, 0])
    assert abs(np.cos(ang).mean()) < 0.015 and abs(np.sin(ang).mean()) < 0.015
    disk = sampling.draw_axis("e", parse({"dist": "disk", "radius": 0.05}), (3,), base3, n, 1)
    r2 = disk[:, 0] ** 2 + disk[:, 1] ** 2
    assert r2.max() <= 0.05**2 and abs(r2.mean() - 0.05**2 / 2) < 0.02 * 0.05**2 and np.all(disk[:, 2] == 0.3)
    ball = sampling.draw_axis("f", parse({"dist": "ball", "radius": 2.0}), (3,), base3, n, 1)
    b2 = (ball**2).sum(1)
    assert b2.max() <= 4.0 and abs(b2.mean() - 3 * 4.0 / 5) < 0.03
    rel = sampling.draw_axis("g", parse({"dist": "relative", "spread": 0.1}), (), 1.5, n, 1)
    assert rel.min() >= 1.35 and rel.max() <= 1.65 and abs(rel.mean() - 1.5) < 0.003
    ch = sampling.draw_axis("h", parse({"dist": "choice", "values": [1.0, 2.0], "weights": [1, 3]}), (), 0.0, n, 1)
    assert set(np.unique(ch)) == {1.0, 2.0} and abs((ch == 2.0).mean() - 0.75) < 0.01


def test_grid_enumerates_exactly(tmp_path):
    path = write_sweep(tmp_path, """
        n = 3
        [axes."gains.k_pxy"]
        dist = "grid"
        values = [1.0, 2.0, 4.0]
        [axes."gains.k_gamma_xy"]
        dist = "grid"
        linspace = [0.25, 1.0, 2]
        [axes."vehicle.mass"]
        dist = "relative"
        spread = 0.1
    """)
    sw = sampling.load(path)
    assert sw.n_cells == 6 and sw.n_samples == 18
    values, cell = sampling.draw(sw)
    combos = set(zip(values["controller.gains.k_pxy"], values["controller.gains.k_gamma_xy"]))
    assert combos == {(a, b) for a in (1.0, 2.0, 4.0) for b in (0.25, 1.0)}
    pairs = pd.Series(list(zip(values["controller.gains.k_pxy"], values["controller.gains.k_gamma_xy"])))
    assert (pairs.value_counts() == 3).all()
    assert list(np.bincount(cell)) == [3] * 6
    assert len(np.unique(values["vehicle.mass"])) == 18  # the random axis is drawn per sample


@pytest.mark.parametrize(
    "body, needle",
    [
        ('n = 4\n[axes."vehicle.mas"]\ndist = "fixed"\nvalue = 1.0', "axes.vehicle.mas: unknown parameter path (did you mean vehicle.mass"),
        ('n = 4\n[axes."vehicle.mass"]\ndist = "gauss"\nmean = 1.0', "axes.vehicle.mass"),
        ("n = 0", "n: Input should be greater than 0"),
        ('n = 4\n[axes."vehicle.mass"]\ndist = "uniform"\nlow = 2.0\nhigh = 1.0', "axes.vehicle.mass.uniform.high: must be >= low"),
        ('n = 4\n[axes."vehicle.com"]\ndist = "uniform"\nlow = [0.0, 0.0]\nhigh = [0.1, 0.1]', "does not fit the parameter's shape (3,)"),
        ('n = 4\n[axes."vehicle.mass"]\ndist = "horizontal"\nmagnitude = { dist = "fixed", value = 1.0 }', "needs a vector parameter"),
        ("n = 4\nseeds = 3", "seeds: unknown key (did you mean seed?); allowed: base, set, n, seed,"),
        # a misspelt key of a distribution was refused as its true key missing: "normal.std: Field required [+1 more]"
        ('n = 4\n[axes."vehicle.mass"]\ndist = "normal"\nmean = 1.5\nsd = 0.1', "axes.vehicle.mass.normal.sd: unknown key (did you mean std?); allowed: dist, mean, std,"),
        ('n = 4\n[set]\n"vehicle.mass" = -1.0', "vehicle.mass: Input should be greater than 0"),
    ],
)
def test_bad_sweep_files_name_the_key(tmp_path, body, needle):
    with pytest.raises(ConfigError) as e:
        sampling.load(write_sweep(tmp_path, body))
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_sweep_rows_equal_single_rollouts_and_chunking_does_not_matter(tmp_path):
    sw = sampling.load(write_sweep(tmp_path, tiny("chunk_size = 2")))
    a = sweep.run(sw, quiet=True).table
    sw8 = sampling.load(write_sweep(tmp_path, tiny("chunk_size = 8"), "s8.toml"))
    b = sweep.run(sw8, quiet=True).table
    pd.testing.assert_frame_equal(a, b)
    assert len(a) == 10 and list(a.controller[:2]) == ["adaptive", "non_adaptive"]
    # rows equal the same rollouts run one by one
    values, _ = sampling.draw(sw, np.array([3]))
    cfg = sw.sim_config()
    host = batching.params_for(sw, values, np.array([3]))
    for i, ctrl in enumerate(("adaptive", "non_adaptive")):
        one = jax.device_get(summarize(rollout_jit(jax.tree.map(lambda x: jnp.asarray(x[i]), host), cfg), cfg))
        row = a[(a["sample"] == 3) & (a.controller == ctrl)].iloc[0]
        assert row["final_position_error_m"] == pytest.approx(float(one["final_position_error_m"]), rel=1e-6)
        assert row["gamma_x_hat"] == pytest.approx(float(one["gamma_xy_hat"][0]), rel=1e-6, abs=1e-9)
        assert row["controller.gains.k_pxy"] == pytest.approx(float(host.controller.gains.k_pxy[i]))


def test_calls_in_cache_sized_blocks_give_the_same_bits(tmp_path, monkeypatch):
    """A chunk run as several calls (the rows that fit the cache, the last call padded) gives
    the table of one call, bit for bit."""
    sw = sampling.load(write_sweep(tmp_path, tiny("chunk_size = 8")))
    whole = sweep.run(sw, quiet=True).table
    calls = []
    real = batching.in_blocks
    monkeypatch.setattr(batching, "rows_per_device", lambda: 3)  # 16 rows of a chunk -> calls of 3 per device
    monkeypatch.setattr(batching, "in_blocks", lambda host, run, size, count: calls.append(count) or real(host, run, size, count))
    blocked = sweep.run(sw, quiet=True).table
    assert calls and min(calls) > 1
    pd.testing.assert_frame_equal(whole, blocked, check_exact=True)


def test_bad_rollouts_are_flagged_and_the_rest_complete(tmp_path):
    sw = sampling.load(write_sweep(tmp_path, """
        n = 1
        horizon = 1.0
        controllers = ["adaptive"]
        [set]
        "sim.diverge_position" = 5.0
        [axes."wind.force"]
        dist = "list"
        values = [[0.5, 0.6, 0.0], [300.0, 0.0, 0.0], [0.0, 0.5, 0.0]]
        [axes."initial.omega"]
        dist = "list"
        values = [[0.0, 0.0, 0.0], [1e30, 0.0, 0.0]]
    """))
    t = sweep.run(sw, quiet=True).table
    by = {(r["wind.force.x"], r["initial.omega.x"] > 0): r["status"] for _, r in t.iterrows()}
    assert len(by) == 6 and by[(300, False)] == "diverged"
    assert by[(0.5, True)] == by[(0.0, True)] == by[(300, True)] == "non_finite"
    assert by[(0.5, False)] == by[(0.0, False)] == "not_settled"  # 1 s: fine, just not settled yet
    ok = t[t.status == "not_settled"]
    assert np.isfinite(ok.final_position_error_m).all() and (ok.final_position_error_m < 1.0).all()


def test_interrupt_and_resume_lose_and_duplicate_nothing(tmp_path):
    path = write_sweep(tmp_path, tiny("chunk_size = 2"))
    out = tmp_path / "out"
    first = sweep.run(sampling.load(path), out, quiet=True, max_chunks=1)  # "killed" after one chunk
    assert not first.manifest["complete"] and not (out / "results.parquet").exists()
    chunk0 = out / "chunks" / "chunk-00000.parquet"
    stamp = chunk0.stat().st_mtime_ns
    with pytest.raises(ConfigError, match="--resume"):
        sweep.run(sampling.load(path), out, quiet=True)
    done = sweep.run(sampling.load(path), out, resume=True, quiet=True)
    assert done.manifest["complete"] and chunk0.stat().st_mtime_ns == stamp
    assert done.manifest["new_rollouts"] == 6  # 3 draws x 2 controllers left after the first chunk
    table = pd.read_parquet(out / "results.parquet")
    assert not table.duplicated(["sample", "controller"]).any() and len(table) == 10
    pd.testing.assert_frame_equal(table, sweep.run(sampling.load(path), quiet=True).table)
    traces = pd.read_parquet(out / "traces.parquet")
    assert set(traces["sample"]) == {0, 1}
    # strict JSON (Python wrote Infinity and NaN, which JSON has not): the resume above read it back
    man = json.loads((out / "manifest.json").read_text(), parse_constant=lambda c: pytest.fail(f"not JSON: {c}"))
    assert man["complete"] and man["versions"]["jax"] == jax.__version__ and man["run_config"]["actuator"]["fault_time"] == math.inf
    other = write_sweep(tmp_path, tiny("chunk_size = 2").replace("n = 5", "n = 6"), "other.toml")
    with pytest.raises(ConfigError, match="different sweep"):
        sweep.run(sampling.load(other), out, resume=True, quiet=True)


def test_two_devices_equal_one(tmp_path):
    path = write_sweep(tmp_path, tiny("chunk_size = 3"))
    one = sweep.run(sampling.load(path), quiet=True).table
    code = (f"import qjax; qjax.use_cpu_devices(2); import jax; assert len(jax.devices()) == 2; from qjax.study import sampling, sweep; "
            f"sweep.run(sampling.load({str(path)!r}), {str(tmp_path / 'two')!r}, quiet=True)")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    two = pd.read_parquet(tmp_path / "two" / "results.parquet")
    assert json.loads((tmp_path / "two" / "manifest.json").read_text())["devices"] == ["cpu:0", "cpu:1"]
    pd.testing.assert_frame_equal(one, two)


@pytest.mark.parametrize("plant_model, alloc", [("physical", "exact"), ("paper", "paper")])
def test_numpy_twin_matches_jax(plant_model, alloc):
    spec = config.load(BASE, ["sim.horizon=1.5", "sim.trace_every=0", "sim.dtype='float64'", f"sim.plant='{plant_model}'", f"sim.allocation='{alloc}'",
                              "vehicle.com=[0.03, -0.02, 0.01]"])  # fmt: skip
    cfg = spec.sim_config()
    batch = config.stack([config.to_params(spec, c) for c in ("adaptive", "non_adaptive")])
    jx = jax.device_get(summarize(rollout_batch(batch, cfg), cfg))
    tw = Twin(jax.device_get(batch), cfg).run()
    for k in ("final_position_error_m", "ise_position", "gamma_z_hat", "gamma_xy_hat", "com_hat_m", "peak_tilt_deg", "clipped_fraction"):
        np.testing.assert_allclose(np.asarray(jx[k], float), tw[k], rtol=1e-9, atol=1e-12, err_msg=k)


def test_bench_runs_and_its_twin_agrees():
    from qjax import bench

    rep = bench.run(sizes=(1, 8), horizon=0.02, numpy_horizon=0.01, log=lambda *_: None)
    assert {(r["n"], r["dtype"]) for r in rep["results"]} == {(1, "float32"), (8, "float32"), (1, "float64"), (8, "float64")}
    assert all(r["env_steps_per_s"] > 0 and r["compile_s"] >= 0 for r in rep["results"])
    assert rep["numpy_twin"]["max_rel_diff_vs_jax"] < 1e-9
    assert "jax_float32_all_devices_vs_numpy_float64_n8" in rep["ratios"]
