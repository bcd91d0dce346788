"""Constraints on swept parameters: the rules a config obeys, applied to drawn values.

A config is refused when its mass, a gain or a coefficient is not positive, or when the inertia
about the centre of mass, ``I_C = I_O - m (|r|^2 1 - r r^T)``, is not symmetric positive
definite. Drawn values obey the same rules, twice:

* when a sweep is loaded, :func:`check_supports` bounds every distribution's support and refuses
  one that can cross a constraint (unless the sweep names an ``on_invalid`` policy). The body
  check is sufficient, not necessary: ``lambda_min(I_C) >= lambda_min(I_O) - m |r|^2`` (the
  matrix ``|r|^2 1 - r r^T`` has eigenvalues ``|r|^2, |r|^2, 0``), with a Gershgorin lower bound
  on ``lambda_min(I_O)`` over the inertia's box;
* before a chunk runs, :func:`invalid` checks every drawn row exactly.
"""

from __future__ import annotations

import math

import numpy as np

from qjax import config
from qjax.errors import ConfigError
from qjax.study import distributions as s
from qjax.study.distributions import get_path, redraw_value

# the bounds of a drawn value come from its spec field's annotation (config.swept_bounds: stated
# once, in the spec); these leaves are derived from other fields, so their bounds are stated here
DERIVED = {
    "controller.gamma_z0": {"gt": 0},  # mass_estimate * g
    "controller.thrust_coeff": {"gt": 0}, "controller.drag_coeff": {"gt": 0}, "controller.arm_length": {"gt": 0},  # assumed_* or the vehicle's
    "controller.inertia": {"gt": 0},  # inertia_estimate or the vehicle's diagonal
    "controller.max_tilt": {"gt": 0.0, "lt": math.pi / 2},  # rad, from max_tilt_deg
}  # fmt: skip
BODY = ("vehicle.mass", "vehicle.inertia", "vehicle.com")
MAX_ATTEMPTS = 100


def bounds_of(path: str) -> dict:
    """``{"gt"|"ge"|"lt"|"le": value}`` a drawn value of ``path`` must meet."""
    return DERIVED.get(path) or config.swept_bounds(path)


def _rule(b: dict) -> str:
    lo = f"> {b['gt']:g}" if "gt" in b else f">= {b['ge']:g}" if "ge" in b else None
    hi = f"< {b['lt']:.4g}" if "lt" in b else f"<= {b['le']:g}" if "le" in b else None
    if lo and hi:
        return f"lie in {'(' if 'gt' in b else '['}{b.get('gt', b.get('ge')):g}, {b.get('lt', b.get('le')):.4g}{')' if 'lt' in b else ']'}"
    return f"be {lo or hi}"


def _violates(b: dict, lo, hi) -> bool:
    """Can values in [lo, hi] break bounds ``b``?"""
    return bool(("gt" in b and np.min(lo) <= b["gt"]) or ("ge" in b and np.min(lo) < b["ge"])
                or ("lt" in b and np.max(hi) >= b["lt"]) or ("le" in b and np.max(hi) > b["le"]))  # fmt: skip


def range_breaks(path: str, lo: float, hi: float) -> str | None:
    """Why levels ``lo`` to ``hi`` of ``path`` break its bounds (None if they keep to them)."""
    b = bounds_of(path)
    return f"{path} must {_rule(b)}" if b and _violates(b, lo, hi) else None


def within_bounds(b: dict, lo, hi, eps: float):
    """The box ``[lo, hi]`` clipped to bounds ``b`` (:func:`bounds_of`): with on_invalid =
    "resample" or "reject" a distribution may reach past them (a normal mass 3 sigma below 0),
    and worst's ascent, projected on its box, stepped there. A strict
    bound keeps a margin of the run dtype's ``eps`` (relative, at least absolute), so the value
    stays inside it once rounded to that dtype."""
    margin = lambda x: max(abs(x), 1.0) * eps  # noqa: E731
    if "ge" in b or "gt" in b:
        lo = np.maximum(lo, b["ge"] if "ge" in b else b["gt"] + margin(b["gt"]))
    if "le" in b or "lt" in b:
        hi = np.minimum(hi, b["le"] if "le" in b else b["lt"] - margin(b["lt"]))
    return lo, np.maximum(hi, lo)


