"""Which swept parameters drive a metric: gradients, variance (Sobol'), rank correlation,
and between-level comparisons for discrete axes.

* **Gradient sensitivity** (``sensitivity_draws > 0`` in the sweep file): for each controller
  and each component ``j`` of a continuous axis, ``mean_i |d metric_i / d x_ij| * sd_j`` over
  the sweep's first draws, by the exact derivative through the whole rollout (the keys of
  stochastic scenarios held fixed): forward mode, one tangent per component, for a narrow batch
  such as the default 16 draws (:func:`qjax.study.objectives.forward_cheaper`), else
  ``jax.grad`` with the scan checkpointed; ``sd_j`` is the spread (standard deviation) of the
  component's draws. It is a local measure averaged over the draws, in the metric's units.
* **Sobol' indices** (``sampling = "saltelli"``): the sweep's draws are then Saltelli's design
  (:mod:`qjax.study.design`), ``n (G + 2)`` draws for ``G`` axes; the report computes
  first-order and total indices per axis with SALib, with bootstrap 95 % CIs. Variance-based,
  global, model-free.
* **Spearman's rank correlation** of every swept column with the metric, from the Monte-Carlo
  table itself (every sweep, no extra rollouts).
* **Discrete axes** (grid, list, choice) are ranked by the spread of the per-level medians and
  a Kruskal-Wallis test between the levels.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pandas as pd

from qjax import rollout, xla
from qjax.study import batch as batching
from qjax.study import design, objectives

# ----------------------------------------------------------------------------- Saltelli design


def sobol_indices(axes: dict, y: np.ndarray, seed: int = 0, resamples: int = 500) -> pd.DataFrame:
    """First-order and total Sobol' indices per axis (with bootstrap 95 % CIs) of outputs ``y``
    in the order of the Saltelli design."""
    from SALib.analyze import sobol

    prob = design.problem(axes)
    y = np.asarray(y, float)
    si = sobol.analyze(prob, y, calc_second_order=False, num_resamples=resamples, conf_level=0.95, seed=seed)
    names = list(dict.fromkeys(prob["groups"]))
    return pd.DataFrame({"parameter": names, "S1": si["S1"], "S1_ci": si["S1_conf"], "ST": si["ST"], "ST_ci": si["ST_conf"]})


# ----------------------------------------------------------------------------- the drawn coordinates


def polar_axes(axes: dict) -> dict[str, str]:
    """Axes drawn in polar form: ``path -> "horizontal" | "disk" | "ball"`` (a magnitude and a
    direction, not x and y: the metric depends on the magnitude, and x, y are not what was drawn)."""
    from qjax.study import sampling

    return {p: ("horizontal" if isinstance(d, sampling.Horizontal) else d.dist) for p, (d, _) in axes.items()
            if isinstance(d, (sampling.Horizontal, sampling.Disk))}  # fmt: skip


def coordinate_names(path: str, kind: str) -> list[str]:
    mag = f"{path}.magnitude" if kind == "horizontal" else f"{path}.radius"
    return [mag] if kind == "ball" else [mag, f"{path}.direction_deg"]


def drawn_coordinates(table: pd.DataFrame, kinds: dict[str, str]) -> pd.DataFrame:
    """The polar coordinates of each polar axis (``kinds``: :func:`polar_axes`), as columns
    computed from the table's x, y (z)."""
    cols = {}
    for path, kind in kinds.items():
        x, y = table[f"{path}.x"].to_numpy(float), table[f"{path}.y"].to_numpy(float)
        names = coordinate_names(path, kind)
        z = table[f"{path}.z"].to_numpy(float) if kind == "ball" else 0.0
        cols[names[0]] = np.sqrt(x * x + y * y + z * z)
        if kind != "ball":
            cols[names[1]] = np.degrees(np.arctan2(y, x))
    return pd.DataFrame(cols, index=table.index)


