"""``qjax sweep``: thousands of perturbed rollouts, chunked, sharded over devices, resumable.

Data flow: ``sampling.draw`` (host, reproducible) -> per chunk: params batch (rows = draws x
controllers, paired) -> ``device_put`` sharded over ``jax.devices()`` -> one AOT-compiled
``jit(vmap(rollout))`` -> per-rollout metrics -> ``DIR/chunks/chunk-NNNNN.parquet`` written
atomically -> ``DIR/results.parquet`` + ``DIR/manifest.json``. An interrupted sweep keeps every
finished chunk; ``resume=True`` recomputes only the missing ones. Memory does not grow with
the number of steps (metrics live in the scan carry) and is bounded per chunk.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from qjax import config, sampling
from qjax.config import ConfigError
from qjax.params import GRAVITY, Params
from qjax.rollout import STATUS_NAMES, rollout_batch, summarize

# device memory per rollout row of a chunk: XLA's memory_analysis() of the compiled rollout
# gives 0.80 KB (float32) and 1.61 KB (float64) of arguments, temporaries and outputs per row,
# independent of N and of the horizon; the budget uses 5x that for host copies and tables
BYTES_PER_ROW = {"float32": 4096, "float64": 8192}
# XLA's CPU runtime deadlocked here (jax 0.10.2, 2 host devices) once a sharded call held more
# than ~6k rows per device (8192 hung, 6144 ran); 4096 per device is as fast per row
MAX_ROWS_PER_DEVICE = 4096


@dataclass
class SweepResult:
    table: pd.DataFrame
    manifest: dict
    out_dir: Path | None


def chunk_rows(sweep: sampling.Sweep, n_devices: int) -> int:
    """Draws per chunk: from ``chunk_size`` or the memory budget, a multiple of the devices."""
    c = len(sweep.spec.controllers)
    if sweep.spec.chunk_size is not None:
        draws = sweep.spec.chunk_size
    else:
        budget_rows = int(sweep.spec.memory_budget_mb * 2**20 / BYTES_PER_ROW[sweep.run.sim.dtype])
        draws = max(1, budget_rows // c)
    cap = MAX_ROWS_PER_DEVICE * n_devices if jax.devices()[0].platform == "cpu" else 16384
    return max(1, min(draws, cap // c, sweep.n_samples))


def params_for(sweep: sampling.Sweep, values: dict, idx: np.ndarray, pad_to: int | None = None) -> Params:
    """Host params batch for draws ``idx``: rows ``i * C + c`` (draw-major, controllers paired).

    ``pad_to`` repeats the last draw so every chunk has the same shape (one compile)."""
    controllers = sweep.spec.controllers
    if pad_to is not None and len(idx) < pad_to:
        idx = np.concatenate([idx, np.full(pad_to - len(idx), idx[-1])])
    dtype = np.dtype(sweep.run.sim.dtype)
    flags = np.array([config.CONTROLLERS[c] for c in controllers], dtype)  # (C, 3)
    k, c = len(idx), len(controllers)

    def leaf(keypath, base):
        name = ".".join(p.name for p in keypath)
        if name in values:
            arr = np.asarray(values[name][idx], dtype)
        else:
            arr = np.broadcast_to(np.asarray(base, dtype), (k,) + np.shape(base))
        return np.repeat(arr, c, axis=0)

    batch = jax.tree_util.tree_map_with_path(leaf, sweep.base_params)
    ctrl = batch.controller
    tiled = np.tile(flags, (k, 1))
    ctrl = type(ctrl)(**{**ctrl.__dict__, "adapt_z": tiled[:, 0], "adapt_xy": tiled[:, 1], "adapt_com": tiled[:, 2]})
    return type(batch)(**{**batch.__dict__, "controller": ctrl})


def _sharding(n_devices: int):
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(jax.devices()[:n_devices]), ("batch",))
    return NamedSharding(mesh, PartitionSpec("batch"))


def metrics_frame(res, cfg, batch: Params) -> pd.DataFrame:
    """Per-row metrics, estimate errors against the true values, and the status name."""
    s = {k: np.asarray(v) for k, v in jax.device_get(summarize(res, cfg)).items()}
    m = np.asarray(batch.vehicle.mass, float)
    force = np.asarray(batch.wind.force, float)
    com = np.asarray(batch.vehicle.com, float)
    out = {
        "status": np.asarray(STATUS_NAMES, dtype=object)[s.pop("status")],
        "gamma_x_hat": s["gamma_xy_hat"][:, 0],
        "gamma_y_hat": s["gamma_xy_hat"][:, 1],
        "com_x_hat_m": s["com_hat_m"][:, 0],
        "com_y_hat_m": s["com_hat_m"][:, 1],
    }
    gxy, chat = s.pop("gamma_xy_hat"), s.pop("com_hat_m")
    out.update({k: v.astype(float) for k, v in s.items()})
    out["gamma_z_error_N"] = out["gamma_z_hat"] - (m * GRAVITY + force[:, 2])
    out["gamma_xy_error_N"] = np.linalg.norm(gxy - force[:, :2], axis=1)
    out["com_error_m"] = np.linalg.norm(chat - com[:, :2], axis=1)
    return pd.DataFrame(out)


def _write_atomic(df: pd.DataFrame, path: Path) -> None:
    tmp = path.with_suffix(".tmp")
    df.to_parquet(tmp, index=False)
    os.replace(tmp, path)


def _write_json(obj: dict, path: Path) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str) + "\n")
    os.replace(tmp, path)


class _Progress:
    """tqdm on a terminal, one log line per chunk otherwise."""

    def __init__(self, total: int, done: int, quiet: bool):
        self.total, self.done, self.start, self.quiet, self.t0 = total, done, done, quiet, time.perf_counter()
        self.bar = None
        if not quiet and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=done, unit="rollout", unit_scale=True, desc="sweep")

    def update(self, n: int, chunk: int, n_chunks: int) -> None:
        self.done += n
        if self.bar is not None:
            self.bar.update(n)
        elif not self.quiet:
            dt = time.perf_counter() - self.t0
            rate = (self.done - self.start) / max(dt, 1e-9)
            eta = (self.total - self.done) / rate if rate > 0 else math.inf
            print(f"chunk {chunk + 1}/{n_chunks}: {self.done}/{self.total} rollouts, {rate:,.0f} rollouts/s, ETA {eta:.0f} s", file=sys.stderr, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def versions() -> dict:
    import qjax

    import jaxlib

    return {
        "qjax": qjax.__version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__, "numpy": np.__version__,
        "pandas": pd.__version__, "python": platform.python_version(),
    }  # fmt: skip


def run(
    sweep: sampling.Sweep,
    out_dir: str | Path | None = None,
    resume: bool = False,
    n_devices: int | None = None,
    quiet: bool = False,
    max_chunks: int | None = None,
) -> SweepResult:
    """Run a sweep; with ``out_dir`` every chunk is written as it finishes.

    ``max_chunks`` stops after that many new chunks (what an interrupt does, for tests)."""
    t_start = time.perf_counter()
    n_devices = n_devices or len(jax.devices())
    controllers = list(sweep.spec.controllers)
    c = len(controllers)
    values, cell = sampling.draw(sweep)
    shapes = {p: s for p, (_, s) in sweep.axes.items()}
    draws = chunk_rows(sweep, n_devices)
    rows = draws * c
    pad_rows = -(-rows // n_devices) * n_devices  # rows padded to a multiple of the devices
    draws_padded = -(-pad_rows // c)
    n_chunks = -(-sweep.n_samples // draws)
    cfg = sweep.sim_config()

    out = Path(out_dir) if out_dir is not None else None
    chunk_dir = out / "chunks" if out is not None else None
    manifest = {
        "sweep_file": sweep.source,
        "sweep_text": sweep.text,
        "sweep": sweep.spec.model_dump(mode="json"),
        "run_config": sweep.run.model_dump(mode="json"),
        "digest": sweep.digest,
        "seed": sweep.spec.seed,
        "n_samples": sweep.n_samples,
        "n_cells": sweep.n_cells,
        "controllers": controllers,
        "chunk_draws": draws,
        "n_chunks": n_chunks,
        "horizon_s": cfg.horizon,
        "dt": cfg.dt,
        "dtype": sweep.run.sim.dtype,
        "axes": {p: sampling.component_names(p, s) for p, s in shapes.items()},
        "grid_axes": sweep.grid_axes,
        "versions": versions(),
        "devices": [str(d) for d in jax.devices()[:n_devices]],
        "platform": jax.devices()[0].platform,
        "complete": False,
    }
    if out is not None:
        prev = out / "manifest.json"
        if prev.exists():
            old = json.loads(prev.read_text())
            if not resume:
                raise ConfigError(f"{out}: already holds a sweep; pass --resume to finish it or choose another --out")
            if old.get("digest") != sweep.digest:
                raise ConfigError(f"{out}: --resume: the folder was made from a different sweep or config (digest {old.get('digest')} != {sweep.digest})")
            draws, n_chunks = old["chunk_draws"], old["n_chunks"]
            rows = draws * c
            pad_rows = -(-rows // n_devices) * n_devices
            draws_padded = -(-pad_rows // c)
            manifest["chunk_draws"], manifest["n_chunks"] = draws, n_chunks
        chunk_dir.mkdir(parents=True, exist_ok=True)
        _write_json(manifest, out / "manifest.json")

    def chunk_path(i: int) -> Path:
        return chunk_dir / f"chunk-{i:05d}.parquet"

    todo = [i for i in range(n_chunks) if out is None or not chunk_path(i).exists()]
    sharding = _sharding(n_devices)
    compiled, compile_s = None, 0.0
    frames: dict[int, pd.DataFrame] = {}
    done_before = sum(min(draws, sweep.n_samples - i * draws) for i in range(n_chunks) if i not in todo) * c
    progress = _Progress(sweep.n_samples * c, done_before, quiet)
    run_s, new_rollouts = 0.0, 0
    try:
        for count, i in enumerate(todo):
            if max_chunks is not None and count >= max_chunks:
                break
            idx = np.arange(i * draws, min((i + 1) * draws, sweep.n_samples))
            host = params_for(sweep, values, idx, pad_to=draws_padded)
            batch = jax.device_put(host, sharding)
            if compiled is None:
                t0 = time.perf_counter()
                compiled = rollout_batch.lower(batch, cfg).compile()
                compile_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            res = jax.block_until_ready(compiled(batch))
            run_s += time.perf_counter() - t0
            n_real = len(idx) * c
            new_rollouts += n_real
            res = jax.tree.map(lambda x: np.asarray(x)[:n_real], _to_host(res._replace(trace=None)))
            host = jax.tree.map(lambda x: x[:n_real], host)
            frames[i] = _frame(sweep, res, cfg, host, idx, values, cell, shapes, controllers)
            if out is not None and jax.process_index() == 0:
                _write_atomic(frames[i], chunk_path(i))
            progress.update(n_real, i, n_chunks)
    finally:
        progress.close()

    complete = all(out is None and i in frames or out is not None and chunk_path(i).exists() for i in range(n_chunks))
    if out is not None and complete:
        table = pd.concat([pd.read_parquet(chunk_path(i)) for i in range(n_chunks)], ignore_index=True)
    else:
        table = pd.concat([frames[i] for i in sorted(frames)], ignore_index=True) if frames else pd.DataFrame()
    manifest.update(
        complete=complete,
        wall_s=time.perf_counter() - t_start,
        compile_s=compile_s,
        run_s=run_s,
        new_rollouts=new_rollouts,
        rollouts_per_s=new_rollouts / run_s if run_s > 0 else None,
        env_steps_per_s=new_rollouts * cfg.n_steps / run_s if run_s > 0 else None,
    )
    if out is not None and jax.process_index() == 0:
        if complete:
            _write_atomic(table, out / "results.parquet")
            if sweep.spec.keep_traces > 0:
                _write_atomic(kept_traces(sweep, values, controllers), out / "traces.parquet")
        _write_json(manifest, out / "manifest.json")
    return SweepResult(table, manifest, out)


def _to_host(tree):
    """Fetch a (possibly multi-process) sharded result: with ``jax.distributed`` initialised,
    every process gathers the whole batch (only process 0 writes files). Single-process runs,
    the only ones tested here, take the plain ``device_get`` path."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def _frame(sweep, res, cfg, host, idx, values, cell, shapes, controllers) -> pd.DataFrame:
    c = len(controllers)
    df = metrics_frame(res, cfg, host)
    cols = {
        "controller": np.tile(np.asarray(controllers, dtype=object), len(idx)),
        "sample": np.repeat(idx, c),
        "cell": np.repeat(cell[idx], c),
    }
    for name, col in sampling.sample_columns({p: v[idx] for p, v in values.items()}, shapes).items():
        cols[name] = np.repeat(col, c)
    return pd.concat([pd.DataFrame(cols), df], axis=1)