def _meets(b: dict, flat: np.ndarray) -> np.ndarray:
    ok = np.ones(flat.shape[0], bool)
    for k, op in (("gt", np.greater), ("ge", np.greater_equal), ("lt", np.less), ("le", np.less_equal)):
        if k in b:
            ok &= np.all(op(flat, b[k]), axis=1)
    return ok


# ----------------------------------------------------------------------------- supports


def support(dist, shape: tuple[int, ...], base) -> tuple[np.ndarray, np.ndarray]:
    """Per-component lower and upper bounds of a distribution's support (may be infinite)."""
    base = np.broadcast_to(np.asarray(base, float), shape)
    b = lambda v: np.broadcast_to(np.asarray(v, float), shape)  # noqa: E731
    if isinstance(dist, s.Fixed):
        return b(dist.value), b(dist.value)
    if isinstance(dist, s.Uniform):
        return b(dist.low), b(dist.high)
    if isinstance(dist, s.Normal):
        sure = b(dist.std) == 0
        lo = b(-np.inf if dist.low is None else dist.low)
        hi = b(np.inf if dist.high is None else dist.high)
        return np.where(sure, b(dist.mean), lo), np.where(sure, b(dist.mean), hi)
    if isinstance(dist, s.Relative):
        if dist.spread is not None:
            a, c = base * (1 - dist.spread), base * (1 + dist.spread)
            return np.minimum(a, c), np.maximum(a, c)
        unbounded = (base != 0) & (dist.std > 0)
        return np.where(unbounded, -np.inf, base), np.where(unbounded, np.inf, base)
    if isinstance(dist, (s.Grid, s.Choice)):
        vals = np.stack([b(v) for v in (dist.points() if isinstance(dist, s.Grid) else dist.values)])
        return vals.min(0), vals.max(0)
    lo, hi = base.copy(), base.copy()
    if isinstance(dist, s.Horizontal):
        mlo, mhi = support(dist.magnitude, (), 0.0)
        r = max(abs(float(mlo)), abs(float(mhi)))
        lo[:2], hi[:2] = -r, r
    elif isinstance(dist, s.Disk):
        k = 3 if dist.dist == "ball" else 2
        lo[:k], hi[:k] = -dist.radius, dist.radius
    return lo, hi


def _latest(lo, hi, never: bool) -> float:
    """The latest time a distribution of an event time can draw (its support's top, inf where
    unbounded); 0 where every draw is inf and ``never`` allows that (no event)."""
    return 0.0 if never and np.all(np.isinf(lo) & np.isinf(hi) & (lo > 0)) else float(np.max(hi))


def _ramp(sweep):
    """The wind step's ramp of every draw, as one number: the base config's, or (drawn) its
    support's top, so that a drawn ramp counts as one (rows are checked with their own)."""
    if "wind.step_ramp" in sweep.axes:
        dist, shape = sweep.axes["wind.step_ramp"]
        return float(np.max(support(dist, shape, get_path(sweep.base_params, "wind.step_ramp"))[1]))
    return float(get_path(sweep.base_params, "wind.step_ramp"))


def timing_rule(sweep, path: str, ramp=None) -> str | None:
    """What a time of ``path`` must be, in words: an event time inside the horizon, a duration
    at least its control periods (None: ``path`` is neither). ``ramp``: the wind step's ramp
    (:func:`_ramp` where None; any > 0 gives the rule of an event that starts from zero)."""
    if path in config.RunSpec.EVENT_TIMES:
        zero = bool(np.any(config.starts_from_zero(path, _ramp(sweep) if ramp is None else ramp)))
        return f"{path} {config.event_rule(path, sweep.run.sim.horizon, sweep.run.sim.dt, sweep.run.sim.dtype, zero)}"
    if path in config.RunSpec.DURATIONS:
        return f"{path} {config.duration_rule(path, sweep.run.sim.dt)}"
    return None


