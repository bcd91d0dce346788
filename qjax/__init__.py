"""qjax: batched, differentiable robustness studies of adaptive quadrotor controllers.

The public names are imported lazily (PEP 562), so ``import qjax.cli`` can still choose the
number of CPU devices before JAX starts its backend.
"""

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "steady_state": "qjax.analysis",
    "ConfigError": "qjax.config",
    "load": "qjax.config",
    "stack": "qjax.config",
    "to_params": "qjax.config",
    "unstack": "qjax.config",
    "Controller": "qjax.params",
    "Gains": "qjax.params",
    "Initial": "qjax.params",
    "Params": "qjax.params",
    "Reference": "qjax.params",
    "Vehicle": "qjax.params",
    "Wind": "qjax.params",
    "PlantState": "qjax.plant",
    "STATUS_NAMES": "qjax.rollout",
    "Result": "qjax.rollout",
    "SimConfig": "qjax.rollout",
    "rollout": "qjax.rollout",
    "rollout_batch": "qjax.rollout",
    "rollout_jit": "qjax.rollout",
    "summarize": "qjax.rollout",
    "load_sweep": ("qjax.sampling", "load"),
    "run_sweep": ("qjax.sweep", "run"),
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    try:
        target = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'qjax' has no attribute {name!r}") from None
    module, attr = target if isinstance(target, tuple) else (target, name)
    return getattr(importlib.import_module(module), attr)


def use_cpu_devices(n: int | None = None) -> None:
    """Split the host CPU into ``n`` JAX devices (default: the usable cores), so a batch sharded
    over them runs on every core: on 2 cores this measured 1.95x one device, where XLA's own
    intra-op threads gave nothing. No effect once JAX's backend has started, or when XLA_FLAGS
    already sets a device count."""
    import os

    import jax

    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    n = n or len(os.sched_getaffinity(0))
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:
        pass