def kept_traces(sweep: sampling.Sweep, values: dict, controllers: list[str]) -> pd.DataFrame:
    """Decimated error traces of the first ``keep_traces`` draws (re-run with traces on; the
    rollouts are the same functions of the same params, so their metrics match the table)."""
    k = min(sweep.spec.keep_traces, sweep.n_samples)
    idx = np.arange(k)
    cfg = sweep.sim_config(trace_every=sweep.spec.trace_every)
    host = params_for(sweep, values, idx)
    res = jax.device_get(rollout_batch(jax.tree.map(jnp.asarray, host), cfg))
    tr = res.trace
    n_t = np.asarray(tr.t).shape[1]
    return pd.DataFrame(
        {
            "controller": np.repeat(np.tile(np.asarray(controllers, dtype=object), k), n_t),
            "sample": np.repeat(np.repeat(idx, len(controllers)), n_t),
            "t": np.asarray(tr.t, float).ravel(),
            "position_error": np.asarray(tr.position_error, float).ravel(),
            "yaw_error": np.asarray(tr.yaw_error, float).ravel(),
            "gamma_x_hat": np.asarray(tr.gamma_xy, float)[..., 0].ravel(),
            "gamma_y_hat": np.asarray(tr.gamma_xy, float)[..., 1].ravel(),
            "com_x_hat": np.asarray(tr.com, float)[..., 0].ravel(),
            "com_y_hat": np.asarray(tr.com, float)[..., 1].ravel(),
        }
    )


def from_manifest(out_dir: str | Path) -> tuple[sampling.Sweep, dict]:
    """Rebuild the exact sweep a folder was made from (for replay and report)."""
    out = Path(out_dir)
    path = out / "manifest.json"
    if not path.is_file():
        raise ConfigError(f"{out}: no manifest.json: not a sweep folder")
    man = json.loads(path.read_text())
    spec = sampling.SweepSpec.model_validate(man["sweep"])
    run_spec = config.RunSpec.model_validate(man["run_config"])
    return sampling.Sweep(spec, run_spec, man["sweep_file"], man["sweep_text"]), man


def replay_params(sweep: sampling.Sweep, sample: int) -> Params:
    """Host params (one row per controller) of draw ``sample``."""
    if not 0 <= sample < sweep.n_samples:
        raise ConfigError(f"--sample: must be in [0, {sweep.n_samples - 1}], got {sample}")
    values, _ = sampling.draw(sweep)
    return params_for(sweep, values, np.array([sample]))