def breaks_timing(sweep, path: str, values, ramp=None) -> np.ndarray:
    """Where drawn times of ``path`` break its :func:`timing_rule`: an event time after the last
    control period's start, or at it for an event that starts from zero (``ramp``: the wind
    step's, one per row or one, :func:`_ramp` where None), or inf where the event must happen;
    a duration too short."""
    v = np.asarray(values, float)
    if path in config.RunSpec.DURATIONS:
        return v < config.shortest(path, sweep.run.sim.dt)
    zero = config.starts_from_zero(path, _ramp(sweep) if ramp is None else ramp)
    return config.too_late(path, v, sweep.run.sim.horizon, sweep.run.sim.dt, sweep.run.sim.dtype, zero)


def check_supports(sweep) -> None:
    """Refuse a sweep whose distributions can draw a value that a config would refuse."""
    hint = 'narrow it, or set on_invalid = "resample" or "reject"'
    bounds = {}
    for path, (dist, shape) in sweep.axes.items():
        lo, hi = support(dist, shape, get_path(sweep.base_params, path))
        bounds[path] = (lo, hi)
        where = f"{sweep.source}: axes.{path}"
        b = bounds_of(path)
        if b and _violates(b, lo, hi):
            reach = f"{np.min(lo):.3g}" if not ({"lt", "le"} & set(b)) else f"[{np.min(lo):.3g}, {np.max(hi):.3g}]"
            raise ConfigError(f"{where}: the distribution reaches {reach}, but {path} must {_rule(b)}; {hint}")
        if path in config.RunSpec.EVENT_TIMES:
            latest = _latest(lo, hi, config.RunSpec.EVENT_TIMES[path])
            if not math.isfinite(latest) or breaks_timing(sweep, path, latest):  # inf: an unbounded support, not "never"
                raise ConfigError(f"{where}: the distribution reaches {latest:.3g} s, but {timing_rule(sweep, path)}; {hint}")
        if path in config.RunSpec.DURATIONS and breaks_timing(sweep, path, lo).any():
            raise ConfigError(f"{where}: the distribution reaches {np.min(lo):.3g} s, but {timing_rule(sweep, path)}; {hint}")
    if not any(p in bounds for p in BODY):
        return
    base = {p: np.asarray(get_path(sweep.base_params, p), float) for p in BODY}
    m_hi = float(np.max(bounds["vehicle.mass"][1])) if "vehicle.mass" in bounds else float(base["vehicle.mass"])
    c_lo, c_hi = bounds.get("vehicle.com", (base["vehicle.com"], base["vehicle.com"]))
    r_hi = float(np.sqrt(np.sum(np.maximum(np.abs(c_lo), np.abs(c_hi)) ** 2)))
    i_lo, i_hi = bounds.get("vehicle.inertia", (base["vehicle.inertia"], base["vehicle.inertia"]))
    off = np.maximum(np.abs(i_lo), np.abs(i_hi))
    np.fill_diagonal(off, 0.0)
    lam_lo = float(np.min(np.diag(i_lo) - off.sum(1)))  # Gershgorin over the box
    if not lam_lo - m_hi * r_hi**2 > 0:
        swept = ", ".join(f"axes.{p}" for p in BODY if p in bounds)
        raise ConfigError(
            f"{sweep.source}: {swept}: the inertia about the centre of mass may not be positive definite "
            f"(needs lambda_min(inertia) > mass |com|^2: {lam_lo:.3g} vs {m_hi:.3g} x {r_hi:.3g}^2 = {m_hi * r_hi**2:.3g} kg m^2 "
            f"at the supports' extremes); {hint}"
        )


