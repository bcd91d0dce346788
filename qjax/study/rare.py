"""Rare-event estimators of ``P(g(U) <= 0)`` for ``U`` standard normal in ``d`` dimensions.

They see the limit state only through a :class:`LimitState`: a batched ``value`` and, for FORM
and SORM, a batched ``value_and_grad``, both counting the rollouts they cost (a gradient at its
measured cost in forward rollouts). Nothing here knows of rollouts, so the same code is checked
on closed-form limit states (``tests/test_reliability.py``) and used on qjax's.

* :func:`form`: the design point by the improved HL-RF iteration (Zhang and Der Kiureghian
  1995: the HL-RF direction, a step halved until the merit ``|u|^2 / 2 + c |g|`` decreases),
  from several starts at once; distinct design points are kept. ``P_FORM = sum Phi(-beta_k)``
  over them (first-order series bound; exact for one hyperplane).
* :func:`sorm`: the principal curvatures at a design point, from the Hessian by central
  differences of the exact gradient; Breitung's and Hohenbichler-Rackwitz's corrections.
* :func:`importance`: importance sampling from the mixture ``sum_k w_k N(u*_k, I)``,
  ``w_k ~ Phi(-beta_k)``, with a defensive 10 % of ``N(0, I)`` (every weight <= 10); at least four
  batches; the CI is the normal one on the mean, with the effective sample size.
* :func:`subset`: subset simulation (Au and Beck 2001), modified Metropolis with a unit normal
  proposal per coordinate, every level's chains one batch per step; the coefficient of
  variation from Au and Beck's chain-correlation factor, the CI log-normal on it. Independent
  runs are averaged until the target coefficient of variation or the budget.
* :func:`monte_carlo`: plain Monte-Carlo with the Clopper-Pearson interval.

Every estimate reports the rollouts it cost and plain Monte-Carlo's ``(1 - P) / (P cov^2)`` for
the same coefficient of variation.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable

import numpy as np
from scipy.special import logsumexp, ndtr, ndtri

from qjax.study import stats

Z = stats.Z95

METHOD_NAMES = {"form": "FORM", "sorm": "SORM (Breitung)", "is": "importance sampling", "subset": "subset simulation",
                "nais": "NAIS (OpenTURNS)", "mc": "Monte-Carlo (Clopper-Pearson)"}  # fmt: skip
# what each estimate assumes (the report's last column and docs/reliability.md)
METHOD_NOTES = {
    "form": "g linear at each design point and the design points' domains disjoint; no error estimate",
    "sorm": "g quadratic at each design point (curvatures from central differences of the gradient); no error estimate",
    "is": "every important failure region near a design point FORM found (a defensive 10 % of N(0, I) bounds the weights); CI normal on the mean",
    "subset": "chains mix inside each level; cov is Au and Beck's upper bound, CI log-normal",
    "nais": "the adapted kernel density covers the failure domain; its cov is that of the last level's importance sampling (the adaptation is not counted), CI normal",
    "mc": "none (exact binomial interval); its stop at the target cov is sequential",
}


@dataclasses.dataclass
class LimitState:
    """``g`` on standard-normal points ``(n, d) -> (n,)`` (failure: ``g <= 0``; a diverged
    rollout is ``-inf``), its gradient, and the rollouts spent so far: whole rollouts and
    gradient rows counted apart, so that what an estimator spent without gradients is a whole
    number (``since``), not a difference of float sums."""

    value_fn: Callable
    dim: int
    grad_fn: Callable | None = None  # (n, d) -> (g (n,), dg/du (n, d))
    grad_cost: float = 1.0  # rollouts per gradient row
    runs: int = 0  # rollouts evaluated
    grad_rows: int = 0  # gradient rows evaluated, each ``grad_cost`` rollouts
    record: int = 0  # keep up to this many evaluated points (for figures)
    _seen: list = dataclasses.field(default_factory=list)

    def mark(self) -> tuple[int, int]:
        """What has been spent so far, for :meth:`since`."""
        return self.runs, self.grad_rows

    def since(self, mark: tuple[int, int]) -> float:
        """Rollouts spent since ``mark``, a gradient row counted as ``grad_cost`` of them (an
        int where no gradient was taken)."""
        runs, rows = self.runs - mark[0], self.grad_rows - mark[1]
        return runs + rows * self.grad_cost if rows else runs

    def value(self, u: np.ndarray) -> np.ndarray:
        self.runs += len(u)
        g = np.asarray(self.value_fn(np.asarray(u, float)), float)
        if self.record and sum(len(a) for a, _ in self._seen) < self.record:
            self._seen.append((np.asarray(u, float)[:2000], g[:2000]))
        return g

    def seen(self) -> tuple[np.ndarray, np.ndarray]:
        """The evaluated points kept (``record``) and their ``g``."""
        if not self._seen:
            return np.zeros((0, self.dim)), np.zeros(0)
        return np.concatenate([a for a, _ in self._seen]), np.concatenate([b for _, b in self._seen])

    def value_and_grad(self, u: np.ndarray):
        self.grad_rows += len(u)
        g, dg = self.grad_fn(np.asarray(u, float))
        return np.asarray(g, float), np.asarray(dg, float)


def mc_equivalent(p: float, cov: float) -> float:
    """Rollouts plain Monte-Carlo needs for a coefficient of variation ``cov`` at probability ``p``."""
    return (1 - p) / (p * cov * cov) if p > 0 and cov > 0 else math.inf


def estimate_record(method: str, p: float, lo: float, hi: float, cov: float, ls: LimitState, spent0: tuple, t0: float, **extra) -> dict:
    spent = ls.since(spent0)
    return {"method": method, "p": p, "ci": [lo, hi], "cov": cov, "rollouts": spent, "wall_s": time.perf_counter() - t0,
            "mc_equivalent": mc_equivalent(p, cov), "beta_equivalent": float(-ndtri(p)) if 0 < p < 1 else math.nan, **extra}  # fmt: skip


# ----------------------------------------------------------------------------- FORM


def _merit(u, g, c):
    return 0.5 * np.sum(u * u, 1) + c * np.abs(g)


def _hlrf_direction(u, g, dg):
    """HL-RF's step to the linearised limit state's nearest point; not finite where the limit
    state is flat (no gradient to follow)."""
    n2 = np.maximum(np.sum(dg * dg, 1), 1e-300)
    with np.errstate(over="ignore", invalid="ignore"):
        return ((np.sum(dg * u, 1) - g) / n2)[:, None] * dg - u


def _converged(u, g, dg, g0, tol):
    alpha = -dg / np.maximum(np.linalg.norm(dg, axis=1, keepdims=True), 1e-300)
    along = np.sum(alpha * u, 1, keepdims=True) * alpha
    return (np.abs(g) <= tol * np.maximum(np.abs(g0), 1e-12)) & (np.linalg.norm(u - along, axis=1) <= tol * np.maximum(1, np.linalg.norm(u, axis=1)))


def _line_search(ls, u, d, g, dg, c, halvings: int):
    """The longest step ``2^-j`` along ``d`` whose merit is below the current one, per row; a row
    that no step improves stays where it is (it took the last, shortest step: where the limit
    state is flat, its HL-RF step is ~1e300 long, and its iterates ran off to inf and NaN)."""
    m0 = _merit(u, g, c)
    lam = np.ones(len(u))
    todo = np.ones(len(u), bool)
    for _ in range(halvings):
        cand = u[todo] + lam[todo, None] * d[todo]
        ok = _merit(cand, ls.value(cand), c[todo]) < m0[todo]
        idx = np.flatnonzero(todo)
        todo[idx[ok]] = False
        lam[idx[~ok]] *= 0.5
        if not todo.any():
            break
    return u + np.where(todo, 0.0, lam)[:, None] * d


def form(ls: LimitState, starts: np.ndarray, iterations: int = 60, tol: float = 1e-4, halvings: int = 8) -> dict:
    """Improved HL-RF from every start at once; the distinct design points, nearest first."""
    t0, spent0 = time.perf_counter(), ls.mark()
    u = np.array(starts, float)
    g, dg = ls.value_and_grad(u)
    g0 = np.where(np.isfinite(g), g, 1.0)
    done, stalled = np.zeros(len(u), bool), np.zeros(len(u), bool)
    steps = np.zeros(len(u), int)
    for _ in range(iterations):
        done |= np.isfinite(g) & _converged(u, g, dg, g0, tol)
        live = np.flatnonzero(~done & ~stalled & np.isfinite(g) & np.all(np.isfinite(dg), 1))
        if not live.size:
            break
        d = _hlrf_direction(u[live], g[live], dg[live])
        flat = ~np.all(np.isfinite(d), axis=1)
        stalled[live[flat]] = True  # a flat limit state (a failure that never happens): no step to take
        live, d = live[~flat], d[~flat]
        if not live.size:
            break
        c = 2 * np.linalg.norm(u[live], axis=1) / np.maximum(np.linalg.norm(dg[live], axis=1), 1e-300) + 10.0
        new = _line_search(ls, u[live], d, g[live], dg[live], c, halvings)
        moved = np.any(new != u[live], axis=1)
        stalled[live[~moved]] = True  # no step lowers its merit: that start is given up, not re-evaluated
        live = live[moved]
        if live.size:
            u[live] = new[moved]
            g[live], dg[live] = ls.value_and_grad(u[live])
            steps[live] += 1
    points = distinct(u, g, dg, done)
    p = float(sum(ndtr(-pt["beta"]) for pt in points)) if points else math.nan
    return {"method": "form", "p": p, "ci": None, "cov": None, "design_points": points, "starts": len(u), "converged": int(done.sum()),
            "iterations": steps.tolist(), "rollouts": ls.since(spent0), "wall_s": time.perf_counter() - t0,
            "beta": points[0]["beta"] if points else math.nan}  # fmt: skip


def distinct(u, g, dg, done, cos_tol: float = 0.99) -> list[dict]:
    """Converged points with the same direction and distance merged, nearest the origin first."""
    order = np.argsort(np.linalg.norm(u, axis=1))
    kept: list[dict] = []
    for i in order:
        if not done[i]:
            continue
        norm = float(np.linalg.norm(dg[i]))
        alpha = -dg[i] / max(norm, 1e-300)
        beta = float(np.sign(alpha @ u[i]) * np.linalg.norm(u[i]))
        same = [k for k in kept if float(np.dot(k["alpha"], alpha)) > cos_tol and abs(k["beta"] - beta) <= 0.05 * max(abs(beta), 1)]
        if not same:
            kept.append({"u": u[i].tolist(), "beta": beta, "alpha": alpha.tolist(), "g": float(g[i]), "grad_norm": norm})
    for k in kept:
        k["alpha"] = list(k["alpha"])
        k["p_form"] = float(ndtr(-k["beta"]))
    return kept


# ----------------------------------------------------------------------------- SORM


def curvatures(u_star: np.ndarray, grad: np.ndarray, hessian: np.ndarray) -> np.ndarray:
    """Principal curvatures of ``g = 0`` at ``u*`` (positive: bending away from the origin)."""
    norm = np.linalg.norm(grad)
    alpha = -grad / norm
    # an orthonormal basis whose last vector is alpha
    q, _ = np.linalg.qr(np.column_stack([alpha, np.eye(len(alpha))]))
    basis = q[:, 1:] if abs(abs(q[:, 0] @ alpha) - 1) < 1e-9 else None
    if basis is None:  # pragma: no cover (QR's first column is alpha up to sign)
        raise ArithmeticError("curvature basis")
    tangent = basis.T @ hessian @ basis / norm
    return np.linalg.eigvalsh(0.5 * (tangent + tangent.T))


def sorm(ls: LimitState, point: dict, step: float = 1e-2) -> dict:
    """Breitung's and Hohenbichler-Rackwitz's SORM at one design point (Hessian by central
    differences of the exact gradient, step ``step`` in U)."""
    t0, spent0 = time.perf_counter(), ls.mark()
    u, d = np.asarray(point["u"], float), ls.dim
    rows = np.concatenate([u + step * np.eye(d), u - step * np.eye(d), u[None]])
    _, grads = ls.value_and_grad(rows)
    hess = (grads[:d] - grads[d : 2 * d]).T / (2 * step)
    kappa = curvatures(u, grads[-1], 0.5 * (hess + hess.T))
    beta = point["beta"]
    pf = float(ndtr(-beta))
    a = 1 + beta * kappa
    b = 1 + kappa * math.exp(-0.5 * beta * beta) / math.sqrt(2 * math.pi) / max(pf, 1e-300)
    breitung = pf / math.sqrt(np.prod(a)) if np.all(a > 0) else math.nan
    hr = pf / math.sqrt(np.prod(b)) if np.all(b > 0) else math.nan
    return {"beta": beta, "curvatures": kappa.tolist(), "p_breitung": breitung, "p_hohenbichler": hr, "p_form": pf,
            "rollouts": ls.since(spent0), "wall_s": time.perf_counter() - t0,
            "note": "" if np.all(a > 0) else "a curvature <= -1/beta (the failure surface curls round the origin): Breitung's formula does not apply"}  # fmt: skip


def sorm_all(ls: LimitState, form_result: dict, step: float = 1e-2) -> dict:
    t0, spent0 = time.perf_counter(), ls.mark()
    points = [sorm(ls, pt, step) for pt in form_result["design_points"]]
    p = float(sum(pt["p_breitung"] for pt in points)) if points else math.nan
    return {"method": "sorm", "p": p, "p_hohenbichler": float(sum(pt["p_hohenbichler"] for pt in points)) if points else math.nan,
            "ci": None, "cov": None, "points": points, "rollouts": ls.since(spent0), "wall_s": time.perf_counter() - t0}  # fmt: skip


# ----------------------------------------------------------------------------- sampling


def importance(ls: LimitState, centres: list, rng, target_cov: float = 0.1, budget: float = 1e5, batch: int = 1024,
               min_failures: int = 10, defensive: float = 0.1, min_batches: int = 4) -> dict:  # fmt: skip
    """Importance sampling from a mixture of unit normals at ``centres`` (dicts with u, beta);
    ``defensive > 0`` adds the standard normal itself with that weight (Hesterberg 1995), which
    bounds every weight by ``1 / defensive`` where the design points miss part of the domain."""
    t0, spent0 = time.perf_counter(), ls.mark()
    mu = np.array([c["u"] for c in centres], float)
    logw = np.log(np.maximum(ndtr(-np.array([c["beta"] for c in centres], float)), 1e-300))
    logw -= logsumexp(logw)
    if defensive > 0:
        mu = np.vstack([mu, np.zeros(ls.dim)])
        logw = np.append(logw + math.log1p(-defensive), math.log(defensive))
    s1 = s2 = 0.0
    n = k = 0
    w_fail = []
    while True:
        comp = rng.choice(len(mu), size=batch, p=np.exp(logw))
        u = mu[comp] + rng.standard_normal((batch, ls.dim))
        log_q = logsumexp(logw[None] - 0.5 * np.sum((u[:, None] - mu[None]) ** 2, 2), axis=1)
        w = np.exp(-0.5 * np.sum(u * u, 1) - log_q)
        hit = ls.value(u) <= 0
        wh = np.where(hit, w, 0.0)
        s1, s2, n, k = s1 + wh.sum(), s2 + (wh * wh).sum(), n + batch, k + int(hit.sum())
        w_fail.append(w[hit])
        p = s1 / n
        var = max(s2 / n - p * p, 0.0) / n
        cov = math.sqrt(var) / p if p > 0 else math.inf
        if (k >= min_failures and cov <= target_cov and n >= min_batches * batch) or ls.since(spent0) + batch > budget:
            break
    wf = np.concatenate(w_fail)
    ess = float(wf.sum() ** 2 / (wf * wf).sum()) if wf.size else 0.0
    sd = math.sqrt(var)
    return estimate_record("is", p, max(p - Z * sd, 0.0), p + Z * sd, cov, ls, spent0, t0, samples=n, failures=k, ess=ess, centres=len(mu))


def _gamma(ind: np.ndarray, p: float) -> float:
    """Au and Beck's correlation factor of one level from its chains' indicators ``(steps, chains)``."""
    ns, nc = ind.shape
    if p <= 0 or p >= 1 or ns < 2:
        return 0.0
    r0 = p * (1 - p)
    g = 0.0
    for k in range(1, ns):
        rk = np.sum(ind[:-k] * ind[k:]) / (nc * (ns - k)) - p * p
        g += 2 * (1 - k / ns) * rk / r0
    return max(g, 0.0)


def _mcmc_level(ls, rng, seeds, g_seeds, b, steps, kernel: str = "mma"):
    """Chains from every seed at once, kept in ``{g <= b}``: ``(steps, chains, d)`` states.

    ``kernel = "mma"``: Au and Beck's modified Metropolis (each coordinate moved by a normal of
    the seeds' spread, accepted against the normal density, then the candidate accepted if it
    stays in the level). ``"acs"``: adaptive conditional sampling (Papaioannou et al. 2015),
    ``u' = rho u + sqrt(1 - rho^2) e`` with the spread adapted towards 44 % acceptance; it
    keeps the standard normal invariant without a coordinate-wise test and mixes better deep
    in the tail."""
    u, g = seeds.copy(), g_seeds.copy()
    us, gs = [u.copy()], [g.copy()]
    sigma0 = np.clip(np.std(seeds, 0), 0.05, 1.0) if len(seeds) > 1 else np.ones(u.shape[1])
    log_lam = 0.0
    for k in range(steps - 1):
        if kernel == "mma":
            prop = u + sigma0 * rng.standard_normal(u.shape)
            accept = rng.uniform(size=u.shape) < np.exp(np.minimum(0.0, 0.5 * (u * u - prop * prop)))
            cand = np.where(accept, prop, u)
        else:
            sig = np.minimum(1.0, np.exp(log_lam) * sigma0)
            cand = np.sqrt(1 - sig * sig) * u + sig * rng.standard_normal(u.shape)
        gc = ls.value(cand)
        inside = gc <= b
        if kernel != "mma":
            log_lam += (inside.mean() - 0.44) / math.sqrt(k + 1)
        u, g = np.where(inside[:, None], cand, u), np.where(inside, gc, g)
        us.append(u.copy())
        gs.append(g.copy())
    return np.stack(us), np.stack(gs)


def subset_run(ls: LimitState, rng, n: int = 1000, p0: float = 0.1, max_levels: int = 30, kernel: str = "mma",
               cap: float = math.inf) -> dict | None:  # fmt: skip
    """One run of subset simulation: the estimate, its coefficient of variation and the levels
    (None, its rollouts spent, when the next level would take the run past ``cap`` rollouts)."""
    nc = max(1, int(round(p0 * n)))
    ns = n // nc
    if nc * ns > cap:
        return None
    start = ls.mark()
    u = rng.standard_normal((nc * ns, ls.dim))
    g = ls.value(u)
    chains = None  # level 0 is plain Monte-Carlo (no correlation)
    levels, p, d2, d1 = [], 1.0, 0.0, 0.0
    for _ in range(max_levels + 1):
        order = np.argsort(g, kind="stable")
        b = 0.5 * (g[order[nc - 1]] + g[order[nc]])
        last = b <= 0 or len(levels) == max_levels
        b = 0.0 if last else b
        ind = g <= b
        pi = float(ind.mean())
        gamma = 0.0 if chains is None else _gamma((chains <= b).astype(float), pi)
        di2 = (1 - pi) / (pi * g.size) * (1 + gamma) if pi > 0 else math.inf
        levels.append({"threshold": float(b), "p": pi, "gamma": gamma, "cov": math.sqrt(di2)})
        p, d2, d1 = p * pi, d2 + di2, d1 + math.sqrt(di2)
        if last or pi == 0:
            break
        if ls.since(start) + (ns - 1) * nc > cap:
            return None
        su, sg = _mcmc_level(ls, rng, u[order[:nc]], g[order[:nc]], b, ns, kernel)
        chains = sg
        u, g = su.reshape(-1, ls.dim), sg.reshape(-1)
    return {"p": p, "cov": math.sqrt(d2), "cov_upper": d1, "levels": levels}


def subset(ls: LimitState, rng, n: int = 1000, p0: float = 0.1, target_cov: float = 0.1, budget: float = 1e5, kernel: str = "mma",
           max_runs: int = 4) -> dict:  # fmt: skip
    """Subset simulation to a target coefficient of variation: a pilot run with ``n`` samples per
    level, then runs whose level size the pilot's cov sets (``n (cov / target)^2``, as the budget
    allows; wider levels are also wider batches). Runs are pooled by their level sizes; the cov
    is Au and Beck's upper bound (levels fully correlated), the CI log-normal on it."""
    t0, spent0 = time.perf_counter(), ls.mark()
    left = lambda: budget - ls.since(spent0)  # noqa: E731
    first = subset_run(ls, rng, n, p0, kernel=kernel, cap=left())
    if first is None:
        return estimate_record("subset", math.nan, math.nan, math.nan, math.inf, ls, spent0, t0, runs=0, level_sizes=[], p0=p0, kernel=kernel,
                       note=f"--budget: {budget} rollouts do not finish one run of {n} per level")  # fmt: skip
    runs, sizes = [first], [n]
    while len(runs) < max_runs:
        p, cov = _pooled(runs, sizes)
        per_sample = ls.since(spent0) / sum(sizes)  # rollouts per unit of level size so far
        if cov <= target_cov:
            break
        total = sum(sizes) * (cov / target_cov) ** 2 if math.isfinite(cov) else 2 * sum(sizes)
        size = int(min(total - sum(sizes), 0.9 * left() / per_sample))
        if size < n:
            break
        run = subset_run(ls, rng, size, p0, kernel=kernel, cap=left())
        if run is None:  # out of budget inside the run: its rollouts are spent, its estimate unused
            break
        runs.append(run)
        sizes.append(size)
    p, cov = _pooled(runs, sizes)
    s_ln = math.sqrt(math.log1p(cov * cov)) if math.isfinite(cov) else math.inf
    lo, hi = (p * math.exp(-Z * s_ln), p * math.exp(Z * s_ln)) if p > 0 else (0.0, math.nan)
    return estimate_record("subset", p, lo, hi, cov, ls, spent0, t0, runs=len(runs), level_sizes=sizes, p0=p0, kernel=kernel,
                   levels=[r["levels"] for r in runs], run_estimates=[r["p"] for r in runs])  # fmt: skip


def _pooled(runs, sizes) -> tuple[float, float]:
    w = np.asarray(sizes, float) / sum(sizes)
    ps = np.array([r["p"] for r in runs])
    p = float(w @ ps)
    var = float(np.sum((w * ps * np.array([r["cov_upper"] for r in runs])) ** 2))
    return p, (math.sqrt(var) / p if p > 0 else math.inf)


def monte_carlo(ls: LimitState, rng, target_cov: float = 0.1, budget: float = 1e5, batch: int = 4096, min_failures: int = 10) -> dict:
    """Plain Monte-Carlo in batches until the target cov (and ``min_failures``) or the budget."""
    t0, spent0 = time.perf_counter(), ls.mark()
    n = k = 0
    while True:
        m = int(round(min(batch, budget - ls.since(spent0))))
        if m <= 0:
            break
        k += int(np.sum(ls.value(rng.standard_normal((m, ls.dim))) <= 0))
        n += m
        p = k / n
        cov = math.sqrt((1 - p) / (n * p)) if k else math.inf
        if k >= min_failures and cov <= target_cov:
            break
    lo, hi = stats.clopper_pearson(k, n)
    return estimate_record("mc", k / n, lo, hi, cov, ls, spent0, t0, samples=n, failures=k)
