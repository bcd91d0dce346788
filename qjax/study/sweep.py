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
from pydantic import ValidationError

from qjax import config
from qjax.study import constraints, sampling, stats, storage
from qjax.config import ConfigError
from qjax.sim.params import GRAVITY, Params
from qjax.controllers import family_of
from qjax.sim.rollout import STATUS_NAMES, rollout_mixed, rollout_segmented, segments, summarize

# device memory per rollout row of a chunk: XLA's memory_analysis() of the compiled rollout
# gives 0.80 KB (float32) and 1.61 KB (float64) of arguments, temporaries and outputs per row,
# independent of N and of the horizon; the budget uses 5x that for host copies and tables
BYTES_PER_ROW = {"float32": 4096, "float64": 8192}
# XLA's CPU runtime deadlocked here (jax 0.10.2, 2 host devices) once a sharded call held more
# than ~6k rows per device (8192 hung, 6144 ran); 4096 per device is as fast per row
MAX_ROWS_PER_DEVICE = 4096


class SweepResult:
    """A sweep's manifest, its per-(controller, status) counts and its table (read lazily from
    ``results.parquet`` for a sweep written to disk: a large table stays there until asked for)."""

    def __init__(self, table: pd.DataFrame | None, manifest: dict, out_dir: Path | None, counts: dict):
        self._table, self.manifest, self.out_dir, self.counts = table, manifest, out_dir, counts

    @property
    def table(self) -> pd.DataFrame:
        if self._table is None:
            path = self.out_dir / "results.parquet" if self.out_dir is not None else None
            self._table = storage.read_parquet(path) if path is not None and path.is_file() else pd.DataFrame()
        return self._table


