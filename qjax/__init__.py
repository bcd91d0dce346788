"""qjax: batched, differentiable robustness studies of adaptive quadrotor controllers.

Layout (the folders are the architecture; each module imports only from below it):

* ``qjax.errors`` at the bottom: the one error hierarchy;
* ``qjax.sim``: the simulator's floor as pure JAX functions: rotations, params pytrees, plant,
  scenarios, allocation, references, steady-state analysis;
* ``qjax.controllers``: one module per control law, on ``qjax.sim``;
* ``qjax.rollout``: the plant and a law composed (above both), ``qjax.xla`` its per-program
  options;
* ``qjax.config``: TOML -> validated spec -> params pytree and static ``SimConfig``;
* ``qjax.study``: what is done with many rollouts (draws, sweeps, analyses, reports);
* ``qjax.tune``, ``qjax.bench``, ``qjax.cli`` at the top.

Importing qjax changes neither ``os.environ`` nor JAX's configuration. The public names are
imported lazily (PEP 562), so ``import qjax.cli`` can still choose the number of CPU devices
before JAX starts its backend.
"""


import importlib

from qjax.version import __version__  # noqa: F401

_EXPORTS = {
    "steady_state": "qjax.sim.analysis",
    "LawSpec": "qjax.controllers.interface",
    "Variant": "qjax.controllers.interface",
    "register_controller": "qjax.controllers.interface",
    "GainTable": "qjax.schema",
    "gain": "qjax.schema",
    "ConfigError": "qjax.errors",
    "QjaxError": "qjax.errors",
    "load": "qjax.config",
    "stack": "qjax.config",
    "to_params": "qjax.config",
    "unstack": "qjax.config",
    "Controller": "qjax.sim.params",
    "Gains": "qjax.sim.params",
    "Initial": "qjax.sim.params",
    "Params": "qjax.sim.params",
    "Reference": "qjax.sim.params",
    "Vehicle": "qjax.sim.params",
    "Wind": "qjax.sim.params",
    "PlantState": "qjax.sim.plant",
    "STATUS_NAMES": "qjax.rollout",
    "Result": "qjax.rollout",
    "SimConfig": "qjax.rollout",
    "rollout": "qjax.rollout",
    "rollout_batch": "qjax.rollout",
    "rollout_jit": "qjax.rollout",
    "summarize": "qjax.rollout",
    "load_sweep": ("qjax.study.sampling", "load"),
    "run_sweep": ("qjax.study.sweep", "run"),
}

__all__ = sorted(_EXPORTS)

def __getattr__(name):
    try:
        target = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'qjax' has no attribute {name!r}") from None
    module, attr = target if isinstance(target, tuple) else (target, name)
    return getattr(importlib.import_module(module), attr)


def enable_x64() -> None:
    """Turn on JAX's 64-bit mode for this process (needed by float64 configs). qjax never does
    this as a side effect of building params; the CLI calls it when a config asks for float64."""
    import jax

    jax.config.update("jax_enable_x64", True)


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


def use_distributed(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
                    heartbeat_timeout_s: int = 10, connect_timeout_s: int = 60) -> bool:  # fmt: skip
    """Join a multi-process JAX run (``jax.distributed``) before anything touches a device.

    With flags: ``coordinator = "HOST:PORT"``, ``num_processes``, ``process_id``. Without them,
    under SLURM with more than one task (``SLURM_NTASKS > 1``), ``jax.distributed.initialize()``
    reads them from the environment. CPU processes use gloo collectives. A process that dies is
    noticed by the others within ``heartbeat_timeout_s`` (they then stop with an error, and the
    chunks already written stay: ``--resume`` finishes the folder). A coordinator that does not
    answer within ``connect_timeout_s`` is one line. Returns whether it joined."""
    import os

    import jax

    from qjax.errors import ConfigError

    flags = (coordinator, num_processes, process_id)
    if all(f is None for f in flags):
        if int(os.environ.get("SLURM_NTASKS", "1")) <= 1:
            return False
        kwargs = {}
    else:
        check_distributed(coordinator, num_processes, process_id)
        kwargs = {"coordinator_address": coordinator, "num_processes": num_processes, "process_id": process_id}
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(**kwargs, heartbeat_timeout_seconds=heartbeat_timeout_s, shutdown_timeout_seconds=heartbeat_timeout_s,
                                   initialization_timeout=connect_timeout_s)  # fmt: skip
    except Exception as e:  # noqa: BLE001  (XLA raises its own runtime error types)
        where = kwargs.get("coordinator_address", "the SLURM coordinator")
        raise ConfigError(f"--coordinator {where}: could not join the run within {connect_timeout_s} s "
                          f"({str(e).splitlines()[0][:200] if str(e) else type(e).__name__})") from None
    return True


def check_distributed(coordinator: str | None, num_processes: int | None, process_id: int | None) -> None:
    """The multi-process flags, checked before any process starts: all three or none, a port in
    [1, 65535], a host name that resolves, and 0 <= process id < number of processes."""
    import socket

    from qjax.errors import ConfigError

    flags = (coordinator, num_processes, process_id)
    if all(f is None for f in flags):
        return
    if any(f is None for f in flags):
        raise ConfigError("--coordinator, --num-processes and --process-id go together")
    if num_processes < 1:
        raise ConfigError(f"--num-processes: must be >= 1, got {num_processes}")
    if not 0 <= process_id < num_processes:
        raise ConfigError(f"--process-id: must be in [0, {num_processes - 1}], got {process_id}")
    host, sep, port = coordinator.rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ConfigError(f"--coordinator: expected HOST:PORT with a port in [1, 65535], got {coordinator!r}")
    try:
        socket.getaddrinfo(host.strip("[]"), int(port))
    except (OSError, UnicodeError) as e:
        raise ConfigError(f"--coordinator: host {host!r} does not resolve ({e.strerror or e})") from None
