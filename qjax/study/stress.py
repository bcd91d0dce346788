"""``qjax stress``: each controller's failure boundary along one stress axis, with a CI.

Along one axis of a sweep (wind magnitude, CoM radius, turbulence intensity, latency, rotor
effectiveness ...) the convergence rate is a function of the level; the *boundary* at a
threshold q (default 50 % and 95 %) is the level where it crosses q. At each level the other
axes are drawn as the sweep draws them (fresh draws for every level), so the rate is averaged
over them.

* **Level.** A scalar axis is set to the level. A vector axis keeps its drawn direction and
  gets the level as its norm (in the x-y plane for ``horizontal`` and ``disk`` axes).
* **Design.** A first round at ``levels`` evenly spaced levels over ``--range``; then each of
  ``rounds`` rounds spends its draws at the current estimate of every controller's boundaries
  (where the rate is most uncertain), so the draws go where the boundary is.
* **Model.** A probit regression per controller, ``P(converged | level) = Phi(a + b level)``,
  fitted by maximum likelihood (Newton, scipy for Phi); the boundary is
  ``(Phi^-1(q) - a) / b``, its 95 % CI the delta method on the inverse Fisher information. A
  controller that converges at every level (or at none) has its boundary outside the range,
  said as such. The figure shows the rate at every level with its Wilson band, the fitted
  curve and the boundaries.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy.special import ndtr, ndtri

from qjax import config
from qjax.errors import ConfigError
from qjax.rollout import STATUS_NAMES, rollout_mixed, summarize
from qjax.study import batch as batching
from qjax.study import constraints, sampling, stats
from qjax.study import sweep as sweep_mod

MAX_LEVELS, MAX_N, MAX_ROUNDS = 1000, 65536, 20  # levels of round 0, draws per level (one batch), refinement rounds


def level_values(sw: sampling.Sweep, path: str, values: np.ndarray, level: float) -> np.ndarray:
    """Draws of ``path`` moved to ``level`` (see the module doc)."""
    dist, shape = sw.axes[path]
    v = np.array(values, float)
    if not shape:
        return np.full_like(v, level)
    dims = [0, 1] if isinstance(dist, (sampling.Horizontal,)) or (isinstance(dist, sampling.Disk) and dist.dist == "disk") else list(range(v.shape[1]))
    part = v[:, dims]
    n = np.linalg.norm(part, axis=1, keepdims=True)
    unit = np.where(n > 0, part / np.where(n > 0, n, 1.0), np.eye(len(dims))[0])
    v[:, dims] = unit * level
    return v


def default_range(sw: sampling.Sweep, path: str) -> tuple[float, float]:
    from qjax.study.worst import supports

    dist, shape = sw.axes[path]
    sup = supports(sw).get(path)
    if sup is not None and sup.kind == "radial":
        return 0.0, 2.0 * sup.r_hi
    if sup is not None and not shape:
        return float(sup.lo), float(sup.hi)
    if hasattr(dist, "points"):
        pts = np.asarray([np.linalg.norm(np.asarray(p, float)) for p in dist.points()])
        return float(pts.min()), float(pts.max())
    raise ConfigError(f"--range: give the levels to search for {path} (LOW HIGH)")


def probit_fit(x: np.ndarray, k: np.ndarray, n: np.ndarray):
    """MLE of ``P = Phi(a + b x)`` from ``k`` of ``n`` at levels ``x``: ``(a, b, cov)``, or None
    when the data do not pin a crossing down (see :func:`why_no_fit`). The likelihood is
    maximised on a standardised level with log-space Phi (scipy), from a start that cannot
    overshoot, then mapped back to the level's units; cov is the inverse Fisher information."""
    from scipy.optimize import minimize
    from scipy.special import log_ndtr

    if why_no_fit(x, k, n) is not None:
        return None
    s, m = (x.std() or 1.0), x.mean()
    xs = (x - m) / s

    def nll(theta):
        eta = theta[0] + theta[1] * xs
        return -float(np.sum(k * log_ndtr(eta) + (n - k) * log_ndtr(-eta)))

    def grad(theta):
        eta = theta[0] + theta[1] * xs
        r = k * np.exp(_log_phi(eta) - log_ndtr(eta)) - (n - k) * np.exp(_log_phi(eta) - log_ndtr(-eta))
        return -np.array([r.sum(), (r * xs).sum()])

    opt = minimize(nll, np.zeros(2), jac=grad, method="BFGS", options={"gtol": 1e-10, "maxiter": 500})
    theta = opt.x
    if not np.all(np.isfinite(theta)) or np.abs(theta).max() > 1e6:
        return None
    eta = theta[0] + theta[1] * xs
    p = np.clip(ndtr(eta), 1e-300, 1 - 1e-16)
    w = np.exp(2 * _log_phi(eta)) / (p * (1 - p)) * n
    X = np.stack([np.ones_like(xs), xs], 1)
    try:
        cov_s = np.linalg.inv(X.T @ (w[:, None] * X))
    except np.linalg.LinAlgError:
        return None
    a, b = theta[0] - theta[1] * m / s, theta[1] / s  # back to the level's units
    jac = np.array([[1.0, -m / s], [0.0, 1.0 / s]])
    return a, b, jac @ cov_s @ jac.T


