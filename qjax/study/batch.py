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


# A CPU call holds at most this many bytes of rows per byte of a core's L2 cache: one control
# step makes some 250 passes over the rows of its device (one loop per XLA fusion), so the rows
# of one call should stay in L2 between passes. Measured on a 2-core AMD EPYC (512 KB L2 per
# core), `qjax bench --blocks 256 512 1024 2048`: 512 rows per device ran all-off 1.35x and
# all-on 1.30x faster than 2048, and 1024 fell off the same cliff as 2048.
CACHE_BYTES_PER_ROW = 1024


def l2_bytes() -> int:
    """The L2 cache of one core (sysconf, then sysfs; 512 KB where neither says)."""
    import os

    try:
        size = int(os.sysconf("SC_LEVEL2_CACHE_SIZE"))
        if size > 0:
            return size
    except (ValueError, OSError, AttributeError):
        pass
    try:
        base = "/sys/devices/system/cpu/cpu0/cache"
        for idx in sorted(os.listdir(base)):
            with open(f"{base}/{idx}/level") as f:
                if f.read().strip() == "2":
                    with open(f"{base}/{idx}/size") as g:
                        text = g.read().strip().upper()
                    return int(text.rstrip("KM")) * (1024 if text.endswith("K") else 2**20 if text.endswith("M") else 1)
    except (OSError, ValueError):
        pass
    return 512 * 1024


def rows_per_device() -> int | None:
    """Rows of one device in one CPU call: the largest power of two whose rows fit the L2 cache
    at ``CACHE_BYTES_PER_ROW`` (within 256 .. 4096); None on an accelerator (no limit)."""
    if jax.devices()[0].platform != "cpu":
        return None
    fit = max(1, l2_bytes() // CACHE_BYTES_PER_ROW)
    return int(min(4096, max(256, 2 ** int(np.log2(fit)))))


def blocks(rows: int, n_devices: int, per_device: int | None = None) -> tuple[int, int]:
    """``(size, count)``: ``rows`` as ``count`` calls of ``size`` rows each (a multiple of the
    devices; the last call padded), at most ``per_device`` rows per device (default
    :func:`rows_per_device`)."""
    per_device = per_device if per_device is not None else rows_per_device()
    if per_device is None or rows <= per_device * n_devices:
        return rows, 1
    count = -(-rows // (per_device * n_devices))
    size = -(-rows // count)
    return -(-size // n_devices) * n_devices, count


def in_blocks(host, run, size: int, count: int):
    """``run(block, j)`` over ``count`` row blocks of ``size`` rows of the host batch ``host``
    (the last one padded with its own last row, so that every call has one shape: one compile),
    and the host results concatenated in row order. Each rollout's result depends on its own
    row only, so the blocks give the same bits as one call."""
    if count == 1:
        return run(host, 0)
    rows = jax.tree.leaves(host)[0].shape[0]
    parts = []
    for j in range(count):
        sel = np.minimum(np.arange(j * size, (j + 1) * size), min(rows, (j + 1) * size) - 1)
        parts.append(run(jax.tree.map(lambda x: np.asarray(x)[sel], host), j))
    return jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs])[:rows], *parts)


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
