"""qjax: batched, differentiable robustness studies of adaptive quadrotor controllers."""

from qjax.analysis import steady_state
from qjax.config import ConfigError, load, stack, to_params, unstack
from qjax.params import Controller, Gains, Initial, Params, Reference, Vehicle, Wind
from qjax.plant import PlantState
from qjax.rollout import STATUS_NAMES, Result, SimConfig, rollout, rollout_batch, rollout_jit, summarize

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "Controller",
    "Gains",
    "Initial",
    "Params",
    "PlantState",
    "Reference",
    "Result",
    "STATUS_NAMES",
    "SimConfig",
    "Vehicle",
    "Wind",
    "load",
    "rollout",
    "rollout_batch",
    "rollout_jit",
    "stack",
    "steady_state",
    "summarize",
    "to_params",
    "unstack",
]