def _log_phi(eta):
    return -0.5 * eta**2 - 0.5 * math.log(2 * math.pi)


def why_no_fit(x: np.ndarray, k: np.ndarray, n: np.ndarray) -> str | None:
    """Why the data cannot locate a boundary by a probit fit (None when they can): every rollout
    converged, none did, or the levels separate perfectly (all converged below a level and none
    above it: the likelihood has no maximum, the boundary lies in the gap but no fit places it)."""
    if n.sum() == 0:  # every draw rejected: it said "converged at every level"
        return "empty"
    if k.sum() == n.sum():
        return "all"
    if k.sum() == 0:
        return "none"
    order = np.argsort(x)
    kk, nn = k[order], n[order]
    for cut in range(1, len(x)):
        if (np.all(kk[:cut] == nn[:cut]) and np.all(kk[cut:] == 0)) or (np.all(kk[:cut] == 0) and np.all(kk[cut:] == nn[cut:])):
            return f"separated between {x[order][cut - 1]:.4g} and {x[order][cut]:.4g}"
    return None


def boundary(fit, q: float, z: float = stats.Z95, data=None) -> dict:
    """The level where the fitted rate crosses ``q``, with its 95 % CI: the profile-likelihood
    interval when the data ``(x, k, n)`` are given (it stays honest where few levels carry the
    information and the delta method's normal approximation explodes), else the delta method.
    A profile interval that reaches the edge of its search is open on that side (+-inf)."""
    a, b, cov = fit
    if b == 0:
        return {"level": math.nan, "ci_low": math.nan, "ci_high": math.nan}
    c = float(ndtri(q))
    lev = (c - a) / b
    g = np.array([-1.0 / b, -(c - a) / b**2])
    se = float(math.sqrt(max(g @ cov @ g, 0.0)))
    out = {"level": lev, "se": se, "ci_low": lev - z * se, "ci_high": lev + z * se, "ci": "delta method"}
    if data is not None:
        out.update(zip(("ci_low", "ci_high"), _profile_ci(data, c, lev, b, z * z)))
        out["ci"] = "profile likelihood"
    return out


def _profile_ci(data, c: float, lev: float, slope: float, crit: float) -> tuple[float, float]:
    """Levels L whose profile deviance ``2 (min_b nll(c + b (x - L)) - nll_min) <= crit``."""
    from scipy.optimize import minimize_scalar
    from scipy.special import log_ndtr

    x, k, n = (np.asarray(v, float) for v in data)
    span = max(float(x.max() - x.min()), 1e-12)

    def nll(b, L):
        eta = c + b * (x - L)
        return -float(np.sum(k * log_ndtr(eta) + (n - k) * log_ndtr(-eta)))

    def profile(L):
        sign = -1.0 if slope < 0 else 1.0  # the rate's direction is the fit's
        r = minimize_scalar(lambda t: nll(sign * math.exp(t), L), bounds=(-30.0, 30.0), method="bounded")
        return r.fun

    best = profile(lev)
    dev = lambda L: 2 * (profile(L) - best) - crit  # noqa: E731

    def edge(direction: float) -> float:
        inner, step = lev, span / 50
        for _ in range(60):
            outer = inner + direction * step
            if dev(outer) > 0:
                lo_, hi_ = inner, outer
                for _ in range(50):  # bisection on the crossing
                    mid = 0.5 * (lo_ + hi_)
                    lo_, hi_ = (mid, hi_) if dev(mid) <= 0 else (lo_, mid)
                return 0.5 * (lo_ + hi_)
            inner, step = outer, step * 1.5
        return direction * math.inf

    return edge(-1.0), edge(1.0)


