"""The one path from draws to a batch on the devices: draw -> validate -> params -> shard.

``sweep``, ``worst``, ``stress``, the sensitivity, ``tune`` and ``bench`` all build their
batches here, so a draw means the same params wherever it runs: rows ``i * C + c`` (draw-major,
controllers paired), the rollout's noise key ``(seed, sample)``, and the rows a constraint
rejects run with the base values (their results are discarded).
"""

from __future__ import annotations

import jax
import numpy as np

from qjax.controllers import family_of, switches
from qjax.errors import ConfigError
from qjax.sim.params import Params
from qjax.study import constraints, sampling


def row_families(controllers, k: int) -> list[str]:
    """The law family of each row of a chunk of ``k`` draws (rows ``i * C + c``)."""
    return [family_of(c) for c in controllers] * k


def params_for(sweep: sampling.Sweep, values: dict, idx: np.ndarray, pad_to: int | None = None, rejected: np.ndarray | None = None) -> Params:
    """Host params batch for draws ``idx`` (``values`` holds exactly their draws, in order):
    rows ``i * C + c`` (draw-major, controllers paired).

    ``pad_to`` repeats the last draw so every chunk has the same shape (one compile); rows in
    ``rejected`` run with the base values (their results are discarded)."""
    controllers = sweep.spec.controllers
    sel = np.arange(len(idx))
    if pad_to is not None and len(idx) < pad_to:
        sel = np.concatenate([sel, np.full(pad_to - len(idx), len(idx) - 1)])
    keep = None if rejected is None or not rejected.any() else ~rejected[sel]
    dtype = np.dtype(sweep.run.sim.dtype)
    flags = np.array([switches(c) for c in controllers], dtype)  # (C, 3)
    k, c = len(sel), len(controllers)

    samples = np.asarray(idx, np.int64)[sel]

    def leaf(keypath, base):
        name = ".".join(p.name for p in keypath)
        if name == "noise.seed":  # the rollout's key: (sweep seed, sample index)
            return np.full(k * c, sweep.spec.seed, np.uint32)
        if name == "noise.sample":
            return np.repeat(samples.astype(np.uint32), c)
        full = np.broadcast_to(np.asarray(base, dtype), (k,) + np.shape(base))
        if name in values:
            arr = np.asarray(values[name][sel], dtype)
            if keep is not None:
                arr = np.where(keep.reshape((k,) + (1,) * (arr.ndim - 1)), arr, full)
        else:
            arr = full
        return np.repeat(arr, c, axis=0)

    batch = jax.tree_util.tree_map_with_path(leaf, sweep.base_params)
    ctrl = batch.controller
    tiled = np.tile(flags, (k, 1))
    ctrl = type(ctrl)(**{**ctrl.__dict__, "adapt_z": tiled[:, 0], "adapt_xy": tiled[:, 1], "adapt_com": tiled[:, 2]})
    return type(batch)(**{**batch.__dict__, "controller": ctrl})


def sharding(n_devices: int):
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(jax.devices()[:n_devices]), ("batch",))
    return NamedSharding(mesh, PartitionSpec("batch"))


def validate(sweep, values: dict, idx: np.ndarray) -> np.ndarray:
    """Check drawn rows against the config constraints before they run: an error naming the
    sample (``on_invalid = "error"``), or the mask of the rows to reject."""
    bad, why = constraints.invalid(sweep, values, idx.size)
    if bad.any() and sweep.spec.on_invalid != "reject":
        j = int(np.flatnonzero(bad)[0])
        raise ConfigError(f"{sweep.source}: sample {int(idx[j])}: drawn values break a constraint ({why[j]}); "
                          'narrow the distributions, or set on_invalid = "resample" or "reject"')  # fmt: skip
    return bad


def to_host(tree):
    """Fetch a (possibly multi-process) sharded result: with ``jax.distributed`` initialised,
    every process gathers the whole batch (only process 0 writes files). Single-process runs,
    the only ones tested here, take the plain ``device_get`` path."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def replay_params(sweep: sampling.Sweep, sample: int, pad_to: int | None = None) -> Params:
    """Host params (one row per controller) of draw ``sample`` (padded to ``pad_to`` draws)."""
    if not 0 <= sample < sweep.n_samples:
        raise ConfigError(f"--sample: must be in [0, {sweep.n_samples - 1}], got {sample}")
    idx = np.array([sample])
    values, _ = sampling.draw(sweep, idx)
    bad, why = constraints.invalid(sweep, values, 1)
    if bad[0]:
        raise ConfigError(f"--sample {sample}: this draw was rejected by the sweep ({why[0]}); it has no rollout to replay")
    return params_for(sweep, values, idx, pad_to=pad_to)


def insert(batch, xs: dict):
    def leaf(keypath, x):
        name = ".".join(k.name for k in keypath)
        return xs[name].astype(x.dtype) if name in xs else x

    return jax.tree_util.tree_map_with_path(leaf, batch)


def one_controller(sw: sampling.Sweep, controller: str | None) -> tuple[sampling.Sweep, str]:
    names = list(sw.spec.controllers)
    c = controller or names[0]
    if c not in names:
        raise ConfigError(f"--controller: {c!r} is not in this sweep; allowed: {', '.join(names)}")
    return sampling.Sweep(sw.spec.model_copy(update={"controllers": (c,)}), sw.run, sw.source, sw.text), c


def draw_batch(sw, idx, pad_to: int | None = None):
    """Draws ``idx`` (a contiguous range), their constraint check and their host params:
    ``(values, params, rejected mask)`` (rejected rows run with the base values)."""
    values, _ = sampling.draw(sw, idx)
    bad = constraints.invalid(sw, values, idx.size)[0]
    return values, params_for(sw, values, idx, pad_to=pad_to, rejected=bad), bad


def draw_batch_at(sw, idx):
    """Draws at arbitrary sample indices (one contiguous draw each), stacked."""
    parts = [draw_batch(sw, np.array([i])) for i in idx]
    values = {p: np.concatenate([v[p] for v, _, _ in parts]) for p in parts[0][0]}
    host = jax.tree.map(lambda *xs: np.concatenate(xs), *[h for _, h, _ in parts])
    return values, host, np.concatenate([b for _, _, b in parts])


def on_devices(sw, idx: np.ndarray, n_devices: int):
    """Draws ``idx`` -> validated -> params, padded to a multiple of the devices -> sharded over
    the first ``n_devices``: ``(device batch, host params, rejected mask)``."""
    values, host, bad = draw_batch(sw, np.asarray(idx, np.int64), pad_to=-(-len(idx) // n_devices) * n_devices)
    return jax.device_put(host, sharding(n_devices)), host, bad
