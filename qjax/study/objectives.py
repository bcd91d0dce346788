"""The differentiable metrics that ``worst``, the gradient sensitivity and the reliability
work ascend or descend: each a smooth surrogate of a results column (``METRICS``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from qjax.errors import ConfigError
from qjax.rollout import soft_peak_tilt_deg

# metric -> (column of the results table, what it needs)
METRICS = {
    "final_position_error": "final_position_error_m",
    "ise": "ise_position",
    "final_window_rms": "final_window_rms_m",
    "peak_tilt": "peak_tilt_deg",
}


NOT_DIFFERENTIABLE = {
    "settling_time": "a last-exit time (piecewise constant in the parameters)",
    "converged": "a pass/fail outcome", "status": "a pass/fail outcome",
    "recovery_time": "a last-exit time", "final_window_max": "a maximum (use final_window_rms)",
    "final_window_p95": "a sampled quantile (use final_window_rms)", "clipped_fraction": "a count of steps",
}  # fmt: skip


SOFT_TILT_BETA = 200.0


REQUIREMENT = "requirement:"  # metric "requirement:NAME": minus the requirement's robustness (> 0: violated)


def column_of(metric: str) -> str:
    """The results column a metric is read from (a requirement's: its robustness, negated by :func:`true_value`)."""
    return "req." + metric.removeprefix(REQUIREMENT) if metric.startswith(REQUIREMENT) else METRICS[metric]


def true_value(metric: str, summary: dict):
    """The metric's value from a :func:`qjax.rollout.summarize` dict (higher is worse)."""
    value = summary[column_of(metric)]
    return -value if metric.startswith(REQUIREMENT) else value


def check_metric(metric: str, requirements=()) -> str:
    if metric in METRICS:
        return metric
    if metric.startswith(REQUIREMENT):
        name = metric.removeprefix(REQUIREMENT)
        if name not in requirements:
            raise ConfigError(f"--requirement: {name!r} is not a [[requirement]] of the sweep; its requirements: {', '.join(requirements) or '(none)'}")
        return metric
    why = NOT_DIFFERENTIABLE.get(metric.removesuffix("_s").removesuffix("_m"))
    head = f"--metric: {metric!r} is not differentiable ({why})" if why else f"--metric: unknown {metric!r}"
    raise ConfigError(f"{head}; allowed: {', '.join(METRICS)}")


def surrogate(res, cfg, metric: str):
    if metric.startswith(REQUIREMENT):  # minus the smooth robustness: its ascent is a falsifier
        names = [name for name, _, _ in cfg.requirements]
        return -res.requirements[names.index(metric.removeprefix(REQUIREMENT))][1]
    m = res.metrics
    if metric == "final_position_error":
        return res.final_position_error
    if metric == "ise":
        return m.ise_position
    if metric == "final_window_rms":
        return jnp.sqrt(m.window_sq / (cfg.window_steps * cfg.dt))
    return soft_peak_tilt_deg(m, cfg)


FORWARD_WIDTH = 256  # rows x tangents up to which forward mode is the cheaper derivative (see forward_cheaper)


def forward_cheaper(rows: int, tangents: int) -> bool:
    """Is forward mode (:func:`forward_mode`) the cheaper derivative of ``rows`` per-row values
    along ``tangents`` each, than reverse mode (checkpointed)? In a wide batch forward mode costs
    about one forward pass per tangent on top of the value; in a narrow one another tangent is
    almost free, and reverse mode costs more. ``python3 examples/gradient_modes.py --loss worst
    --horizon 2`` (the 2-core AVX2 machine, 2026-12-24, over the forward pass): seven tangents at
    4, 16, 64, 128 and 512 starts, forward mode 2.66, 3.55, 4.78, 6.27 and 6.12x against reverse
    mode's 4.55, 5.54, 5.52, 5.75 and 4.53x; one tangent at 1024 starts (``--axes
    vehicle.mass``), 2.24x against 3.89x. The crossover lies between 448 and 896 tangent rows;
    the bound keeps a margin (a 30 s ``qjax worst`` search measured 64 starts the other way)."""
    return tangents == 1 or rows * tangents <= FORWARD_WIDTH


def cheaper_mode(x: dict) -> str:
    """The cheaper derivative of per-row values at ``x`` (path -> ``(rows, *shape)``), one
    tangent per component of a row: ``"forward"`` where :func:`forward_cheaper` takes it, else
    ``"reverse"``."""
    comps = sum(int(np.prod(np.shape(v)[1:])) for v in x.values())
    return "forward" if forward_cheaper(len(next(iter(x.values()))), comps) else "reverse"


def forward_mode(f):
    """Derivatives of per-row values by forward mode: ``g(x, b, t) -> ((y, aux), dy)`` for
    ``f(x, b) -> (y, aux)``, ``y`` one value per row (each row reads only its own rows of
    ``x``), ``t`` a pytree like ``x`` with a leading axis of tangents, one per row each, and
    ``dy`` of shape ``(tangents, rows)``: each row's derivative along its own tangents. One
    ``jax.jvp`` per tangent, vmapped, so the value is computed once, and nothing is stored for
    a reverse pass (a forward pass's memory). ``f`` must run its rollouts with the rules
    ``jax.jvp`` passes (:func:`qjax.rollout.for_jvp`)."""

    def g(x, b, t):
        y, dy, aux = jax.vmap(lambda ti: jax.jvp(lambda xx: f(xx, b), (x,), (ti,), has_aux=True), out_axes=(None, 0, None))(t)
        return (y, aux), dy

    return g


def unit_tangents(x: dict) -> tuple[dict, list[tuple[str, int]]]:
    """The tangents of every component of a row, each the same for every row: ``x`` (path ->
    ``(rows, *shape)``) with a leading axis of components, and the ``(path, index)`` of each."""
    comps = [(p, i) for p in x for i in range(int(np.prod(np.shape(x[p])[1:])))]
    t = {p: np.zeros((len(comps),) + np.shape(x[p]), np.dtype(x[p].dtype)) for p in x}
    for k, (p, i) in enumerate(comps):
        t[p].reshape(len(comps), np.shape(x[p])[0], -1)[k, :, i] = 1
    return {p: jnp.asarray(v) for p, v in t.items()}, comps


def gradient_of(dy, x: dict, comps: list[tuple[str, int]]) -> dict:
    """``x``'s gradient from :func:`forward_mode`'s ``dy`` along :func:`unit_tangents`."""
    return {p: jnp.stack([dy[k] for k, (q, _) in enumerate(comps) if q == p], axis=-1).reshape(np.shape(x[p])) for p in x}