def _converged(sw, res, cfg) -> np.ndarray:
    s = summarize(res, cfg)
    names = np.asarray(STATUS_NAMES, dtype=object)[np.asarray(s["status"])]
    return sweep_mod.converged_mask(sw.spec.criterion, names, s, cfg.settle_tol)


def check_args(levels: int, n: int, rounds: int, thresholds) -> None:
    for key, value, low, high in (("--levels", levels, 2, MAX_LEVELS), ("--n", n, 1, MAX_N), ("--rounds", rounds, 0, MAX_ROUNDS)):
        if not isinstance(value, int) or not low <= value <= high:  # a level's draws run as one batch: n bounds its memory
            raise ConfigError(f"{key}: must be a whole number in [{low}, {high}], got {value}")
    for q in thresholds:
        if not 0 < q < 1:
            raise ConfigError(f"--threshold: must be in (0, 1), got {q}")


def stress(sw: sampling.Sweep, axis: str, low: float | None = None, high: float | None = None, levels: int = 8, n: int = 32,
           rounds: int = 2, thresholds=(0.5, 0.95), log=print) -> dict:  # fmt: skip
    path = sampling.canonical(axis)
    if path not in sw.axes:
        raise ConfigError(f"--axis: {axis!r} is not an axis of this sweep; allowed: {', '.join(sw.axes)}")
    check_args(levels, n, rounds, thresholds)
    lo, hi = default_range(sw, path) if low is None or high is None else (low, high)
    if path in sw.grid_axes:  # the level replaces the grid's values: draw the rest of the sweep without this grid axis
        dist, shape = sw.axes[path]
        first = np.broadcast_to(np.asarray(dist.points()[0], float), shape).tolist()
        axes = {p: (sampling.Fixed(dist="fixed", value=first) if p == path else d) for p, (d, _) in sw.axes.items()}
        sw = sampling.Sweep(sw.spec.model_copy(update={"axes": axes, "heatmap": None}), sw.run, sw.source, sw.text)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ConfigError(f"--range: needs LOW < HIGH, both finite, got {lo}, {hi}")
    config.check_range({"--range": [float(lo), float(hi)]}, sw.run.sim.dtype, "")  # in float32, a level of 1e39 ran as inf
    _check_levels(sw, path, lo, hi)
    _check_copies(sw, path, n)
    controllers = list(sw.spec.controllers)
    cfg = sw.sim_config()
    rows: dict[str, list] = {c: [] for c in controllers}  # (level, converged) per rollout
    counter, rejected = [0], {}  # draws so far; level -> (draws that broke a constraint, the first one's reason)

    def run_level(level: float):
        idx = np.arange(counter[0], counter[0] + n)
        counter[0] += n
        values, _ = sampling.draw(sw, idx)
        values[path] = level_values(sw, path, values[path], level)
        bad, why = constraints.invalid(sw, values, n)
        if bad.any():  # not run: a CoM out past the inertia, say (they were dropped without a word)
            rejected[level] = (rejected.get(level, (0, ""))[0] + int(bad.sum()), why[int(np.flatnonzero(bad)[0])])
        host = batching.params_for(sw, values, idx, rejected=bad)
        res = rollout_mixed(host, cfg, batching.row_families(controllers, n))
        conv = _converged(sw, res, cfg).reshape(n, len(controllers))
        for j, c in enumerate(controllers):
            rows[c].extend((level, bool(v)) for v in conv[~bad, j])

    def fits():
        out = {}
        for c in controllers:
            lv = np.array([r[0] for r in rows[c]])
            cv = np.array([r[1] for r in rows[c]])
            u = np.unique(lv)
            k = np.array([cv[lv == x].sum() for x in u])
            m = np.array([(lv == x).sum() for x in u])
            out[c] = (u, k, m, probit_fit(u, k, m))
        return out

    log(f"stress: round 0, {levels} levels x {n} draws x {len(controllers)} controllers (compiling first)")
    for level in np.linspace(lo, hi, levels):
        run_level(float(level))
    for r in range(rounds):
        f = fits()
        targets = set()
        for c, (_, _, _, fit) in f.items():
            if fit is None:
                continue
            for q in thresholds:
                b = boundary(fit, q)["level"]
                if math.isfinite(b):
                    targets.add(float(np.clip(b, lo, hi)))
        for level in sorted(targets):
            run_level(level)
        log(f"stress: round {r + 1}: {len(targets)} levels at the boundaries, {counter[0]} draws so far")
    f = fits()
    result = {"axis": path, "range": [lo, hi], "thresholds": list(thresholds), "draws": counter[0], "controllers": {},
              "rejected": [{"level": x, "draws": k, "reason": r} for x, (k, r) in sorted(rejected.items())]}  # fmt: skip
    if rejected:
        k, (x, (_, r)) = sum(v[0] for v in rejected.values()), min(rejected.items())
        log(f"stress: {k} of {counter[0]} draws broke a constraint and did not run, at {len(rejected)} level(s) (first at {x:g}: {r})")
    least = 0.0 if sw.axes[path][1] else constraints.bounds_of(path).get("ge")  # a vector axis's level is its norm
    result["controllers"] = {c: _entry(u, k, m, fit, lo, hi, thresholds, least) for c, (u, k, m, fit) in f.items()}
    return result