def chunk_rows(sweep: sampling.Sweep, n_devices: int) -> int:
    """Draws per chunk: from ``chunk_size`` or the memory budget, a multiple of the devices."""
    c = len(sweep.spec.controllers)
    if sweep.spec.chunk_size is not None:
        draws = sweep.spec.chunk_size
    else:
        budget_rows = int(sweep.spec.memory_budget_mb * 2**20 / bytes_per_row(sweep))
        draws = max(1, budget_rows // c)
    return max(1, min(draws, device_row_cap(sweep.run.sim.dtype, n_devices) // c, sweep.n_samples))


def bytes_per_row(sweep: sampling.Sweep) -> int:
    """Memory per rollout row, estimated before running: the measured base, plus the delay
    lines (``max_delay`` steps of 4 rotor commands, ``max_measurement_delay`` steps of 12
    measurements), with the same 5x for copies."""
    item = 8 if sweep.run.sim.dtype == "float64" else 4
    feats = sweep.features()
    return BYTES_PER_ROW[sweep.run.sim.dtype] + 5 * item * (4 * int(feats["max_delay"]) + 12 * int(feats["max_measurement_delay"]))


def device_row_cap(dtype: str, n_devices: int) -> int:
    """The most rows one compiled call may hold. CPU: ``MAX_ROWS_PER_DEVICE`` per device (the
    runtime's limit, see above). An accelerator: half of its memory (``memory_stats()``'s
    ``bytes_limit``; 16 GiB assumed where it is not reported) over ``BYTES_PER_ROW`` (5x the
    compiled rollout's 0.8 KB per float32 row), i.e. about 2 million float32 rows on 16 GiB:
    not measured here (no GPU was available), the rule the code applies."""
    dev = jax.devices()[0]
    if dev.platform == "cpu":
        return MAX_ROWS_PER_DEVICE * n_devices
    try:
        limit = int((dev.memory_stats() or {}).get("bytes_limit", 16 * 2**30))
    except Exception:  # noqa: BLE001  (a backend without memory stats)
        limit = 16 * 2**30
    return max(1, limit // 2 // BYTES_PER_ROW[dtype]) * n_devices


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
    flags = np.array([config.CONTROLLERS[c] for c in controllers], dtype)  # (C, 3)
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


def _sharding(n_devices: int):
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(jax.devices()[:n_devices]), ("batch",))
    return NamedSharding(mesh, PartitionSpec("batch"))


BAD_STATUSES = ("diverged", "non_finite")  # rows whose metrics are NaN in the table


def metrics_frame(res, cfg, batch: Params) -> pd.DataFrame:
    """Per-row metrics, estimate errors against the true values, and the status name. Rows that
    diverged or went non-finite get NaN metrics: what they accumulated before they blew up is
    not a measurement, and must not enter quantiles or paired differences."""
    s = {k: np.asarray(v) for k, v in jax.device_get(summarize(res, cfg)).items()}
    m = np.asarray(batch.vehicle.mass, float)
    force = np.asarray(batch.wind.force, float)
    com = np.asarray(batch.vehicle.com, float)
    status = np.asarray(STATUS_NAMES, dtype=object)[s.pop("status")]
    out = {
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
    bad = np.isin(status, BAD_STATUSES)
    out = {k: np.where(bad, np.nan, np.asarray(v, float)) for k, v in out.items()}
    return pd.DataFrame({"status": status, **out})


class _Timed(dict):
    """A compile cache for :func:`rollout_segmented` that times each compile (and keeps it
    out of the progress rate)."""

    def __init__(self, cache: dict, times: dict, family: str, progress):
        super().__init__(cache)
        self.cache, self.times, self.family, self.progress = cache, times, family, progress
        self._t = None

    def __contains__(self, key):
        hit = key in self.cache
        if not hit:
            self._t = time.perf_counter()
            self.progress.compiling(f"{self.family} {key[0]}")
        return hit

    def __setitem__(self, key, value):
        dt = time.perf_counter() - (self._t or time.perf_counter())
        self.times[(self.family, key)] = dt
        self.progress.exclude(dt)
        self.progress.compiled(dt)
        self.cache[key] = value

    def __getitem__(self, key):
        return self.cache[key]


class _Progress:
    """tqdm on a terminal, log lines otherwise (one per chunk, and one at least every
    ``every`` seconds within a chunk). The rate and the ETA leave compile time out."""

    def __init__(self, total: int, done: int, quiet: bool, every: float = 3.0, programs: int = 0):
        self.total, self.done, self.start, self.quiet, self.t0 = total, done, done, quiet, time.perf_counter()
        self.excluded, self.every, self.last, self.partial = 0.0, every, time.perf_counter(), 0.0
        self.programs, self.n_compiled, self.compile_s = programs, 0, 0.0  # compiles the ETA still counts
        self.bar = None
        if not quiet and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=done, unit="rollout", unit_scale=True, desc="sweep")

    def exclude(self, seconds: float) -> None:
        """Time that is not rollouts (compiling) and must not count in the rate."""
        self.excluded += seconds

    def compiling(self, what: str) -> None:
        """A compile starts: say so (the first of a family's programs takes the longest)."""
        if self.bar is None and not self.quiet:
            left = max(self.programs - self.n_compiled, 1)
            print(f"compiling {what} ({self.n_compiled + 1} of {self.n_compiled + left} programs)", file=sys.stderr, flush=True)

    def compiled(self, seconds: float) -> None:
        self.n_compiled += 1
        self.compile_s += seconds

    def _rate(self) -> tuple[float, float]:
        dt = time.perf_counter() - self.t0 - self.excluded
        rate = (self.done + self.partial - self.start) / max(dt, 1e-9)
        eta = (self.total - self.done - self.partial) / rate if rate > 0 else math.inf
        left = max(self.programs - self.n_compiled, 0)  # programs still to compile, at the mean compile time so far
        return rate, eta + (left * self.compile_s / self.n_compiled if self.n_compiled else 0.0)

    def within(self, rows: float, chunk: int, n_chunks: int) -> None:
        """Progress inside a chunk: ``rows`` rollout-equivalents of it done so far."""
        self.partial = rows
        if self.bar is not None:
            self.bar.n = int(self.done + rows)
            self.bar.refresh()
        elif not self.quiet and time.perf_counter() - self.last >= self.every:
            rate, eta = self._rate()
            print(f"chunk {chunk + 1}/{n_chunks}: {self.done + rows:,.0f}/{self.total} rollouts, {rate:,.0f} rollouts/s, ETA {eta:.0f} s",
                  file=sys.stderr, flush=True)  # fmt: skip
            self.last = time.perf_counter()

    def update(self, n: int, chunk: int, n_chunks: int) -> None:
        self.done += n
        self.partial = 0.0
        if self.bar is not None:
            self.bar.n = self.done
            self.bar.refresh()
        elif not self.quiet:
            rate, eta = self._rate()
            print(f"chunk {chunk + 1}/{n_chunks}: {self.done}/{self.total} rollouts, {rate:,.0f} rollouts/s, ETA {eta:.0f} s", file=sys.stderr, flush=True)
            self.last = time.perf_counter()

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


def _say(msg: str, quiet: bool) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


@dataclass
class _Plan:
    draws: int  # draws per chunk
    n_chunks: int
    pad_draws: int  # draws per compiled call (the last chunk is padded to it)

    def rng(self, i: int, n_samples: int) -> tuple[int, int]:
        return i * self.draws, min((i + 1) * self.draws, n_samples)


# Every compiled call gives each device at least this many rows. XLA's CPU code for a batch of
# one row per device is scalar, and it rounds some multiply-adds differently from the vector
# code of two or more (it fuses them into FMAs in one and not the other): a row computed alone
# differed from the same row in a larger batch by an ulp. From two rows up the bits were the same
# for every size measured (2 to 256 per device), so with this floor a row's result does not
# depend on the chunk size, and a replay (replay_row) repeats it exactly.
MIN_ROWS_PER_DEVICE = 8


def _plan(sweep, draws: int, n_devices: int) -> _Plan:
    c = len(sweep.spec.controllers)
    pad_rows = -(-(draws * c) // n_devices) * n_devices  # rows padded to a multiple of the devices
    pad_draws = max(-(-pad_rows // c), MIN_ROWS_PER_DEVICE * n_devices)
    return _Plan(draws, -(-sweep.n_samples // draws), -(-pad_draws // n_devices) * n_devices)


def _bytes_per_row(sweep) -> int:
    """Disk per results row, an upper estimate: 8 bytes per column (chunks and the merged table)."""
    return 8 * (len(sweep.columns()) + 40)


class _Folder:
    """A sweep folder: the manifest, the chunks (each stamped with the sweep digest and its
    sample range in its Parquet metadata, and checked against them), the merged table."""

    def __init__(self, out: Path, sweep, quiet: bool):
        self.out, self.sweep, self.quiet = out, sweep, quiet
        self.chunks = out / "chunks"
        self.controllers = list(sweep.spec.controllers)

    def path(self, i: int) -> Path:
        return self.chunks / f"chunk-{i:05d}.parquet"

    def existing(self) -> list[Path]:
        return sorted(self.chunks.glob("chunk-*.parquet")) if self.chunks.is_dir() else []

    def set_aside(self, path: Path, why: str) -> None:
        bad = self.chunks / "rejected"
        bad.mkdir(exist_ok=True)
        dest = bad / f"{path.name}.{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}"
        os.replace(path, dest)
        _say(f"qjax: {path}: {why}; moved to {dest} and recomputed", self.quiet)

    def check(self, i: int, plan: _Plan) -> dict | None:
        """The metadata of chunk ``i`` if it is sound and belongs to this sweep, else None (a
        corrupt or foreign chunk is set aside with one line naming it)."""
        path = self.path(i)
        if not path.exists():
            return None
        try:
            meta = storage.parquet_metadata(path)
        except ValueError as e:
            self.set_aside(path, f"corrupt ({e})")
            return None
        start, stop = plan.rng(i, self.sweep.n_samples)
        expect = {"digest": self.sweep.digest, "chunk": i, "start": start, "stop": stop, "controllers": self.controllers}
        if meta is None or any(meta.get(k) != v for k, v in expect.items()):
            got = "no qjax metadata" if meta is None else ", ".join(f"{k} {meta.get(k)!r} != {v!r}" for k, v in expect.items() if meta.get(k) != v)
            self.set_aside(path, f"belongs to another sweep or chunk ({got})")
            return None
        try:
            self.read_chunk(i, plan)
        except ConfigError as e:
            self.set_aside(path, str(e).removeprefix(f"{path}: ").split("; delete it")[0])
            return None
        return meta

    def read_chunk(self, i: int, plan: _Plan) -> pd.DataFrame:
        """A chunk's rows, with its (controller, sample) pairs checked against its range and its
        data against the checksum in its metadata."""
        df = storage.read_parquet(self.path(i))
        meta = storage.parquet_metadata(self.path(i)) or {}
        if meta.get("data_sha256") != storage.frame_sha256(df):
            why = "has no data checksum" if "data_sha256" not in meta else "its data do not match the checksum in its metadata (edited or damaged)"
            raise ConfigError(f"{self.path(i)}: {why}; delete it and run again with --resume")
        start, stop = plan.rng(i, self.sweep.n_samples)
        c = len(self.controllers)
        ok = (
            len(df) == (stop - start) * c
            and np.array_equal(df["sample"].to_numpy(), np.repeat(np.arange(start, stop), c))
            and np.array_equal(df["controller"].to_numpy(dtype=object), np.tile(np.asarray(self.controllers, dtype=object), stop - start))
        )  # fmt: skip
        if not ok:
            raise ConfigError(f"{self.path(i)}: its rows are not the (controller, sample) pairs of samples {start}..{stop - 1}; delete it and run again with --resume")
        return df


def run(
    sweep: sampling.Sweep,
    out_dir: str | Path | None = None,
    resume: bool = False,
    n_devices: int | None = None,
    quiet: bool = False,
    max_chunks: int | None = None,
    shard: tuple[int, int] | None = None,
    until_half_width: float | None = None,
    until_metric: str | None = None,
    sensitivity: bool = True,
) -> SweepResult:
    """Run a sweep; with ``out_dir`` every chunk is written as it finishes.

    The folder is checked for writing and locked before anything is computed. ``resume``
    keeps every sound chunk of this sweep (and its timings) and computes the rest; a folder
    that is already complete is left alone. ``max_chunks`` stops after that many new chunks
    (what an interrupt does, for tests).

    ``shard = (I, K)``: a job-array task. It computes only the chunks ``i = I (mod K)`` into
    the shared folder, beside the other shards (a shared folder lock, and an exclusive one per
    shard); the first shard writes the manifest and fixes the chunking. The last shard to
    finish merges (it alone gets the exclusive lock once the others have released theirs);
    ``--resume`` or ``qjax report`` merge later, and name the chunks still missing.

    ``until_half_width = H``: chunks run in order, and after each one the sweep stops once
    every controller's time-uniform 95 % confidence sequence on its convergence rate
    (:func:`qjax.study.stats.confidence_sequence`) is at most H wide on each side; the sweep's
    ``n`` is then the most it may draw. Checking after every chunk is valid for this band (it
    holds for all n at once), unlike a fixed-n interval. With ``until_metric`` (a column of the
    table) the rule is on that metric's median instead: its confidence sequence
    (:func:`qjax.study.stats.median_confidence_sequence`) within +-H of the median, relative."""
    if until_metric is not None and until_metric not in SEQUENTIAL_METRICS:
        raise ConfigError(f"--metric: {until_metric!r} is not a metric the rule can follow; allowed: {', '.join(SEQUENTIAL_METRICS)}")
    if until_half_width is not None and not 0 < until_half_width < 0.5:
        raise ConfigError(f"--until-half-width: must be in (0, 0.5), got {until_half_width}")
    if until_half_width is not None and sweep.grid_axes:
        raise ConfigError(f"--until-half-width: {sweep.source} has grid axes ({', '.join(sweep.grid_axes)}); its draws are cell-major, "
                          "so a prefix of them is not a sample of the sweep")  # fmt: skip
    if until_half_width is not None and shard is not None:
        raise ConfigError("--until-half-width: cannot be combined with --shard (the stopping rule needs the chunks in order)")
    if out_dir is None:
        return _run(sweep, None, resume, n_devices, quiet, max_chunks, until=until_half_width, until_metric=until_metric)
    with storage.nothing_left_on_refusal(out_dir):  # a refusal leaves nothing behind
        return _run_in(sweep, storage.check_writable(out_dir), resume, n_devices, quiet, max_chunks, shard, until_half_width, until_metric,
                       sensitivity)  # fmt: skip


def _run_in(sweep, out, resume, n_devices, quiet, max_chunks, shard, until_half_width, until_metric, sensitivity) -> SweepResult:
    if jax.process_count() > 1:
        if resume or shard is not None:
            raise ConfigError("--resume and --shard run in one process; a multi-process run starts a fresh folder (resume it with one process)")
        if jax.process_index() > 0:  # process 0 owns the folder; the others compute the same chunks in step and keep nothing
            return _run(sweep, None, False, n_devices, True, max_chunks, until=until_half_width, until_metric=until_metric)
    if shard is not None:
        i, k = shard
        with storage.FolderLock(out, shared=True), storage.FolderLock(out, name=f".lock-shard-{i}-of-{k}"):
            res = _run(sweep, out, True, n_devices, quiet, max_chunks, shard=shard)
        try:
            with storage.FolderLock(out):
                return _run(sweep, out, True, n_devices, quiet, None, merge_only=True)
        except storage.FolderBusy:
            _say(f"qjax: shard {i}/{k} done; the last shard to finish merges {out}", quiet)
            return res
        except storage.ChunksMissing as e:
            _say(f"qjax: shard {i}/{k} done; {e}", quiet)
            return res
    with storage.FolderLock(out):
        return _run(sweep, out, resume, n_devices, quiet, max_chunks, until=until_half_width, until_metric=until_metric, sensitivity=sensitivity)


def merge(out_dir: str | Path, quiet: bool = True) -> SweepResult:
    """Merge a folder whose chunks were computed by shards (``qjax report`` calls this on a
    folder without ``results.parquet``); one line naming the missing chunks otherwise."""
    out = Path(out_dir)
    sw, _ = from_manifest(out)
    with storage.FolderLock(out):
        return _run(sw, out, True, None, quiet, None, merge_only=True)


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/K"`` with ``0 <= I < K``."""
    i, sep, k = str(text).partition("/")
    try:
        i, k = int(i), int(k)
    except ValueError:
        i = k = -1
    if not sep or k < 1 or not 0 <= i < k:
        raise ConfigError(f"--shard: expected I/K with K >= 1 and 0 <= I < K (e.g. 0/3), got {text!r}")
    return i, k


SEQUENTIAL_METRICS = ("final_position_error_m", "rms_position_error_m", "ise_position", "iae_position", "peak_tilt_deg",
                      "max_position_error_m", "final_window_rms_m", "effort")  # fmt: skip


NO_RULE = {"until_half_width": None, "metric": None}


def describe_rule(rule: dict) -> str:
    if rule.get("until_half_width") is None:
        return "no stopping rule (all n draws)"
    metric = f" --metric {rule['metric']}" if rule.get("metric") else ""
    return f"--until-half-width {rule['until_half_width']:g}{metric}"


def _run(sweep, out, resume, n_devices, quiet, max_chunks, shard=None, merge_only=False, until=None, until_metric=None,
         sensitivity: bool = True) -> SweepResult:  # fmt: skip
    t_start = time.perf_counter()
    n_devices = n_devices or len(jax.devices())
    controllers = list(sweep.spec.controllers)
    c = len(controllers)
    cfg = sweep.sim_config()
    shapes = {p: s for p, (_, s) in sweep.axes.items()}
    plan = _plan(sweep, chunk_rows(sweep, n_devices), n_devices)
    folder = _Folder(out, sweep, quiet) if out is not None else None
    rule = {"until_half_width": until, "metric": until_metric}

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
        "chunk_draws": plan.draws,
        "n_chunks": plan.n_chunks,
        "horizon_s": cfg.horizon,
        "dt": cfg.dt,
        "n_steps": cfg.n_steps,
        "dtype": sweep.run.sim.dtype,
        "axes": {p: sampling.component_names(p, s) for p, s in shapes.items()},
        "grid_axes": sweep.grid_axes,
        "discrete_axes": [p for p, (d, _) in sweep.axes.items() if isinstance(d, (sampling.Grid, sampling.Choice))],
        "heatmap_columns": sweep.heatmap_columns,
        "on_invalid": sweep.spec.on_invalid,
        "stopping_rule": rule,
        "versions": versions(),
        "devices": [str(d) for d in jax.devices()[:n_devices]],
        "platform": jax.devices()[0].platform,
        "complete": False,
    }
    if folder is not None and shard is not None:
        manifest["shards"] = shard[1]
        with storage.FolderLock(out, name=".lock-manifest", blocking=True):  # the first shard fixes the chunking
            prev = out / "manifest.json"
            if prev.exists():
                old = storage.read_manifest(prev)
                if old.get("digest") != sweep.digest:
                    raise ConfigError(f"{out}: --shard: the folder holds a different sweep (digest {old.get('digest')} != {sweep.digest})")
                plan = _plan(sweep, old["chunk_draws"], n_devices)
                manifest = old
            else:
                manifest["chunk_draws"], manifest["n_chunks"] = plan.draws, plan.n_chunks
                storage.check_space(out, sweep.n_samples * c * _bytes_per_row(sweep) * 2, f"{sweep.n_samples} draws x {c} controllers")
                folder.chunks.mkdir(parents=True, exist_ok=True)
                storage.write_json(manifest, prev)
    elif folder is not None:
        prev = out / "manifest.json"
        if prev.exists():
            old = storage.read_manifest(prev)
            if not resume:
                raise ConfigError(f"{out}: already holds a sweep; pass --resume to finish it or choose another --out")
            if old.get("digest") != sweep.digest:
                raise ConfigError(f"{out}: --resume: the folder was made from a different sweep or config (digest {old.get('digest')} != {sweep.digest})")
            if not isinstance(old.get("chunk_draws"), int) or old["chunk_draws"] < 1:
                raise ConfigError(f"{prev}: chunk_draws: corrupt (expected a positive integer, got {old.get('chunk_draws')!r})")
            plan = _plan(sweep, old["chunk_draws"], n_devices)
            if old.get("complete") and (out / "results.parquet").is_file():
                try:
                    meta = storage.parquet_metadata(out / "results.parquet") or {}
                except ValueError:
                    meta = {}
                n_done = (old.get("sequential") or {}).get("n_used", sweep.n_samples)  # a sequential sweep stopped early is complete
                if meta.get("digest") == sweep.digest and meta.get("rows") == n_done * c:
                    _say(f"qjax: {out}: already complete ({n_done * c} rows); nothing to do", quiet)
                    return SweepResult(None, old, out, _counts_of(storage.read_parquet(out / "results.parquet")))
            if old.get("stopping_rule", NO_RULE) != rule:
                was = old.get("stopping_rule", NO_RULE)
                raise ConfigError(f"{out}: --resume: the folder was started with {describe_rule(was)}, this run asks for {describe_rule(rule)}; "
                                  "resume with the same stopping rule (or choose another --out)")  # fmt: skip
            for k in ("wall_s", "compile_s"):  # kept from the runs that computed the chunks
                if k in old:
                    manifest[k + "_before"] = old[k]
        elif folder.existing():
            if not resume:
                raise ConfigError(f"{out}: already holds sweep chunks; pass --resume to finish it or choose another --out")
            draws = _draws_from_chunks(folder)
            if draws is not None:
                plan = _plan(sweep, draws, n_devices)
        manifest["chunk_draws"], manifest["n_chunks"] = plan.draws, plan.n_chunks
        storage.check_space(out, sweep.n_samples * c * _bytes_per_row(sweep) * 2, f"{sweep.n_samples} draws x {c} controllers")
        folder.chunks.mkdir(parents=True, exist_ok=True)
        storage.write_json(manifest, out / "manifest.json")

    metas: dict[int, dict] = {}
    if folder is not None:
        for i in range(plan.n_chunks):
            meta = folder.check(i, plan)
            if meta is not None:
                metas[i] = meta
    todo = [i for i in range(plan.n_chunks) if i not in metas]
    if shard is not None:
        todo = [i for i in todo if i % shard[1] == shard[0]]
    seq = {ctrl: [0, 0, []] for ctrl in controllers} if until is not None else None  # converged, ran, metric values
    if seq is not None and until_metric == "final_window_rms_m" and cfg.window_steps <= 0:
        raise ConfigError("--metric final_window_rms_m: the sweep has no final window (final_window)")
    stop_at = None
    if seq is not None:
        todo = list(range(plan.n_chunks))  # in order: the rule looks at a prefix of the draws
    if merge_only and todo:
        shown = ", ".join(str(i) for i in todo[:20]) + (" ..." if len(todo) > 20 else "")
        raise storage.ChunksMissing(f"{out}: {len(todo)} of {plan.n_chunks} chunks are missing ({shown}); run the shards that compute them, or --resume to compute them here")
    sharding = _sharding(n_devices)
    compiled: dict = {}  # family -> its AOT-compiled segment programs (static dispatch: one set each)
    compile_times: dict = {}
    compile_s = 0.0
    frames: dict[int, pd.DataFrame] = {}
    done_before = sum(int(m["stop"]) - int(m["start"]) for m in metas.values()) * c
    families = len(set(row_families(controllers, 1)))
    progress = _Progress(sweep.n_samples * c, done_before, quiet, programs=families * (2 + len(set(segments(cfg)))) if todo else 0)
    run_s, new_rollouts = 0.0, 0
    try:
        for count, i in enumerate(todo):
            if max_chunks is not None and count >= max_chunks:
                break
            if seq is not None and i in metas:  # resumed: count the chunk, do not recompute it
                if _sequential_update(seq, folder.read_chunk(i, plan), until, until_metric):
                    stop_at = i
                    break
                continue
            start, stop = plan.rng(i, sweep.n_samples)
            idx = np.arange(start, stop)
            values, cell = sampling.draw(sweep, idx)
            rejected = _validate(sweep, values, idx)
            host = params_for(sweep, values, idx, pad_to=plan.pad_draws, rejected=rejected)
            chunk_compile, chunk_run = 0.0, 0.0

            rows_before = 0.0

            def run(sub, fcfg):
                nonlocal chunk_compile, chunk_run, rows_before
                batch = jax.device_put(sub, sharding)
                cache = compiled.setdefault(fcfg.controller, {})
                compiled_before = sum(compile_times.values())
                t0 = time.perf_counter()
                rows = jax.tree.leaves(sub)[0].shape[0]

                def seg(done, total):  # progress within the chunk, in rollout-equivalents
                    progress.within((rows_before + rows * done / total) * len(idx) / plan.pad_draws, i, plan.n_chunks)

                out = rollout_segmented(batch, fcfg, on_segment=seg, compiled=_Timed(cache, compile_times, fcfg.controller, progress), sharding=sharding)
                jax.block_until_ready(out.status)
                new_compile = sum(compile_times.values()) - compiled_before
                chunk_compile += new_compile
                chunk_run += time.perf_counter() - t0 - new_compile
                rows_before += rows
                return _to_host(out)

            res = rollout_mixed(host, cfg, row_families(controllers, plan.pad_draws), run)
            compile_s += chunk_compile
            run_s += chunk_run
            n_real = len(idx) * c
            new_rollouts += n_real
            res = jax.tree.map(lambda x: np.asarray(x)[:n_real], res)
            host = jax.tree.map(lambda x: x[:n_real], host)
            frame = _frame(sweep, res, cfg, host, idx, values, cell, shapes, controllers, rejected)
            if folder is None:
                frames[i] = frame
            else:
                meta = {"digest": sweep.digest, "chunk": i, "start": start, "stop": stop, "controllers": controllers,
                        "chunk_draws": plan.draws, "run_s": chunk_run, "compile_s": chunk_compile, "n_steps": cfg.n_steps,
                        "devices": n_devices, "data_sha256": storage.frame_sha256(frame)}  # fmt: skip
                if jax.process_index() == 0:
                    storage.write_parquet(frame, folder.path(i), meta)
                metas[i] = meta
            progress.update(n_real, i, plan.n_chunks)
            if seq is not None and _sequential_update(seq, frame, until, until_metric):
                stop_at = i
                break
    finally:
        progress.close()
    n_used = plan.n_chunks if stop_at is None else stop_at + 1
    if seq is not None:
        what = (f"the 95 % confidence sequence of its median {until_metric} (the values m for which 1/2 lies in the "
                "beta-binomial confidence sequence of the rate #{x <= m}) has half-width <= H times the median") if until_metric else (
                "the 95 % confidence sequence on its convergence rate (beta-binomial mixture, Jeffreys prior) has half-width <= H")
        manifest["sequential"] = {
            "rule": f"stop after the first chunk at which, for every controller, {what}; time-uniform, so valid under checking after every chunk",
            "half_width": until, "metric": until_metric, "max_n": sweep.n_samples, "stopped": stop_at is not None,
            "n_used": plan.rng(n_used - 1, sweep.n_samples)[1] if n_used else 0,
            "controllers": {ctrl: _sequential_state(k, m, vals, until_metric) for ctrl, (k, m, vals) in seq.items()},
        }  # fmt: skip
        if stop_at is not None:
            metas = {i: mt for i, mt in metas.items() if i < n_used}
            frames = {i: f for i, f in frames.items() if i < n_used}

    if folder is None:
        complete = len(frames) == n_used
        table = pd.concat([frames[i] for i in sorted(frames)], ignore_index=True) if frames else pd.DataFrame()
        counts, total_run = _counts_of(table), run_s
    else:
        complete = len(metas) == n_used
        table, counts = None, {}
        total_run = sum(float(m.get("run_s") or 0.0) for m in metas.values())
    done_rows = sum(int(m["stop"]) - int(m["start"]) for m in metas.values()) * c if folder is not None else sum(len(f) for f in frames.values())
    manifest.update(
        complete=complete,
        wall_s=time.perf_counter() - t_start + float(manifest.get("wall_s_before") or 0.0),
        compile_s=compile_s if compile_s else float(manifest.get("compile_s_before") or 0.0),
        run_s=total_run,
        rollouts=done_rows,
        new_rollouts=new_rollouts,
        rollouts_per_s=done_rows / total_run if total_run > 0 else None,
        env_steps_per_s=done_rows * cfg.n_steps / total_run if total_run > 0 else None,
    )
    if shard is not None:  # a shard never merges inside its shared lock (see run)
        complete = False
    if folder is not None and jax.process_index() == 0 and (shard is None or not (out / "manifest.json").exists()):
        if complete:
            phases = {"chunks_s": manifest["wall_s"]}
            t0 = time.perf_counter()
            _say(f"merging {n_used} chunks into {out / 'results.parquet'}", quiet)
            counts = _merge(folder, plan, out / "results.parquet", n_used)
            manifest["chunk_sha256"] = {str(i): (storage.parquet_metadata(folder.path(i)) or {}).get("data_sha256") for i in range(n_used)}
            manifest["results_sha256"] = storage.file_sha256(out / "results.parquet")
            phases["merge_s"], t0 = time.perf_counter() - t0, time.perf_counter()
            if sweep.spec.keep_traces > 0:
                _say(f"traces: re-running the first {min(sweep.spec.keep_traces, sweep.n_samples)} draws with traces (one more compile)", quiet)
                storage.write_parquet(kept_traces(sweep, controllers), out / "traces.parquet")
                phases["traces_s"], t0 = time.perf_counter() - t0, time.perf_counter()
            if sweep.spec.sensitivity_draws > 0 and sensitivity:
                _say(f"gradient sensitivity: jax.grad through {sweep.spec.sensitivity_draws} draws per controller (compiles the gradient)", quiet)
                write_sensitivity(sweep, out)
                phases["sensitivity_s"] = time.perf_counter() - t0
            manifest["phases_s"] = phases
            manifest["wall_s"] = manifest["wall_s"] + sum(v for k, v in phases.items() if k != "chunks_s")
        storage.write_json(manifest, out / "manifest.json")
    return SweepResult(table, manifest, out, counts)


def write_sensitivity(sweep: sampling.Sweep, out: Path) -> None:
    """Gradient sensitivity of every controller (``sensitivity_draws`` first draws) into
    ``DIR/sensitivity_gradient.csv``, for the report."""
    from qjax.study import sensitivity

    frames = [sensitivity.gradient(sweep, c, sweep.spec.sensitivity_draws, sweep.spec.sensitivity_metric) for c in sweep.spec.controllers]
    df = pd.concat(frames, ignore_index=True)
    storage.write_atomic(out / "sensitivity_gradient.csv", lambda tmp: df.to_csv(tmp, index=False))


def _draws_from_chunks(folder: _Folder) -> int | None:
    """Chunk size of the chunks of this sweep found in a folder that lost its manifest."""
    for path in folder.existing():
        try:
            meta = storage.parquet_metadata(path) or {}
        except ValueError:
            continue
        if meta.get("digest") == folder.sweep.digest and isinstance(meta.get("chunk_draws"), int):
            return meta["chunk_draws"]
    return None


def _counts_of(table: pd.DataFrame) -> dict:
    return table.groupby(["controller", "status"]).size().to_dict() if len(table) else {}


def _sequential_update(seq: dict, frame: pd.DataFrame, until: float, metric: str | None = None) -> bool:
    """Add a chunk's outcomes to the running counts; True once every controller's confidence
    sequence (of its rate, or of its metric's median) is narrow enough."""
    ran = frame[frame.status != "rejected"]
    for ctrl, df in ran.groupby("controller", sort=False):
        seq[ctrl][0] += int(df["converged"].astype(bool).sum())
        seq[ctrl][1] += len(df)
        if metric is not None:
            v = df[metric].to_numpy(float)
            seq[ctrl][2].append(v[np.isfinite(v)])
    if metric is None:
        return all(m > 0 and float(stats.cs_half_width(k, m)) <= until for k, m, _ in seq.values())
    for _, _, vals in seq.values():
        x = np.concatenate(vals) if vals else np.zeros(0)
        lo, hi = stats.median_confidence_sequence(x)
        med = float(np.median(x)) if x.size else math.nan
        if not (x.size and math.isfinite(lo) and math.isfinite(hi) and (hi - lo) / 2 <= until * abs(med)):
            return False
    return True


def _sequential_state(k: int, m: int, vals: list, metric: str | None) -> dict:
    out = {"converged": k, "n": m, "interval": [float(v) for v in stats.confidence_sequence(k, m)]}
    if metric is not None:
        x = np.concatenate(vals) if vals else np.zeros(0)
        out.update(median=float(np.median(x)) if x.size else None, median_interval=list(stats.median_confidence_sequence(x)))
    return out


def _merge(folder: _Folder, plan: _Plan, path: Path, n_chunks: int | None = None) -> dict:
    """Stream the chunks, in order and checked, into ``results.parquet`` (memory: one chunk)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    counts: dict = {}
    n_chunks = plan.n_chunks if n_chunks is None else n_chunks
    rows = (plan.rng(n_chunks - 1, folder.sweep.n_samples)[1] if n_chunks else 0) * len(folder.controllers)
    meta = {b"qjax": json.dumps({"digest": folder.sweep.digest, "rows": rows}).encode()}

    def write(tmp: Path) -> None:
        writer = None
        try:
            for i in range(n_chunks):
                df = folder.read_chunk(i, plan)
                for k, v in _counts_of(df).items():
                    counts[k] = counts.get(k, 0) + v
                t = pa.Table.from_pandas(df, preserve_index=False)
                if writer is None:
                    schema = t.schema.with_metadata({**(t.schema.metadata or {}), **meta})
                    writer = pq.ParquetWriter(tmp, schema)
                writer.write_table(t.cast(writer.schema))
        finally:
            if writer is not None:
                writer.close()

    storage.write_atomic(path, write)
    return counts


def _validate(sweep, values: dict, idx: np.ndarray) -> np.ndarray:
    """Check drawn rows against the config constraints before they run: an error naming the
    sample (``on_invalid = "error"``), or the mask of the rows to reject."""
    bad, why = constraints.invalid(sweep, values, idx.size)
    if bad.any() and sweep.spec.on_invalid != "reject":
        j = int(np.flatnonzero(bad)[0])
        raise ConfigError(f"{sweep.source}: sample {int(idx[j])}: drawn values break a constraint ({why[j]}); "
                          'narrow the distributions, or set on_invalid = "resample" or "reject"')  # fmt: skip
    return bad


def _to_host(tree):
    """Fetch a (possibly multi-process) sharded result: with ``jax.distributed`` initialised,
    every process gathers the whole batch (only process 0 writes files). Single-process runs,
    the only ones tested here, take the plain ``device_get`` path."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def _frame(sweep, res, cfg, host, idx, values, cell, shapes, controllers, rejected=None) -> pd.DataFrame:
    c = len(controllers)
    df = metrics_frame(res, cfg, host)
    if rejected is not None and rejected.any():
        rows = np.repeat(rejected, c)
        df.loc[rows, df.columns != "status"] = np.nan
        df.loc[rows, "status"] = "rejected"
    cols = {
        "controller": np.tile(np.asarray(controllers, dtype=object), len(idx)),
        "sample": np.repeat(idx, c),
        "cell": np.repeat(cell, c),
    }
    for name, col in sampling.sample_columns(values, shapes).items():
        cols[name] = np.repeat(col, c)
    df.insert(1, "converged", converged_mask(sweep.spec.criterion, df.status.to_numpy(), df.get("final_window_max_m"), cfg.settle_tol))
    return pd.concat([pd.DataFrame(cols), df], axis=1)


STATUS_TEXT = {"ok": "inside settle_tol at the end", "not_settled": "ran to the end, outside it",
               "diverged": "left the diverge_position bound", "non_finite": "a NaN or inf in the state"}  # fmt: skip


def criterion_text(criterion: str, tol: float, window: float) -> str:
    """The convergence criterion in words, as the report and the console name it."""
    if criterion == "bounded":
        return f"criterion bounded: ran to the end and the largest |e_p| over the final {window:g} s <= {tol:g} m"
    return f"criterion settled: status ok (|e_p| <= {tol:g} m at the end, never diverged)"


def converged_mask(criterion: str, status, window_max, tol: float) -> np.ndarray:
    """The sweep's convergence criterion on status names: ``settled`` = ok at the end;
    ``bounded`` = ran to the end (ok or not_settled) with the final-window max |e| <= tol."""
    status = np.asarray(status, dtype=object)
    if criterion == "bounded":
        return np.isin(status, ["ok", "not_settled"]) & (np.asarray(window_max, float) <= tol)
    return status == "ok"


def kept_traces(sweep: sampling.Sweep, controllers: list[str]) -> pd.DataFrame:
    """Decimated error traces of the first ``keep_traces`` draws (re-run with traces on; the
    rollouts are the same functions of the same params, so their metrics match the table)."""
    k = min(sweep.spec.keep_traces, sweep.n_samples)
    idx = np.arange(k)
    cfg = sweep.sim_config(trace_every=sweep.spec.trace_every)
    values, _ = sampling.draw(sweep, idx)
    host = params_for(sweep, values, idx, rejected=constraints.invalid(sweep, values, k)[0])
    res = rollout_mixed(jax.tree.map(jnp.asarray, host), cfg, row_families(controllers, k))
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
    man = storage.read_manifest(path)
    try:
        spec = sampling.SweepSpec.model_validate(man["sweep"])
        run_spec = config.RunSpec.model_validate(man["run_config"])
        return sampling.Sweep(spec, run_spec, man["sweep_file"], man["sweep_text"]), man
    except KeyError as e:
        raise ConfigError(f"{path}: corrupt (no {e.args[0]!r})") from None
    except ValidationError as e:
        raise ConfigError(config.format_validation_error(e, f"{path} (corrupt)")) from None


def replay_row(sweep: sampling.Sweep, sample: int) -> dict[str, dict]:
    """The table row of draw ``sample`` for each controller, recomputed bit for bit: the same
    segmented programs, sharding and row padding as :func:`run` (see MIN_ROWS_PER_DEVICE).
    ``{controller: {summary column: value}}``."""
    controllers = list(sweep.spec.controllers)
    nd = len(jax.devices())
    pad = _plan(sweep, 1, nd).pad_draws
    host = replay_params(sweep, sample, pad_to=pad)
    sharding, cfg = _sharding(nd), sweep.sim_config()

    def run(sub, fcfg):
        return _to_host(rollout_segmented(jax.device_put(sub, sharding), fcfg, sharding=sharding))

    res = rollout_mixed(host, cfg, row_families(controllers, pad), run)
    summary = summarize(jax.tree.map(lambda x: np.asarray(x)[: len(controllers)], res), cfg)
    return {c: {k: np.asarray(v)[i] for k, v in summary.items()} for i, c in enumerate(controllers)}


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