# ----------------------------------------------------------------------------- draws


def invalid(sweep, values: dict[str, np.ndarray], n: int) -> tuple[np.ndarray, list[str]]:
    """Exact check of ``n`` drawn rows: a mask of the invalid ones and a reason for each row."""
    bad = np.zeros(n, bool)
    why = [""] * n

    def flag(mask, reason):
        for i in np.flatnonzero(mask & ~bad):
            why[i] = reason
        bad[:] |= mask

    dtype = np.dtype(sweep.run.sim.dtype)
    for path, arr in values.items():
        if path.startswith("__"):
            continue
        flat = arr.reshape(n, -1)
        with np.errstate(over="ignore"):
            flag(~np.all(np.isfinite(flat.astype(dtype)), axis=1), f"{path} must be finite in {dtype} (|value| <= {np.finfo(dtype).max:.3g})")
        tiny = np.finfo(dtype).tiny  # below it, float32 rounds 1e-300 to 0 (a positive gain simulated as 0)
        flag(np.any((flat != 0) & (np.abs(flat) < tiny), axis=1), f"{path} must be 0 or at least {tiny:.3g} in magnitude in {dtype}")
        b = bounds_of(path)
        if b:
            flag(~_meets(b, flat), f"{path} must {_rule(b)}")
        ramp = values["wind.step_ramp"].reshape(n, 1) if "wind.step_ramp" in values else None  # each row's own
        if (rule := timing_rule(sweep, path, None if ramp is None else ramp.ravel())) is not None:
            flag(np.any(breaks_timing(sweep, path, flat, ramp), axis=1), rule)
    if any(p in values for p in BODY):
        get = lambda p: values[p] if p in values else np.broadcast_to(np.asarray(get_path(sweep.base_params, p), float), (n,) + np.shape(get_path(sweep.base_params, p)))  # noqa: E731
        m, i_o, r = get("vehicle.mass"), get("vehicle.inertia"), get("vehicle.com")
        sym = np.all(np.abs(i_o - np.swapaxes(i_o, 1, 2)) <= 1e-12 * np.abs(i_o).max(axis=(1, 2), keepdims=True), axis=(1, 2))
        flag(~sym, "vehicle.inertia must be symmetric")
        rr = np.einsum("ni,ni->n", r, r)
        i_c = i_o - m[:, None, None] * (rr[:, None, None] * np.eye(3) - np.einsum("ni,nj->nij", r, r))
        lam = np.linalg.eigvalsh(0.5 * (i_c + np.swapaxes(i_c, 1, 2)))[:, 0]
        flag(~(lam > 0), "the inertia about the centre of mass must be positive definite")
    return bad, why


def resample(sweep, values: dict[str, np.ndarray], idx: np.ndarray) -> dict[str, np.ndarray]:
    """Redraw the random axes of invalid samples until they are valid (``on_invalid =
    "resample"``); ``values["__redraws__"]`` counts the redraws of each sample."""
    n = idx.size
    redraws = np.zeros(n, np.int64)
    random_axes = [p for p in sweep.axes if p not in sweep.grid_axes]
    bad, _ = invalid(sweep, values, n)
    for attempt in range(1, MAX_ATTEMPTS + 1):
        if not bad.any():
            break
        for j in np.flatnonzero(bad):
            for path in random_axes:
                dist, shape = sweep.axes[path]
                values[path][j] = redraw_value(sweep.spec.seed, path, dist, shape, get_path(sweep.base_params, path), int(idx[j]), attempt)
            redraws[j] += 1
        bad, why = invalid(sweep, values, n)
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise ConfigError(f"{sweep.source}: on_invalid = \"resample\": sample {int(idx[j])} is still invalid after {MAX_ATTEMPTS} redraws ({why[j]}); narrow the distributions")
    values["__redraws__"] = redraws
    return values