def _entry(u, k, m, fit, lo: float, hi: float, thresholds, least: float | None = None) -> dict:
    """One controller's levels (rate, Wilson band) and boundaries, from its fit (None: a note)."""
    entry = {"levels": [{"level": float(x), "n": int(mm), "converged": int(kk), "rate": kk / mm,
                         "wilson": list(stats.wilson(int(kk), int(mm)))} for x, kk, mm in zip(u, k, m)]}  # fmt: skip
    if fit is None:
        ran = (float(u.min()), float(u.max())) if u.size else (lo, hi)  # the levels that ran, not the range asked for
        note = _no_fit_note(why_no_fit(u, k, m), *ran, cut=(ran[0] > lo, ran[1] < hi), floor=least is not None and ran[0] <= least)
        entry["boundaries"] = {str(q): {"level": None, "note": note} for q in thresholds}
        return entry
    entry["probit"] = {"a": fit[0], "b": fit[1]}
    entry["boundaries"] = {}
    for q in thresholds:
        bd = boundary(fit, q, data=(u, k, m))
        bd["inside_range"] = bool(lo <= bd["level"] <= hi)
        if not bd["inside_range"]:
            bd["note"] = f"outside the searched range [{lo:g}, {hi:g}]: the fit extrapolates to {bd['level']:.4g}"
        entry["boundaries"][str(q)] = bd
    return entry


def _check_levels(sw: sampling.Sweep, path: str, lo: float, hi: float) -> None:
    """Refuse a range of levels the axis cannot take: a scalar's bounds (a mass > 0), an event
    time past the horizon, a gust shorter than the sampled air resolves, or a negative norm of
    a vector axis (the level is its norm)."""
    shape = sw.axes[path][1]
    why = constraints.range_breaks(path, lo, hi) if not shape else ("the level of a vector axis is its norm, >= 0" if lo < 0 else None)
    rule = constraints.timing_rule(sw, path)
    if why is None and rule is not None and constraints.breaks_timing(sw, path, [lo, hi]).any():  # a level past the horizon has no event
        why = rule
    if why is not None:
        raise ConfigError(f"--range: {lo:g} to {hi:g} reaches past what {path} may be: {why}")


def _check_copies(sw: sampling.Sweep, path: str, n: int) -> None:
    """Refuse more draws per level than there are distinct rollouts where nothing is drawn at
    random (a scalar level, grid and fixed axes, no noise): the draws cycle through the grid's
    cells, and the copies would be counted as independent. (A stressed grid axis is fixed by now.)"""
    if n > sw.n_cells and not sw.draws_at_random(level=path):
        raise ConfigError(f"--n: {n} draws per level would be copies of {sw.n_cells} distinct rollout(s), since nothing is drawn at random "
                          f"and nothing is noisy ({sw.n_cells} grid cell(s)); the rates would count them as independent: use --n {sw.n_cells}")


