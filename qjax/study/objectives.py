"""The differentiable metrics that ``worst``, the gradient sensitivity and the reliability
work ascend or descend: each a smooth surrogate of a results column (``METRICS``)."""

from __future__ import annotations

import jax.numpy as jnp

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