def polar_gradient(g: np.ndarray, v: np.ndarray, kind: str) -> np.ndarray:
    """Gradients in x, y (z) -> (d/d magnitude, d/d direction in degrees) at the points ``v``."""
    if kind == "ball":
        r = np.linalg.norm(v[:, :3], axis=1)
        return (np.einsum("ni,ni->n", g[:, :3], v[:, :3]) / np.where(r > 0, r, 1.0))[:, None]
    x, y = v[:, 0], v[:, 1]
    r = np.hypot(x, y)
    radial = (g[:, 0] * x + g[:, 1] * y) / np.where(r > 0, r, 1.0)
    angular = (-g[:, 0] * y + g[:, 1] * x) * (math.pi / 180)  # per degree of direction
    return np.stack([radial, angular], 1)


# ----------------------------------------------------------------------------- from the table


def spearman(table: pd.DataFrame, columns: list[str], metric: str) -> pd.DataFrame:
    from scipy.stats import spearmanr

    rows = []
    for ctrl, df in table.groupby("controller", sort=False):
        y = df[metric].to_numpy(float)
        for c in columns:
            x = df[c].to_numpy(float)
            ok = np.isfinite(x) & np.isfinite(y)
            if ok.sum() < 3 or np.ptp(x[ok]) == 0 or np.ptp(y[ok]) == 0:
                continue
            rho, p = spearmanr(x[ok], y[ok])
            rows.append({"controller": ctrl, "parameter": c, "spearman": float(rho), "abs_spearman": abs(float(rho)), "p_value": float(p), "n": int(ok.sum())})
    df = pd.DataFrame(rows, columns=["controller", "parameter", "spearman", "abs_spearman", "p_value", "n"])
    return df.sort_values(["controller", "abs_spearman"], ascending=[True, False], kind="stable").reset_index(drop=True)


def between_levels(table: pd.DataFrame, columns: list[str], metric: str) -> pd.DataFrame:
    from scipy.stats import kruskal

    rows = []
    for ctrl, df in table.groupby("controller", sort=False):
        for c in columns:
            groups = [g[metric].dropna().to_numpy(float) for _, g in df.groupby(c)]
            groups = [g for g in groups if g.size]
            if len(groups) < 2:
                continue
            meds = [float(np.median(g)) for g in groups]
            try:
                p = float(kruskal(*groups).pvalue)
            except ValueError:  # all values equal
                p = 1.0
            rows.append({"controller": ctrl, "parameter": c, "levels": len(groups), "median_spread": max(meds) - min(meds), "kruskal_p": p})
    return pd.DataFrame(rows, columns=["controller", "parameter", "levels", "median_spread", "kruskal_p"])


# ----------------------------------------------------------------------------- gradients


def _rows(xs, batch, keep, cfg, metric: str):
    """The surrogate ``metric`` of each row (0 where not kept), the axes ``xs`` inserted into ``batch``."""
    import jax
    import jax.numpy as jnp

    from qjax.rollout import rollout

    res = jax.vmap(rollout, in_axes=(0, None))(batching.insert(batch, xs), cfg)
    return jnp.where(keep, objectives.surrogate(res, cfg, metric), 0.0)


def _total(xs, batch, keep, cfg, metric: str):
    """The surrogate ``metric`` summed over the kept rows."""
    return _rows(xs, batch, keep, cfg, metric).sum()


@functools.cache
def _gradient_program():
    """``grad(_total)``, one jitted function: controllers of one family, with the same shapes,
    share one compiled program (the batch is an argument, not a constant of the program)."""
    import jax

    return xla.jit(jax.grad(_total), static_argnames=("cfg", "metric"))


def _total_gradient(xs, batch, keep, cfg, metric):
    return _gradient_program()(xs, batch, keep, cfg=cfg, metric=metric)


@functools.cache
def _forward_program():
    """The same gradient by forward mode (:func:`qjax.study.objectives.forward_mode`, one
    tangent per component of a row), one jitted function as :func:`_gradient_program`."""

    def grad(xs, batch, keep, tangents, cfg, metric, comps):
        along = objectives.forward_mode(lambda x, b: (_rows(x, b, keep, cfg, metric), None))
        return objectives.gradient_of(along(xs, batch, tangents)[1], xs, list(comps))

    return xla.jit(grad, static_argnames=("cfg", "metric", "comps"))


def _forward_gradient(xs, batch, keep, cfg, metric):
    tangents, comps = objectives.unit_tangents(xs)
    return _forward_program()(xs, batch, keep, tangents, cfg=rollout.for_jvp(cfg), metric=metric, comps=tuple(comps))