def _no_fit_note(why: str | None, lo: float, hi: float, cut=(False, False), floor: bool = False) -> str:
    """``lo``, ``hi``: the lowest and highest levels that ran; ``cut``: whether levels below,
    above them broke a constraint and did not run; ``floor``: ``lo`` is the least level the axis
    takes (a norm's 0), so that no boundary can lie below it."""
    if why == "empty":
        return "no draw ran: every one broke a constraint"
    if why == "all":
        return f"converged at every level up to {hi:g}: the boundary lies above " + ("it (the levels above broke a constraint)" if cut[1] else "the range")
    if why == "none" and floor:
        return (f"converged at no level from {lo:g}, the least this axis takes: the boundary is not along it (even there every "
                "rollout fails; look at the other axes, the horizon and the tolerance)")
    if why == "none":
        return f"converged at no level from {lo:g}: the boundary lies below " + ("it (the levels below broke a constraint)" if cut[0] else "the range")
    if why is not None:
        return f"the data {why}: the boundary lies in that gap, but no probit fit can place it; add levels or draws there"
    return "the probit fit failed on these data (no maximum found)"


def figure(result: dict, path: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qjax.study.figures import color_of, linestyle_of, save
    from qjax.study.labels import axis_label

    fig, ax = plt.subplots(figsize=(8, 4.5))
    lo, hi = result["range"]
    grid = np.linspace(lo, hi, 200)
    drawn = 0
    for i, (c, e) in enumerate(result["controllers"].items()):
        col, ls = color_of(c, i), linestyle_of(c, i)
        x = np.array([v["level"] for v in e["levels"]])
        rate = np.array([v["rate"] for v in e["levels"]])
        w = np.array([v["wilson"] for v in e["levels"]], float).reshape(-1, 2)  # no level ran: none
        ax.errorbar(x, rate, yerr=np.clip([rate - w[:, 0], w[:, 1] - rate], 0, None), fmt="o", ms=4, capsize=2, color=col,
                    label=f"{c}: rate per level (95 % Wilson)")  # fmt: skip
        if "probit" in e:
            ax.plot(grid, ndtr(e["probit"]["a"] + e["probit"]["b"] * grid), color=col, ls=ls, label=f"{c}: probit fit")
            for q, bd in e["boundaries"].items():
                if bd.get("level") is not None and math.isfinite(bd["level"]) and bd.get("inside_range", True):
                    lo_ci, hi_ci = max(bd["ci_low"], lo - (hi - lo)), min(bd["ci_high"], hi + (hi - lo))  # an open side drawn to the edge
                    ax.errorbar([bd["level"]], [float(q)], xerr=[[bd["level"] - lo_ci], [hi_ci - bd["level"]]],
                                fmt="D", ms=6, capsize=4, color=col, mfc="white")  # fmt: skip
                    drawn += 1
    for q in result["thresholds"]:
        ax.axhline(q, color="gray", lw=0.8, ls=":")
    title = ("Failure boundary (diamonds: boundary level at each threshold, 95 % profile-likelihood CI)" if drawn else
             "No boundary located inside the range (see the notes in stress.json)")  # fmt: skip
    ax.set(xlabel=f"stress level: {axis_label(result['axis'])}", ylabel="convergence rate", ylim=(-0.03, 1.03), xlim=(lo - 0.03 * (hi - lo), hi + 0.03 * (hi - lo)),
           title=title)  # fmt: skip
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return save(fig, path).name


def run(sweep_path: str, axis: str, out_dir: str, low=None, high=None, levels: int = 8, n: int = 32, rounds: int = 2,
        thresholds=(0.5, 0.95), log=print, requirement: str | None = None) -> dict:  # fmt: skip
    """``requirement``: the rate located is that of this [[requirement]] holding (the sweep's
    criterion becomes ``requirement:NAME``)."""
    import pandas as pd

    from qjax.study import storage

    sw = sampling.load(sweep_path)
    if requirement is not None:
        sw = sampling.Sweep(sw.spec.model_copy(update={"criterion": f"requirement:{requirement}"}), sw.run, sw.source, sw.text)
    with storage.nothing_left_on_refusal(out_dir):
        out = storage.check_writable(out_dir)
        result = stress(sw, axis, low, high, levels, n, rounds, thresholds, log=log)
    result["figure"] = figure(result, out / "stress.png")
    storage.write_json(result, out / "stress.json")
    flat = [{"controller": c, **{k: v for k, v in lv.items() if k != "wilson"}, "wilson_low": lv["wilson"][0], "wilson_high": lv["wilson"][1]}
            for c, e in result["controllers"].items() for lv in e["levels"]]  # fmt: skip
    storage.write_atomic(out / "stress.csv", lambda tmp: pd.DataFrame(flat).to_csv(tmp, index=False))
    return result
