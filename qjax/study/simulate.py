"""``qjax run``: both controllers of one config, side by side in one batch, with traces."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from qjax import config
from qjax.config import RunSpec
from qjax.controllers import family_of
from qjax.rollout import STATUS_NAMES, rollout_mixed, summarize
from qjax.sim import analysis
from qjax.sim.params import GRAVITY
from qjax.study import storage


@dataclass
class RunOutput:
    config: dict  # resolved run config
    summary: dict  # JSON-ready
    traces: pd.DataFrame  # decimated traces, one block per controller


def _jsonable(x):
    a = np.asarray(x, dtype=float)
    if a.ndim == 0:
        v = float(a)
        return None if math.isnan(v) else v
    return [_jsonable(v) for v in a]


def trace_frame(trace, controllers) -> pd.DataFrame:
    """Long table of a batched Trace: one row per (controller, sample)."""
    t = {k: np.asarray(v) for k, v in trace._asdict().items()}
    frames = []
    for i, name in enumerate(controllers):
        cols = {"controller": name, "t": t["t"][i]}
        for key, names in (
            ("position", ("x", "y", "z")),
            ("position_d", ("x_d", "y_d", "z_d")),
            ("euler", ("phi", "theta", "psi")),
            ("euler_d", ("phi_d", "theta_d", "psi_d")),
            ("wrench", ("Z", "K", "M", "N")),
            ("rotor", ("u1", "u2", "u3", "u4")),
            ("gamma_xy", ("gamma_x_hat", "gamma_y_hat")),
            ("com", ("com_x_hat", "com_y_hat")),
        ):
            for j, n in enumerate(names):
                cols[n] = t[key][i][:, j]
        cols["gamma_z_hat"] = t["gamma_z"][i]
        cols["mass_hat"] = t["mass"][i]
        cols["position_error"] = t["position_error"][i]
        cols["yaw_error"] = t["yaw_error"][i]
        frames.append(pd.DataFrame(cols))
    return pd.concat(frames, ignore_index=True)


def simulate(spec: RunSpec) -> RunOutput:
    """Run every controller of ``spec.sim.controllers`` on the same vehicle and wind."""
    controllers = list(spec.sim.controllers)
    params = config.stack([config.to_params(spec, c) for c in controllers])
    return simulate_params(params, controllers, spec.sim_config(), spec.model_dump(mode="json"))


def simulate_params(params, controllers: list[str], cfg, config_dump: dict) -> RunOutput:
    """Run a batch of params (one row per controller name) with traces; the truth of the
    figures and the predicted steady states come from each row's own params."""
    if cfg.trace_every <= 0:
        raise ValueError("simulate needs traces: sim.trace_every must be > 0")
    params = jax.tree.map(jnp.asarray, params)
    res = rollout_mixed(params, cfg, [family_of(c) for c in controllers])
    summ = summarize(res, cfg)
    p0 = config.unstack(params, 0)
    m, force, com = float(p0.vehicle.mass), np.asarray(p0.wind.force, float), np.asarray(p0.vehicle.com, float)
    out = {
        "horizon_s": cfg.horizon,
        "config": config_dump,
        "truth": {
            "gamma_z": m * GRAVITY + force[2],
            "gamma_xy": list(force[:2]),
            "com_m": list(com),
            "wind_force_norm_xy": float(np.hypot(*force[:2])),
            "target_position": [float(x) for x in np.asarray(p0.reference.position)],
        },
        "controllers": {},
    }
    for i, name in enumerate(controllers):
        status = STATUS_NAMES[int(np.asarray(summ["status"])[i])]
        bad = status in ("diverged", "non_finite")  # what a blown-up rollout accumulated is no measurement
        row = {k: None if bad else _jsonable(np.asarray(val)[i]) for k, val in summ.items()}
        row["status"] = status
        pred = analysis.steady_state(config.unstack(params, i), cfg.plant, cfg.allocation)
        row["predicted_steady_state"] = {
            "position_error_m": _jsonable(pred["position_error"]),
            "position_error_norm_m": _jsonable(pred["position_error_norm"]),
            "yaw_error_deg": _jsonable(np.degrees(np.abs(pred["yaw_error"]))),
            "gamma_z_hat": _jsonable(pred["gamma_z_hat"]),
            "gamma_xy_hat": _jsonable(pred["gamma_xy_hat"]),
            "com_hat_m": _jsonable(pred["com_hat"]),
        }
        out["controllers"][name] = row
    return RunOutput(config_dump, out, trace_frame(res.trace, controllers))


def write(run: RunOutput, out_dir: str | Path, figures: bool = True, formats=()) -> list[Path]:
    """Write ``summary.json``, ``traces.csv`` and the figure set into ``out_dir`` (each file
    atomically; ``formats`` adds SVG or PDF copies of the figures)."""
    out_dir = storage.check_writable(out_dir)
    paths = [out_dir / "summary.json"]
    storage.write_json(run.summary, paths[0])
    if not run.traces.empty:
        paths.append(out_dir / "traces.csv")
        storage.write_atomic(paths[-1], lambda tmp: run.traces.to_csv(tmp, index=False, float_format="%.7g"))
        if figures:
            from qjax.study import figures as figs

            shown = run.traces.replace([np.inf, -np.inf], np.nan)  # a blown-up rollout ends its lines
            pngs = figs.run_figures(shown, run.summary, out_dir, formats=formats)
            paths += pngs + [f.with_suffix(f".{fmt}") for f in pngs for fmt in formats]
    return paths