def gradient(sw, controller: str, n: int, metric: str = "ise", checkpoint_every: int = 25) -> pd.DataFrame:
    """Gradient sensitivity of ``metric`` (a :mod:`qjax.study.worst` surrogate) to every
    component of every continuous axis, over the sweep's first ``n`` draws (see the module doc);
    its ``draws`` column: how many it differentiated (fewer where the sweep has fewer, or its
    constraints reject some)."""
    import jax
    import jax.numpy as jnp

    from qjax.controllers import family_of
    from qjax.study import constraints, sampling

    one, _ = batching.one_controller(sw, controller)
    cont = [p for p, (d, _) in sw.axes.items() if p not in sw.grid_axes and not isinstance(d, (sampling.Fixed, sampling.Choice))]
    if not cont or n <= 0:
        return pd.DataFrame(columns=["controller", "parameter", "mean_abs_gradient", "spread", "sensitivity"])
    cfg = dataclasses.replace(one.sim_config(), controller=family_of(controller), checkpoint_every=checkpoint_every,
                              soft_tilt=objectives.SOFT_TILT_BETA if metric == "peak_tilt" else 0.0)  # fmt: skip
    idx = np.arange(min(n, sw.n_samples))
    values, _ = sampling.draw(one, idx)
    bad = constraints.invalid(one, values, idx.size)[0]
    host = batching.params_for(one, values, idx, rejected=bad)
    batch = jax.tree.map(jnp.asarray, host)
    xs = {p: jnp.asarray(np.asarray(values[p], float)) for p in cont}

    by = _forward_gradient if objectives.cheaper_mode(xs) == "forward" else _total_gradient
    g = jax.device_get(by(xs, batch, jnp.asarray(~bad), cfg, metric))
    flat = rollout.flat_in(jax.tree.map(lambda x: x[0], batch), cfg)  # a derivative of 0 by construction is no measured 0
    rows = []
    polar = polar_axes(sw.axes)
    for p in cont:
        gp = np.asarray(g[p], float)[~bad].reshape(int((~bad).sum()), -1)
        allv = np.asarray(sampling.draw(sw, np.arange(min(sw.n_samples, 4096)))[0][p], float)
        allv = allv.reshape(allv.shape[0], -1)
        names = sampling.component_names(p, sw.axes[p][1])
        if p in polar:  # the coordinates the sweep draws: magnitude and direction
            gp = polar_gradient(gp, np.asarray(values[p], float).reshape(idx.size, -1)[~bad], polar[p])
            frame = pd.DataFrame(allv[:, :3] if allv.shape[1] >= 3 else np.c_[allv, np.zeros(len(allv))], columns=[f"{p}.x", f"{p}.y", f"{p}.z"])
            coords = drawn_coordinates(frame, {p: polar[p]})
            names, allv = list(coords.columns), coords.to_numpy(float)
        spread = allv.std(axis=0)
        for j, name in enumerate(names):
            if spread[j] == 0:
                continue
            mag = math.nan if p in flat else float(np.mean(np.abs(gp[:, j])))
            rows.append({"controller": controller, "parameter": name, "mean_abs_gradient": mag, "spread": float(spread[j]), "sensitivity": mag * float(spread[j])})
    df = pd.DataFrame(rows, columns=["controller", "parameter", "mean_abs_gradient", "spread", "sensitivity"]).assign(draws=int((~bad).sum()))
    return df.sort_values("sensitivity", ascending=False, kind="stable").reset_index(drop=True)


def write(sw, out) -> float:
    """Gradient sensitivity of every controller (the sweep's ``sensitivity_draws`` first draws)
    into ``DIR/sensitivity_gradient.csv``, for the report; returns the seconds it took."""
    import time

    from qjax.study import storage

    t0 = time.perf_counter()
    frames = [gradient(sw, c, sw.spec.sensitivity_draws, sw.spec.sensitivity_metric) for c in sw.spec.controllers]
    df = pd.concat(frames, ignore_index=True)
    storage.write_atomic(out / "sensitivity_gradient.csv", lambda tmp: df.to_csv(tmp, index=False))
    return time.perf_counter() - t0
