"""qjax: batched, differentiable robustness studies of adaptive quadrotor controllers.

Layout (the folders are the architecture):

* ``qjax.sim``: the simulator as pure JAX functions: rotations, params pytrees, plant,
  allocation, references, the closed-loop rollout, steady-state analysis;
* ``qjax.controllers``: one module per control law;
* ``qjax.study``: what is done with many rollouts: sampling and constraints, sweeps and their
  storage, statistics, reports, ``qjax run`` figures;
* ``qjax.config`` (TOML -> params), ``qjax.tune``, ``qjax.bench``, ``qjax.cli`` at the top.

The public names are imported lazily (PEP 562), so ``import qjax.cli`` can still choose the
number of CPU devices before JAX starts its backend. The flat module names of qjax 0.1
(``qjax.sweep``, ``qjax.rollout``, ...) still import, as aliases of the modules' new homes.
"""

import importlib
import importlib.abc
import importlib.util
import os
import sys

__version__ = "0.1.0"

# XLA's CPU copy insertion, by default, copies every loop-carried buffer it cannot prove is
# read before it is overwritten; its region analysis proves more of them. On the all-on
# scenario's loop it halved the copies (462 -> 247) and ran 1.19x faster (interleaved in one
# process); it only moves data, so results are bit for bit the same (the paper-case golden
# test holds). XLA reads XLA_FLAGS when its backend starts, so this must come first; a flag
# already in XLA_FLAGS is left as it is.
_XLA_FLAG = "--xla_cpu_copy_insertion_use_region_analysis=true"
if _XLA_FLAG.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _XLA_FLAG).strip()

_EXPORTS = {
    "steady_state": "qjax.sim.analysis",
    "ConfigError": "qjax.config",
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
    "STATUS_NAMES": "qjax.sim.rollout",
    "Result": "qjax.sim.rollout",
    "SimConfig": "qjax.sim.rollout",
    "rollout": "qjax.sim.rollout",
    "rollout_batch": "qjax.sim.rollout",
    "rollout_jit": "qjax.sim.rollout",
    "summarize": "qjax.sim.rollout",
    "load_sweep": ("qjax.study.sampling", "load"),
    "run_sweep": ("qjax.study.sweep", "run"),
}

__all__ = sorted(_EXPORTS)

# qjax 0.1's flat modules -> their homes (old import paths keep working)
_MOVED = {
    **{m: f"qjax.sim.{m}" for m in ("_pytree", "rotations", "params", "plant", "allocation", "reference", "rollout", "analysis")},
    "controller": "qjax.controllers.adaptive",
    **{m: f"qjax.study.{m}" for m in ("sampling", "constraints", "sweep", "storage", "stats", "report", "simulate", "figures")},
}


class _MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """``import qjax.sweep`` returns the module ``qjax.study.sweep`` itself (one module object,
    so monkeypatching either name patches both)."""

    def find_spec(self, fullname, path=None, target=None):
        short = fullname.removeprefix("qjax.")
        if fullname.startswith("qjax.") and short in _MOVED:
            return importlib.util.spec_from_loader(fullname, self)
        return None

    def create_module(self, spec):
        return importlib.import_module(_MOVED[spec.name.removeprefix("qjax.")])

    def exec_module(self, module):
        pass


if not any(isinstance(f, _MovedModules) for f in sys.meta_path):
    sys.meta_path.append(_MovedModules())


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

    from qjax.config import ConfigError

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

    from qjax.config import ConfigError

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
