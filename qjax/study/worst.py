"""``qjax worst``: the worst case inside a sweep's supports, by projected gradient ascent.

Monte-Carlo finds typical behaviour; the worst case inside a bound is a maximisation. The
search:

1. **Supports.** Every random axis of the sweep becomes a set the search stays in, by
   projection: ``uniform`` a box, ``normal`` the box ``mean +- k sigma`` (cut by its truncation),
   ``relative`` the box ``base (1 +- spread)`` (or ``+- k std``), ``horizontal`` the annulus of
   its magnitude in the x-y plane, ``disk`` / ``ball`` the disk / ball of its radius. Grid, list,
   choice and fixed axes are *held* at each start's values (the Monte-Carlo phase visits their
   values); so are the keys of stochastic scenarios (turbulence, sensor noise): each start keeps
   its draw's key, and the Monte-Carlo phase is the search over keys. So, in effect, is an axis
   whose gradient is zero by construction (:func:`flat_axes`: an event time that acts as a step
   at a control period), which the log says; a sweep with no other axis is refused.
2. **Starts.** A Monte-Carlo phase (a quarter of the budget) ranks the sweep's own draws by the
   metric; the worst ``starts`` of them start the ascent.
3. **Ascent.** Adam (optax) on the coordinates scaled by each support's half-width, ascending a
   smooth surrogate of the metric through ``jax.value_and_grad`` of the whole rollout (scan
   checkpointed), projected back onto the supports after every step.
4. **Budget**, counted in rollouts: a forward rollout is 1, a gradient costs its *measured*
   time relative to a forward pass of the same batch (both compiled, timed on the same batch).
   The number of ascent steps follows from it, so a search run again on a busier or another
   machine may take another number of steps; ``gradient_cost`` (``--gradient-cost``) gives it
   instead, and the search with its result's ``gradient_cost_rollouts`` repeats exactly.
   The same budget spent on plain Monte-Carlo (the sweep's first ``budget`` draws) is reported
   beside it.

Surrogates: ``final_position_error`` and ``ise`` are smooth already; ``final_window_rms`` is
``sqrt(window ISE / window)``; ``peak_tilt`` is a streaming log-sum-exp of ``beta (1 - cos tilt)``
(``SimConfig.soft_tilt``). The result always carries the *true* metric of the point found.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from qjax import rollout as rollout_mod
from qjax import xla
from qjax.controllers import family_of
from qjax.errors import ConfigError
from qjax.rollout import BAD_STATUSES, STATUS_NAMES, rollout, summarize
from qjax.study import batch as batching
from qjax.study import constraints, objectives, sampling

MAX_BUDGET = 1_000_000  # rollouts: about 3 h of 10 s rollouts on two cores; more is a typo
MC_CHUNK = 4096  # draws per Monte-Carlo call (memory bounded whatever the budget)
BAD = tuple(STATUS_NAMES.index(s) for s in BAD_STATUSES)
DEFAULT_METRIC = "final_position_error"  # what a search maximises when it is given neither a metric nor a requirement


# ----------------------------------------------------------------------------- supports


@dataclasses.dataclass
class Support:
    """Where one axis may go: ``kind`` box (``lo``..``hi`` per component), ``radial`` (the
    norm of components ``dims`` within ``r_lo``..``r_hi``, the rest at ``base``)."""

    path: str
    kind: str
    scale: np.ndarray
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None
    dims: tuple = ()
    r_lo: float = 0.0
    r_hi: float = 0.0
    base: np.ndarray | None = None

    def project(self, x: np.ndarray) -> np.ndarray:
        x = np.array(x, float)
        if self.kind == "box":
            return np.clip(x, self.lo, self.hi)
        d = list(self.dims)
        v = x[..., d]
        n = np.linalg.norm(v, axis=-1, keepdims=True)
        target = np.clip(n, self.r_lo, self.r_hi)
        safe = np.where(n > 0, n, 1.0)
        v = np.where(n > 0, v * target / safe, np.eye(len(d))[0] * target)
        out = np.broadcast_to(self.base, x.shape).copy()
        out[..., d] = v
        return out


def _interval(dist, sigmas: float):
    if isinstance(dist, sampling.Fixed):
        v = float(np.asarray(dist.value, float))
        return v, v
    if isinstance(dist, sampling.Uniform):
        return float(np.asarray(dist.low, float)), float(np.asarray(dist.high, float))
    lo, hi = float(dist.mean) - sigmas * float(dist.std), float(dist.mean) + sigmas * float(dist.std)
    return max(lo, dist.low if dist.low is not None else -math.inf), min(hi, dist.high if dist.high is not None else math.inf)


def supports(sw: sampling.Sweep, sigmas: float = 3.0) -> dict[str, Support]:
    """The search set of every continuous random axis of a sweep (held axes are left out)."""
    out = {}
    for path, (dist, shape) in sw.axes.items():
        base = np.asarray(sampling.get_path(sw.base_params, path), float)
        if path in sw.grid_axes or isinstance(dist, (sampling.Fixed, sampling.Choice)):
            continue
        if isinstance(dist, sampling.Uniform):
            lo, hi = (np.broadcast_to(np.asarray(v, float), shape).astype(float) for v in (dist.low, dist.high))
        elif isinstance(dist, sampling.Normal):
            mean, std = (np.broadcast_to(np.asarray(v, float), shape) for v in (dist.mean, dist.std))
            lo, hi = mean - sigmas * std, mean + sigmas * std
            if dist.low is not None:
                lo = np.maximum(lo, np.broadcast_to(np.asarray(dist.low, float), shape))
            if dist.high is not None:
                hi = np.minimum(hi, np.broadcast_to(np.asarray(dist.high, float), shape))
        elif isinstance(dist, sampling.Relative):
            k = dist.spread if dist.spread is not None else sigmas * dist.std
            a, b = base * (1 - k), base * (1 + k)
            lo, hi = np.minimum(a, b), np.maximum(a, b)
        elif isinstance(dist, sampling.Horizontal):
            r_lo, r_hi = _interval(dist.magnitude, sigmas)
            r_lo = max(r_lo, 0.0)
            out[path] = Support(path, "radial", np.full(shape, max(r_hi, 1e-12)), dims=(0, 1), r_lo=r_lo, r_hi=r_hi, base=base)
            continue
        elif isinstance(dist, sampling.Disk):
            dims = (0, 1) if dist.dist == "disk" else (0, 1, 2)
            out[path] = Support(path, "radial", np.full(shape, dist.radius), dims=dims, r_lo=0.0, r_hi=dist.radius,
                                base=np.where(np.isin(np.arange(base.size), dims).reshape(base.shape), 0.0, base))  # fmt: skip
            continue
        else:
            continue
        lo, hi = constraints.within_bounds(constraints.bounds_of(path), lo, hi, np.finfo(sw.run.sim.dtype).eps)
        scale = np.maximum((hi - lo) / 2, 1e-12)
        if np.all(hi - lo <= 0):
            continue
        out[path] = Support(path, "box", scale, lo=lo, hi=hi)
    return out


# ----------------------------------------------------------------------------- search


def check_budget(budget, starts, gradient_cost=None) -> None:
    if not isinstance(budget, int) or not 1 <= budget <= MAX_BUDGET:
        raise ConfigError(f"--budget: must be a whole number of rollouts in [1, {MAX_BUDGET}], got {budget}")
    if not isinstance(starts, int) or not 1 <= starts <= MC_CHUNK:  # the starts ascend as one value_and_grad batch
        raise ConfigError(f"--starts: must be in [1, {MC_CHUNK}] gradient ascents, got {starts}")
    if gradient_cost is not None and not (isinstance(gradient_cost, (int, float)) and 1.0 <= gradient_cost <= MAX_BUDGET):
        raise ConfigError(f"--gradient-cost: must be a number of rollouts per gradient in [1, {MAX_BUDGET}], got {gradient_cost}")
    cost = 1.0 if gradient_cost is None else float(gradient_cost)  # measured, a gradient costs more than one rollout
    if ascent_steps(budget, starts, cost) < 1:  # before anything is compiled: no cost could leave a step
        raise ConfigError(f"--budget: {budget} rollouts leave no gradient step for {starts} starts, even at {cost:g} rollout{'s' * (cost != 1)} per gradient"
                          f"{' (given)' if gradient_cost is not None else ' (the least; measured, it is more)'}; use at least "
                          f"{least_budget(starts, cost)}")  # fmt: skip


def monte_carlo_phase(budget: int, starts: int) -> int:
    """The draws of the Monte-Carlo phase that picks the starts: a quarter of the budget, at
    least one per start."""
    return max(min(starts, budget), budget // 4)


def ascent_steps(budget: int, starts: int, cost: float) -> int:
    """Gradient steps a budget leaves: less the Monte-Carlo phase and the end points' evaluation."""
    starts = min(starts, budget)
    return int((budget - monte_carlo_phase(budget, starts) - starts) // (starts * cost))


def least_budget(starts: int, cost: float) -> int:
    """The smallest budget that leaves one gradient step of ``starts`` starts at ``cost``."""
    return next(b for b in range(1, MAX_BUDGET + 1) if ascent_steps(b, starts, cost) >= 1)


def _chunk(n: int) -> int:
    """Rows per call for ``n`` draws: all of them, at most ``MC_CHUNK``."""
    return max(1, min(n, MC_CHUNK))


def _phase(sw, run, n: int, keep: int = 0, start: int = 0, chunk: int | None = None):
    """The sweep's draws ``start`` to ``n - 1`` in chunks of ``chunk`` rows (default: all of them,
    at most ``MC_CHUNK``; a short last chunk is padded, so ``run`` compiles one program): their
    metric (NaN where rejected), status, and the ``keep`` highest-surrogate draws ``(samples,
    values, host params)``."""
    true, status, sur = [np.zeros(0)], [np.zeros(0, int)], [np.zeros(0)]
    chunk = chunk or _chunk(n - start)
    for s in range(start, n, chunk):
        idx = np.arange(s, min(n, s + chunk))
        _, host, bad = batching.draw_batch(sw, idx, pad_to=chunk)
        out = run(jax.tree.map(jnp.asarray, host))
        v, st = np.asarray(out[-2], float)[: idx.size], np.asarray(out[-1])[: idx.size]
        v[bad] = np.nan
        st = np.where(bad, -1, st)
        true.append(v)
        status.append(st)
        if keep:
            u = np.asarray(out[0], float)[: idx.size]
            u[bad] = -np.inf
            sur.append(u)
    true, status = np.concatenate(true), np.concatenate(status)
    if not keep:
        return true, status, None
    sur = np.concatenate(sur)
    sur[np.isin(status, BAD)] = np.inf  # a diverged draw is the worst there is
    order = np.argsort(-np.nan_to_num(sur, nan=-np.inf), kind="stable")[:keep]
    order = order[status[order] != -1]  # a rejected draw (on_invalid = "reject") starts no ascent: it is outside the domain
    if order.size == 0:
        return true, status, (order, {}, None)
    values, host, _ = batching.draw_batch_at(sw, order)
    return true, status, (order, values, host)


def _problem(sw: sampling.Sweep, metric: str, controller: str | None, sigmas: float, checkpoint_every: int):
    """The one-controller sweep, its config, the supports, the results column and the forward pass."""
    sw, controller = batching.one_controller(sw, controller)
    cfg = dataclasses.replace(sw.sim_config(), controller=family_of(controller), checkpoint_every=checkpoint_every,
                              soft_tilt=objectives.SOFT_TILT_BETA if metric == "peak_tilt" else 0.0)  # fmt: skip
    if metric == "final_window_rms" and cfg.window_steps <= 0:
        raise ConfigError("--metric final_window_rms: the sweep has no final window; set final_window in the sweep file")
    sup = supports(sw, sigmas)
    if not sup:
        raise ConfigError(f"{sw.source}: no continuous axis to search (grid, choice and fixed axes are held)")
    return sw, controller, cfg, sup, objectives.column_of(metric), _forward(cfg, metric)


def _forward(cfg, metric: str):
    """The batch's ``(surrogate, true value, status)`` per row."""

    def forward(batch):
        res = jax.vmap(rollout, in_axes=(0, None))(batch, cfg)
        s = summarize(res, cfg)
        return objectives.surrogate(res, cfg, metric), objectives.true_value(metric, s), s["status"]

    return forward


def ascent_objective(cfg, metric: str, scales: dict):
    """The ascent's objective at scaled coordinates ``u``: ``(sum of the surrogates, (per start
    the surrogate, the true value, the status))``."""
    rows = _rows(cfg, metric, scales)

    def objective(u, b):
        vals, (true, status) = rows(u, b)
        return jnp.sum(vals), (vals, true, status)

    return objective


def _rows(cfg, metric: str, scales: dict):
    """Each start's ``(surrogate, (true value, status))`` at scaled coordinates ``u``."""
    forward = _forward(cfg, metric)

    def rows(u, b):
        vals, true, status = forward(batching.insert(b, {p: u[p] * scales[p] for p in u}))
        return vals, (true, status)

    return rows


def gradient_program(cfg, metric: str, u: dict, scales: dict, mode: str):
    """The ascent's gradient program in ``mode``: ``"forward"`` (one tangent per component of a
    start, :func:`qjax.study.objectives.forward_mode`) or ``"reverse"`` (``jax.value_and_grad``
    of :func:`ascent_objective`; :func:`qjax.study.objectives.cheaper_mode` chooses). Either gives the objective's
    value and its gradient."""
    if mode == "reverse":
        return xla.jit(jax.value_and_grad(ascent_objective(cfg, metric, scales), has_aux=True))
    tangents, comps = objectives.unit_tangents(u)
    fm = objectives.forward_mode(_rows(rollout_mod.for_jvp(cfg), metric, scales))  # the same values and derivative

    def vg(u, b):
        (vals, (true, status)), dy = fm(u, b, tangents)
        return (jnp.sum(vals), (vals, true, status)), objectives.gradient_of(dy, u, comps)

    return xla.jit(vg)


def _programs(cfg, metric: str, sup: dict, values: dict, host):
    """The starts' batch, scales and scaled coordinates ``u``, the ascent's gradient program, its
    objective (:func:`ascent_objective`) and the gradient's mode (:func:`qjax.study.objectives.cheaper_mode`)."""
    batch, scales = jax.tree.map(jnp.asarray, host), {p: jnp.asarray(s.scale) for p, s in sup.items()}
    u = {p: jnp.asarray(np.asarray(values[p], float) / sup[p].scale) for p in sup}
    mode = objectives.cheaper_mode(u)
    return batch, scales, u, gradient_program(cfg, metric, u, scales, mode), ascent_objective(cfg, metric, scales), mode


def flat_axes(sw: sampling.Sweep, cfg, sup: dict, log=print) -> list[str]:
    """The searched axes whose gradient is zero by construction (:func:`qjax.rollout.flat_in`):
    the ascent holds them at each start's value (said in the log), the Monte-Carlo phase
    searches them; refused where every axis is one (no ascent could move)."""
    flat = [p for p in sup if p in rollout_mod.flat_in(sw.base_params, cfg)]
    if flat and len(flat) == len(sup):
        raise ConfigError(f"{sw.source}: no axis the ascent can move: {', '.join(flat)}: {rollout_mod.FLAT_WHY}; use qjax sweep or qjax stress along it")
    if flat:
        log(f"worst: {', '.join(flat)}: {rollout_mod.FLAT_WHY}, so the ascent holds it at each start's value (the Monte-Carlo phase searches it)")
    return flat


def _gradient_cost(vg, objective, u, batch) -> float:
    """A gradient's time over the objective's forward pass at the same point, both compiled
    first (>= 1); ``objective`` is compiled, so the ascent's end points reuse its program."""
    return max(1.0, xla.cost_ratio(lambda: vg(u, batch), lambda: objective(u, batch)))


def _ascend(vg, objective, u, batch, sup, scales, iterations: int, learning_rate: float, on_step, inside=None):
    """Adam ascent projected onto the supports, each step then kept inside the domain by
    ``inside(u, prev)`` (see :func:`_back_inside`). ``on_step(it, true, status, u)`` sees every
    point evaluated and may stop the ascent by returning a value; returns (u, that value)."""
    import optax

    opt = optax.adam(learning_rate)
    state = opt.init(u)
    for it in range(iterations):
        (_, (_, true, status)), g = vg(u, batch)
        stop = on_step(it, np.asarray(true, float), status, u)
        if stop is not None:
            return u, stop
        g = jax.tree.map(lambda a: -jnp.nan_to_num(a), g)  # ascent
        upd, state = opt.update(g, state, u)
        prev, u = u, optax.apply_updates(u, upd)
        u = {p: jnp.asarray(sup[p].project(np.asarray(u[p]) * sup[p].scale) / sup[p].scale) for p in u}
        u = u if inside is None else inside(u, prev)
    _, (_, true, status) = objective(u, batch)  # the end points
    return u, on_step(iterations, np.asarray(true, float), status, u)


def search(sw: sampling.Sweep, metric: str = DEFAULT_METRIC, budget: int = 1024, controller: str | None = None,
           starts: int = 4, sigmas: float = 3.0, learning_rate: float = 0.25, checkpoint_every: int = 25, log=print,
           gradient_cost: float | None = None) -> dict:  # fmt: skip
    """Projected gradient ascent of ``metric`` over the supports of ``sw`` (see the module doc);
    ``gradient_cost``: rollouts per gradient row, given instead of measured (a search repeats
    exactly with its result's ``gradient_cost_rollouts``)."""
    metric = objectives.check_metric(metric, [r.name for r in sw.run.requirement])
    check_budget(budget, starts, gradient_cost)
    sw, controller, cfg, sup, column, forward = _problem(sw, metric, controller, sigmas, checkpoint_every)
    flat = flat_axes(sw, cfg, sup, log)
    # 1. Monte-Carlo phase: the sweep's first draws, the worst become the starts
    starts, n_mc = min(starts, budget), monte_carlo_phase(budget, starts)
    log(f"worst: Monte-Carlo phase, {n_mc} draws (compiling the forward rollout first)")
    fwd = xla.jit(forward)
    true_mc, status_mc, (sel, values, host) = _phase(sw, fwd, n_mc, keep=starts)
    if sel.size == 0:  # they started ascents outside the domain, and one was reported as the worst case
        raise ConfigError(f"{sw.source}: all {n_mc} draws of the Monte-Carlo phase were rejected (on_invalid = \"reject\"): "
                          "no valid point to start an ascent from; widen the supports or fix the constraint")
    starts = int(sel.size)
    same_budget = lambda: monte_carlo(sw, cfg, metric, budget, seen=(fwd, true_mc, status_mc))  # noqa: E731  (its first n_mc draws are the phase's)
    base = {"metric": metric, "column": column, "controller": controller, "budget": budget, "monte_carlo_phase": n_mc, "starts": starts,
            "sigmas": sigmas, "gradient_cost_from": "measured" if gradient_cost is None else "given", "steps_shortened": 0, "flat": flat}  # fmt: skip
    diverged = divergence(sw, controller, sel, values, status_mc, "monte-carlo phase")
    if diverged is not None:  # the worst case there is: report it, no ascent needed
        log(f"worst: {diverged['count']} of {n_mc} Monte-Carlo draws diverged inside the supports (first: sample {diverged['sample']})")
        return {**base, **_diverged_result(diverged, n_mc, 0, None, [{"used": n_mc, "best": math.inf}], same_budget()),
                "gradient_cost_from": None}  # no gradient was timed or used
    # 2. the gradient's cost relative to a forward pass, measured on the starts' batch
    batch, scales, u, vg, objective, base["gradient_mode"] = _programs(cfg, metric, sup, values, host)
    objective, mode = xla.jit(objective), base["gradient_mode"]
    if gradient_cost is None:
        log(f"worst: compiling the gradient through the rollout ({mode} mode, {starts} starts) and timing it against a forward pass")
    ratio = float(gradient_cost) if gradient_cost is not None else _gradient_cost(vg, objective, u, batch)
    step_cost = starts * ratio
    iterations = int((budget - n_mc - starts) // step_cost)  # the last `starts`: evaluating the end points
    if iterations < 1:
        raise ConfigError(f"--budget: {budget} rollouts leave no gradient step ({n_mc} Monte-Carlo, {step_cost:.1f} per step of "
                          f"{starts} starts); use at least {least_budget(starts, ratio)}")  # fmt: skip
    log(f"worst: {metric} of {controller}, budget {budget} rollouts: {n_mc} Monte-Carlo, then {iterations} steps of {starts} starts "
        f"(a gradient costs {ratio:.4g} rollouts, {'given' if gradient_cost is not None else 'measured'})")  # fmt: skip
    # 3. ascent, every point evaluated checked for divergence
    history = [{"used": n_mc, "best": float(np.nanmax(true_mc)) if np.isfinite(true_mc).any() else math.nan}]
    best = {"true": -math.inf, "x": None}

    def on_step(it, true, status, u):
        hit = _ascent_divergence(sw, controller, sel, values, u, scales, status, sup)
        if hit is not None:
            log(f"worst: gradient ascent step {it + 1} reached a diverged rollout (start sample {hit['sample']})")
            return hit
        if np.isfinite(true).any() and np.nanmax(true) > best["true"]:
            j = int(np.nanargmax(true))
            best.update(true=float(true[j]), x=({p: np.asarray(u[p][j] * scales[p]) for p in u}, j))
        if it < iterations:
            history.append({"used": n_mc + (it + 1) * step_cost, "best": max(best["true"], history[0]["best"])})
        return None

    shortened = []  # per step: the starts whose step would have left the domain (a joint rule the projection does not hold), why
    u, hit = _ascend(vg, objective, u, batch, sup, scales, iterations, learning_rate, on_step,
                     lambda u, prev: _back_inside(u, prev, lambda x: _outside(sw, values, x, scales), shortened))  # fmt: skip
    base["steps_shortened"] = sum(k for k, _ in shortened)
    if base["steps_shortened"]:
        why = next(r for k, r in shortened if k)
        log(f"worst: {base['steps_shortened']} ascent steps were shortened to stay inside the sweep's domain (first: {why})")
    log(f"worst: plain Monte-Carlo with the same budget, {budget} draws (the first {n_mc} are the Monte-Carlo phase's)")
    mc = same_budget()
    if hit is not None:
        steps = min(len(history), iterations)
        used = n_mc + steps * step_cost + (starts if steps == iterations else 0)
        return {**base, **_diverged_result(hit, used, steps, ratio, history + [{"used": used, "best": math.inf}], mc)}
    point, held, sample, value, source = _pick(sw, sup, sel, values, true_mc, best)
    return {**base, "value": value, "found_by": source, "params": {p: np.asarray(v, float).tolist() for p, v in point.items()}, "held": held,
            "start_sample": sample, "used": n_mc + iterations * step_cost + starts, "iterations": iterations, "gradient_cost_rollouts": ratio,
            "history": history, "monte_carlo_same_budget": mc, "diverged": None,
            "replay": replay_command(sw, controller, {**held, **{p: np.asarray(v).tolist() for p, v in point.items()}}, sample)}  # fmt: skip


def _back_inside(u, prev, outside, shortened: list, halvings: int = 20):
    """The rows of ``u`` that left the domain (``outside(u)``: a mask) moved back towards
    ``prev`` (inside: the starts are valid draws), halving their step until they are inside, or
    back at ``prev``; ``shortened`` gets the number of rows moved and the first one's reason. The
    projection onto the supports holds each value in its own; a joint rule (the inertia about
    the CoM) it cannot, and an ascent that crossed one reported an impossible vehicle, whose
    replay command no config accepts, as the worst case."""
    rows = lambda mask, a: mask.reshape((-1,) + (1,) * (a.ndim - 1))  # noqa: E731
    out, why = outside(u)
    shortened.append((int(out.sum()), why[int(np.argmax(out))] if out.any() else ""))
    for _ in range(halvings):
        if not out.any():
            return u
        u = {p: jnp.where(rows(out, u[p]), (u[p] + prev[p]) / 2, u[p]) for p in u}
        out = outside(u)[0]
    return {p: jnp.where(rows(out, u[p]), prev[p], u[p]) for p in u}


def _outside(sw, values, u, scales) -> tuple[np.ndarray, list[str]]:
    """Which of the ascent's current points (one per start) break a rule of the sweep's domain
    that the projection onto the supports does not hold, and why: a joint one, such as a
    positive definite inertia about the CoM (:func:`constraints.invalid`, as for the draws)."""
    point = {p: np.asarray(v) for p, v in values.items() if p in sw.axes}
    point.update({p: np.asarray(u[p] * scales[p], float) for p in u})
    return constraints.invalid(sw, point, int(np.asarray(next(iter(u.values()))).shape[0]))


def _pick(sw, sup, sel, values, true_mc, best):
    """The worse of the Monte-Carlo phase's best draw and the ascent's best point."""
    mc_best = int(np.nanargmax(true_mc)) if np.isfinite(true_mc).any() else 0
    if best["x"] is None or (np.isfinite(true_mc).any() and true_mc[mc_best] > best["true"]):
        j = int(np.flatnonzero(sel == mc_best)[0]) if mc_best in sel else None
        mc_values = values if j is not None else batching.draw_batch(sw, np.array([mc_best]))[0]
        j = 0 if j is None else j
        point = {p: np.asarray(mc_values[p][j], float) for p in sup}
        held = {p: np.asarray(mc_values[p][j], float).tolist() for p in sw.axes if p not in sup}
        return point, held, mc_best, float(true_mc[mc_best]), "monte-carlo phase"
    point, j = best["x"]
    held = {p: np.asarray(values[p][j], float).tolist() for p in sw.axes if p not in sup}
    return point, held, int(sel[j]), best["true"], "gradient ascent"


def _hit(sw, controller, status, j: int, sample: int, point: dict, found_by: str) -> dict:
    """The record of a diverged rollout: how many of ``status`` diverged, row ``j``'s draw and a replay command."""
    bad = np.isin(status, BAD)
    return {"count": int(bad.sum()), "of": int(status.size), "sample": sample, "status": STATUS_NAMES[int(status[j])],
            "found_by": found_by, "params": point, "held": {}, "replay": replay_command(sw, controller, point, sample)}  # fmt: skip


def divergence(sw, controller, sel, values, status, found_by: str) -> dict | None:
    """The first diverged (or non-finite) draw among the kept ``sel`` ones (they are ranked with
    diverged draws first), with its point and a replay command; None when no draw diverged."""
    status = np.asarray(status)
    if not np.isin(status, BAD).any():
        return None
    j = int(np.flatnonzero(np.isin(status[sel], BAD))[0])
    sample = int(sel[j])
    return _hit(sw, controller, status, sample, sample, {p: np.asarray(values[p][j], float).tolist() for p in sw.axes}, found_by)


def _ascent_divergence(sw, controller, sel, values, u, scales, status, sup) -> dict | None:
    """The first start of the ascent whose rollout diverged at the current point (None if none)."""
    status = np.asarray(status)
    if not np.isin(status, BAD).any():
        return None
    j = int(np.flatnonzero(np.isin(status, BAD))[0])
    point = {p: np.asarray(values[p][j], float).tolist() for p in sw.axes if p not in sup}
    point.update({p: np.asarray(u[p][j] * scales[p], float).tolist() for p in sup})
    return _hit(sw, controller, status, j, int(sel[j]), point, "gradient ascent")


def _diverged_result(hit: dict, used: float, iterations: int, ratio, history: list, mc: dict) -> dict:
    return {"value": math.inf, "found_by": hit["found_by"], "status": hit["status"], "diverged": hit, "params": hit["params"], "held": {},
            "start_sample": hit["sample"], "used": used, "iterations": iterations, "gradient_cost_rollouts": ratio, "history": history,
            "monte_carlo_same_budget": mc, "replay": hit["replay"]}  # fmt: skip


def monte_carlo(sw: sampling.Sweep, cfg, metric: str, n: int, seen: tuple | None = None) -> dict:
    """The largest true ``metric`` over the sweep's first ``n`` draws, the running maximum, and
    how many diverged (a diverged draw counts as +inf: it is worse than any finite value).
    ``seen = (run, true, status)``: the first draws were run already by ``run`` (the search's
    forward pass, in :func:`_phase`'s chunks); the rest run by that same program, in chunks of
    the same size."""
    if seen is None:
        run = xla.jit(lambda b: (lambda s: (objectives.true_value(metric, s), s["status"]))(summarize(jax.vmap(rollout, in_axes=(0, None))(b, cfg), cfg)))
        v, status, _ = _phase(sw, run, n)
    else:
        run, v0, st0 = seen
        v, status, _ = _phase(sw, run, n, start=len(v0), chunk=_chunk(len(v0)))
        v, status = np.concatenate([v0, v])[:n], np.concatenate([st0, status])[:n]
    bad = np.isin(status, BAD)
    v = np.where(bad, np.inf, v)
    running = np.fmax.accumulate(np.nan_to_num(v, nan=-np.inf, posinf=np.inf))
    j = int(np.nanargmax(v)) if (np.isfinite(v) | bad).any() else 0
    return {"n": n, "max": float(v[j]), "sample": j, "diverged": int(bad.sum()), "running_max": running.tolist()}


def _toml(v) -> str:
    if isinstance(v, list):
        return "[" + ",".join(_toml(x) for x in v) + "]"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(float(v)) if math.isfinite(float(v)) else ("inf" if v > 0 else "-inf")


def replay_command(sw: sampling.Sweep, controller: str, point: dict, sample: int) -> str:
    """``qjax run`` of the point found: the sweep's base config, its ``set`` and sim overrides,
    the point's values, and the noise key of its start (seed, sample)."""
    import shlex

    base = sampling.resolve(sw.spec.base, sw.source)
    sets = [f"{k}={_toml(v)}" for k, v in sw.spec.set.items()]
    sets += [f"sim.horizon={sw.run.sim.horizon!r}", f"sim.settle_tol={sw.run.sim.settle_tol!r}", f"sim.final_window={sw.run.sim.final_window!r}",
             f"sim.controllers={_toml([controller])}", f"sim.seed={sw.spec.seed}", f"sim.noise_sample={sample}"]  # fmt: skip
    for p, v in point.items():
        key = p.replace("controller.gains.", "gains.", 1)
        sets.append(f"{key}={_toml(np.asarray(v, float).tolist())}")
    return "qjax run " + shlex.quote(str(base)) + "".join(f" --set {shlex.quote(s)}" for s in sets)


def figure(result: dict, path: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qjax.study.figures import save

    fig, ax = plt.subplots(figsize=(7, 4))
    mc = np.asarray(result["monte_carlo_same_budget"]["running_max"], float)
    h = result["history"]
    used, best = np.asarray([e["used"] for e in h], float), np.asarray([e["best"] for e in h], float)
    # a diverged rollout counts as +inf: only the finite values are drawn (every rollout diverged: none)
    k, f = np.arange(1, mc.size + 1), np.isfinite(mc)
    ax.plot(k[f], mc[f], color="#D55E00", ls="--", label="plain Monte-Carlo: running maximum")
    ax.plot(used[np.isfinite(best)], best[np.isfinite(best)], color="#0072B2", marker="o", ms=3,
            label=f"Monte-Carlo phase, then projected gradient ascent ({result['starts']} starts)")  # fmt: skip
    if math.isfinite(result["value"]):
        ax.axhline(result["value"], color="gray", lw=1, ls=":", label=f"found: {result['value']:.4g}")
    if not (f.any() or np.isfinite(best).any()):
        ax.text(0.5, 0.5, "every rollout drawn diverged: no finite value to draw", transform=ax.transAxes, ha="center")
    req = result["metric"].removeprefix("requirement:")
    ylabel = f"minus the robustness of {req} (> 0: violated)" if req != result["metric"] else f"worst {result['column']}"
    ax.set(xlabel="budget used [rollouts; a gradient counted at its measured cost]", ylabel=ylabel,
           title=f"Worst case of {result['controller']}: gradient search vs Monte-Carlo")  # fmt: skip
    ax.set_xscale("log")
    ax.set_xlim(0.8, max(mc.size, float(used.max(initial=1.0))) * 1.25)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save(fig, path).name


def run(sweep_path: str, out_dir: str, metric: str = DEFAULT_METRIC, budget: int = 1024, controller: str | None = None,
        starts: int = 4, log=print, gradient_cost: float | None = None) -> dict:  # fmt: skip
    from qjax.study import storage

    check_budget(budget, starts, gradient_cost)
    sw = sampling.load(sweep_path)
    objectives.check_metric(metric, [r.name for r in sw.run.requirement])
    with storage.nothing_left_on_refusal(out_dir):
        out = storage.check_writable(out_dir)
        result = search(sw, metric, budget, controller, starts=starts, log=log, gradient_cost=gradient_cost)
    result["figure"] = figure(result, out / "worst.png")
    storage.write_json(result, out / "worst.json")
    return result
