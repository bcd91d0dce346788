"""Statistical convergence report of a sweep folder: one HTML page, PNGs and CSV tables.

``build(DIR)`` reads ``DIR/results.parquet``, ``DIR/manifest.json`` (and ``DIR/traces.parquet``
when present) and writes ``DIR/report.html`` with its figures and tables beside it. Every
number on the page comes from the table: convergence rates with Wilson intervals (Clopper-
Pearson and the rule of three at zero failures), quantiles with bootstrap intervals for the
median, paired comparisons on the same draws with McNemar's exact test.
"""

from __future__ import annotations

import math
import shlex
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from qjax.errors import ConfigError  # noqa: E402
from qjax.study import rare, stats, storage  # noqa: E402
from qjax.study.figures import color_of, linestyle_of
from qjax.study.figures import save as _save_fig  # noqa: E402
from qjax.study.labels import UNITS, axis_label  # noqa: E402,F401

BASELINE_NOTE = ("non_adaptive is the same law with the horizontal wind estimate (14) and the CoM estimate (15) "
                 "switched off; it still adapts gamma_z, the altitude loop's m g estimate (12).")  # fmt: skip
LAW_NOTES = {
    "adaptive": "the paper's reduced law (11)-(15): gamma_z, gamma_xy and the CoM adapt; no feedforward",
    "non_adaptive": "the reduced law with (14) and (15) off; it still adapts gamma_z (12)",
    "adaptive_full": "the full-regressor law: mass, wind and CoM adapt; acceleration and attitude feedforward",
    "pid": "position PID (clamped integral) with acceleration feedforward over the Table II attitude PD; no CoM estimate",
    "geometric": "Lee et al. (2010) SE(3) tracking with feedforward; no integral, no CoM estimate",
    "geometric_integral": "the geometric law with a clamped integral of the position error",
}
METRIC_STATUSES = ("ok", "not_settled")  # rows whose metrics are measurements


METRIC_LABELS = {
    "ise_position": "ISE of the position [m^2 s]",
    "max_rotor_speed_sq": "peak rotor command u = thrust / b after the first second [N / b]",
}


def metric_label(col: str) -> str:
    """A results column in words with its unit (the quantile table's labels, and a few more)."""
    return QUANTILE_METRICS.get(col) or METRIC_LABELS.get(col) or col


QUANTILE_METRICS = {
    "settling_time_s": "settling time [s]",
    "final_position_error_m": "final position error [m]",
    "final_yaw_error_deg": "final yaw error [deg]",
    "rms_position_error_m": "RMS position error over the whole horizon, initial step included [m]",
    "peak_tilt_deg": "peak tilt [deg]",
    "max_rotor_speed_sq": "peak rotor command u = thrust / b after the first second [N / b]",
    "gamma_xy_error_N": "|gamma_xy_hat - wind_xy| [N]",
    "com_error_m": "|r_C_hat - r_C,xy| [m]",
    "gamma_z_error_N": "gamma_z_hat - (m g + wind_z) [N]",
}
PAIRED_METRICS = ("final_position_error_m", "ise_position", "settling_time_s", "peak_tilt_deg", "max_rotor_speed_sq")
ALPHA = 0.05  # family-wise level of the pairwise tests


_color, _ls = color_of, linestyle_of


def load(out_dir: str | Path) -> tuple[pd.DataFrame, dict, pd.DataFrame | None]:
    out = Path(out_dir)
    for f in ("results.parquet", "manifest.json"):
        if not (out / f).is_file():
            raise ConfigError(f"{out}: no {f}: not a finished sweep folder (run qjax sweep, or --resume it)")
    manifest = storage.read_manifest(out / "manifest.json")
    for key in ("controllers", "run_config", "horizon_s", "n_samples"):
        if key not in manifest:
            raise ConfigError(f"{out / 'manifest.json'}: corrupt (no {key!r})")
    table = storage.read_parquet(out / "results.parquet")
    want = manifest.get("results_sha256")
    if want is not None and storage.file_sha256(out / "results.parquet") != want:
        raise ConfigError(f"{out / 'results.parquet'}: does not match the checksum in manifest.json (edited or damaged); delete it and run "
                          "the same qjax sweep with --resume to merge it again from the chunks")  # fmt: skip
    missing = {"controller", "sample", "status"} - set(table.columns)
    if missing:
        raise ConfigError(f"{out / 'results.parquet'}: not a sweep table (no column {sorted(missing)[0]!r})")
    traces = storage.read_parquet(out / "traces.parquet") if (out / "traces.parquet").is_file() else None
    return table, manifest, traces


def converged(df: pd.DataFrame) -> pd.Series:
    """Did each rollout converge, by the sweep's criterion (the ``converged`` column:
    ``settled`` = inside the tolerance at the end and never diverged; ``bounded`` = final-window
    max |e| inside the tolerance). Tables from before the column existed: ``status == ok``."""
    return df["converged"].astype(bool) if "converged" in df else df.status == "ok"


def _settling(df):
    return df["settling_time_s"].fillna(np.inf).to_numpy()


def convergence(table: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for ctrl, df_all in table.groupby("controller", sort=False):
        df = df_all[df_all.status != "rejected"]  # rejected draws never ran (on_invalid = "reject")
        n = len(df)
        k = int(converged(df).sum())
        lo, hi = stats.wilson(k, n)
        cp_lo, cp_hi = stats.clopper_pearson(k, n)
        row = {"controller": ctrl, "n": n, "converged": k, "rate": k / n if n else math.nan, "wilson_low": lo, "wilson_high": hi,
               "clopper_pearson_low": cp_lo, "clopper_pearson_high": cp_hi, "half_width": (hi - lo) / 2,
               "failure_upper_rule_of_three": stats.rule_of_three(n) if k == n and n else math.nan}  # fmt: skip
        for status in ("ok", "not_settled", "diverged", "non_finite"):
            row[f"n_{status}"] = int((df.status == status).sum())
        row["n_rejected"] = int(len(df_all) - n)
        rows.append(row)
    return pd.DataFrame(rows)


def quantiles(table: pd.DataFrame, seed: int = 0) -> pd.DataFrame:
    rows = []
    for ctrl, df in table.groupby("controller", sort=False):
        df = df[df.status.isin(METRIC_STATUSES)]  # diverged, non-finite and rejected rows have no metrics
        for col, label in QUANTILE_METRICS.items():
            if col not in df:
                continue
            x = _settling(df) if col == "settling_time_s" else df[col].to_numpy(float)
            if col == "gamma_z_error_N":
                x = np.abs(x)
            x = x[~np.isnan(x)]
            if x.size == 0:
                continue
            lo, hi, method = stats.median_ci(x, seed=seed)
            q = np.quantile(x, [0.5, 0.9, 0.99]) if np.isfinite(x).all() else np.array([np.quantile(x, p, method="inverted_cdf") for p in (0.5, 0.9, 0.99)])
            rows.append({"controller": ctrl, "metric": col, "label": label, "n": int(x.size), "median": q[0], "median_ci_low": lo,
                         "median_ci_high": hi, "ci_method": method, "p90": q[1], "p99": q[2], "max": float(np.max(x))})  # fmt: skip
    return pd.DataFrame(rows)


def _paired_outcomes(da: pd.DataFrame, db: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Convergence of ``a`` and ``b`` on the draws where both ran (rejected draws never did),
    aligned by sample: the input of McNemar's test."""
    ran = ((da.status != "rejected") & (db.status != "rejected")).to_numpy()
    return converged(da).to_numpy()[ran], converged(db).to_numpy()[ran]


def paired(table: pd.DataFrame, a: str, b: str, seed: int = 0) -> tuple[pd.DataFrame, dict]:
    """Paired differences ``a - b`` on the same draws and McNemar's test on convergence.

    Each row uses one population, named in its ``population`` column: complete pairs (both
    rollouts have metrics: neither diverged, went non-finite or was rejected), and for the
    settling time the pairs where both settled. The median difference, its CI and the fraction
    where ``a`` is lower are all computed on that population; ``dropped`` counts the rest."""
    da = table[table.controller == a].set_index("sample")
    db = table[table.controller == b].set_index("sample").loc[da.index]
    measured = (da.status.isin(METRIC_STATUSES) & db.status.isin(METRIC_STATUSES)).to_numpy()
    settled = ((da.status == "ok") & (db.status == "ok")).to_numpy()
    rows = []
    for col in PAIRED_METRICS:
        if col not in da:
            continue
        xa, xb = da[col].to_numpy(float), db[col].to_numpy(float)
        pop, name = (settled, "both settled") if col == "settling_time_s" else (measured, "complete pairs")
        use = pop & np.isfinite(xa) & np.isfinite(xb)
        d = xa[use] - xb[use]
        lo, hi, _ = stats.median_ci(d, seed=seed) if d.size else (math.nan, math.nan, "")
        rows.append({"metric": col, "population": name, "pairs": int(use.sum()), "dropped": int(len(xa) - use.sum()),
                     "median_difference": float(np.median(d)) if d.size else math.nan, "ci_low": lo, "ci_high": hi,
                     f"fraction_{a}_lower": float(np.mean(xa[use] < xb[use])) if d.size else math.nan})  # fmt: skip
    ca, cb = _paired_outcomes(da, db)
    b_only_a, c_only_b = int((ca & ~cb).sum()), int((~ca & cb).sum())
    test = {"a": a, "b": b, "pairs": int(ca.size), "both": int((ca & cb).sum()), "neither": int((~ca & ~cb).sum()), "only_a": b_only_a,
            "only_b": c_only_b, "p_value": stats.mcnemar_exact(b_only_a, c_only_b),
            "log10_p": stats.mcnemar_log10(b_only_a, c_only_b)}  # fmt: skip
    return pd.DataFrame(rows), test


def pairwise(table: pd.DataFrame, ctrls: list[str]) -> pd.DataFrame:
    """McNemar's exact test on convergence for every pair of controllers (same draws), with
    Holm's correction over the k (k - 1) / 2 tests."""
    rows = []
    for i, a in enumerate(ctrls):
        for b in ctrls[i + 1 :]:
            da = table[table.controller == a].set_index("sample")
            ca, cb = _paired_outcomes(da, table[table.controller == b].set_index("sample").loc[da.index])
            only_a, only_b = int((ca & ~cb).sum()), int((~ca & cb).sum())
            rows.append({"a": a, "b": b, "pairs": int(ca.size), "rate_a": float(ca.mean()) if ca.size else math.nan,
                         "rate_b": float(cb.mean()) if cb.size else math.nan, "only_a": only_a, "only_b": only_b,
                         "log10_p": stats.mcnemar_log10(only_a, only_b)})  # fmt: skip
    df = pd.DataFrame(rows, columns=["a", "b", "pairs", "rate_a", "rate_b", "only_a", "only_b", "log10_p"])
    if len(df):
        df["p"] = 10.0 ** df.log10_p
        df["log10_p_holm"] = stats.holm_log10(df.log10_p.to_numpy())
        df["p_holm"] = 10.0 ** df.log10_p_holm
        df["significant"] = df.log10_p_holm < math.log10(ALPHA)
    return df


def ranking(table: pd.DataFrame, conv: pd.DataFrame, pw: pd.DataFrame) -> pd.DataFrame:
    """Controllers ranked by convergence rate (ties: lower median ISE first). ``tied_with``
    names the controllers whose difference from this one is *not* significant (Holm-corrected
    McNemar, family-wise alpha = 0.05); ``group`` numbers the ranks a significant difference
    separates (a new group starts below a controller only when it differs significantly from
    every controller of the group above)."""
    ise = table[table.status.isin(METRIC_STATUSES)].groupby("controller").ise_position.median()
    df = conv[["controller", "n", "converged", "rate", "wilson_low", "wilson_high"]].copy()
    df["median_ise"] = df.controller.map(ise)
    df = df.sort_values(["rate", "median_ise"], ascending=[False, True], kind="stable").reset_index(drop=True)
    df.insert(0, "rank", np.arange(1, len(df) + 1))
    sig = {}
    for r in pw.itertuples():
        sig[(r.a, r.b)] = sig[(r.b, r.a)] = bool(r.significant)
    tied, groups, group, members = [], [], 1, []
    for c in df.controller:
        tied.append(", ".join(o for o in df.controller if o != c and not sig.get((c, o), False)))
        if members and all(sig.get((c, o), False) for o in members):
            group, members = group + 1, []
        members.append(c)
        groups.append(group)
    df["tied_with"] = tied
    df["group"] = groups
    return df


def versus_reference(table: pd.DataFrame, ctrls: list[str], ref: str, seed: int = 0) -> tuple[pd.DataFrame, list[dict]]:
    """Paired differences ``controller - ref`` (with CIs) for every other controller."""
    frames, tests = [], []
    for c in ctrls:
        if c == ref:
            continue
        df, test = paired(table, c, ref, seed=seed)
        df = df.rename(columns={f"fraction_{c}_lower": "fraction_lower"})
        df.insert(0, "controller", c)
        frames.append(df)
        tests.append(test)
    return (pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()), tests


def sensitivity_draws_note(grad, manifest: dict) -> str:
    """Which draws the gradient sensitivity went through, in words: the first ``sensitivity_draws``
    (or all, where the sweep has fewer), less those its constraints rejected."""
    asked = manifest.get("sweep", {}).get("sensitivity_draws", 0)
    first = min(asked, int(manifest.get("n_samples", asked)))
    note = f"the sweep's first {first} draws per controller" + (f" (sensitivity_draws = {asked}; the sweep has {first})" if first < asked else "")
    kept = int(grad["draws"].min()) if isinstance(grad, pd.DataFrame) and "draws" in grad and len(grad) else first
    return note + (f", less the {first - kept} its constraints rejected" if kept < first else "")


def sensitivity_flat_note(grad) -> str:
    """Why a parameter has no gradient (``-``): the flight's derivative in it is zero by
    construction (:func:`qjax.rollout.flat_in`), which is no measured zero."""
    from qjax.rollout import FLAT_WHY

    flat = sorted(set(grad.parameter[grad.mean_abs_gradient.isna()])) if isinstance(grad, pd.DataFrame) and len(grad) else []
    return f"No gradient (-) for {', '.join(flat)}: {FLAT_WHY}, not a measured zero; Spearman's row below ranks it." if flat else ""


def sensitivity_tables(table: pd.DataFrame, manifest: dict, out: Path) -> dict:
    """The sensitivity ranking of a sweep (see :mod:`qjax.study.sensitivity`): Spearman's rank
    correlation always, between-level tests for discrete axes, Sobol' indices for a Saltelli
    design, and the gradient sensitivity that ``qjax sweep`` wrote when asked."""
    from qjax.study import sensitivity
    from qjax.study.objectives import METRICS

    sw_spec = manifest.get("sweep", {})
    metric = sw_spec.get("sensitivity_metric", "ise")
    col = METRICS.get(metric, "ise_position")
    if col not in table:
        col = "ise_position"
    axes = manifest.get("axes", {})
    disc = manifest.get("discrete_axes", manifest.get("grid_axes", []))
    cont_cols = [c for p, names in axes.items() if p not in disc for c in names if c in table and table[c].nunique() > 1]
    disc_cols = []
    for p in disc:
        names = axes.get(p, [])
        pick = f"{p}.norm" if f"{p}.norm" in table and table[f"{p}.norm"].nunique() > 1 else next((c for c in names if c in table and table[c].nunique() > 1), None)
        if pick:
            disc_cols.append(pick)
    use = table[table.status.isin(METRIC_STATUSES)]
    try:
        from qjax.study import sweep as sweep_mod

        polar = sensitivity.polar_axes(sweep_mod.from_manifest(out)[0].axes)
    except ConfigError:  # a folder whose manifest cannot rebuild the sweep (e.g. tune's comparison): components as stored
        polar = {}
    if polar:  # rank what was drawn: magnitude and direction, not the x, y components
        use = pd.concat([use, sensitivity.drawn_coordinates(use, polar)], axis=1)
        cont_cols = [c for c in cont_cols if not c.startswith(tuple(f"{p}." for p in polar))]
        cont_cols += [c for p, k in polar.items() for c in sensitivity.coordinate_names(p, k)]
    out_tables = {"metric": col, "spearman": sensitivity.spearman(use, cont_cols, col), "levels": sensitivity.between_levels(use, disc_cols, col)}
    if sw_spec.get("sampling") == "saltelli":
        from qjax.study import sweep as sweep_mod

        sw, _ = sweep_mod.from_manifest(out)
        frames = []
        for ctrl, df in table.groupby("controller", sort=False):
            y = df.sort_values("sample")[col].to_numpy(float)
            finite = np.isfinite(y)
            y = np.where(finite, y, np.nanmax(y[finite]) if finite.any() else 0.0)  # no metric (diverged): the worst seen
            s = sensitivity.sobol_indices(sw.axes, y, seed=manifest.get("seed", 0))
            s.insert(0, "controller", ctrl)
            s["filled"] = int((~finite).sum())
            frames.append(s)
        out_tables["sobol"] = pd.concat(frames, ignore_index=True)
    if (out / "sensitivity_gradient.csv").is_file():
        out_tables["gradient"] = pd.read_csv(out / "sensitivity_gradient.csv")
    return out_tables


def worst(table: pd.DataFrame, manifest: dict, out_dir: Path, k: int = 10) -> pd.DataFrame:
    """The ``k`` worst rollouts of *each* controller, ranked within it (``rank`` 1 = worst):
    non-finite, then diverged, then unsettled, then settled; within a status by final error."""
    order = {"non_finite": 0, "diverged": 1, "not_settled": 2, "ok": 3}
    ran = table[table.status != "rejected"]
    t = ran.assign(_o=ran.status.map(order)).sort_values(["_o", "final_position_error_m"], ascending=[True, False], kind="stable")
    params = [c for cols in manifest.get("axes", {}).values() for c in cols]
    cols = ["controller", "sample", "status", "final_position_error_m", "settling_time_s", *[p for p in params if p in t]]
    ctrls = list(dict.fromkeys(table.controller))
    w = t.groupby("controller", sort=False).head(k)[cols]
    w = w.assign(_c=w.controller.map({c: i for i, c in enumerate(ctrls)})).sort_values("_c", kind="stable").drop(columns="_c").reset_index(drop=True)
    w.insert(1, "rank", w.groupby("controller", sort=False).cumcount() + 1)
    same = [p for p in params if p in w and w[p].nunique(dropna=False) <= 1]  # e.g. a z component the axis never draws
    w = w.drop(columns=same)
    w["replay"] = [f"qjax replay {shlex.quote(str(out_dir))} --sample {s} --controller {c}" for s, c in zip(w["sample"], w.controller)]
    return w


def worst_labels(columns) -> dict[str, str]:
    """Short headers with units for the worst-rollouts table."""
    short = {"final_position_error_m": "final |e_p| [m]", "settling_time_s": "settling [s]"}
    return {c: short.get(c) or axis_label(c).replace("wind.", "").replace("vehicle.", "").replace("turbulence.", "turb. ") for c in columns}


# ----------------------------------------------------------------------------- figures


_FORMATS: tuple[str, ...] = ()  # vector copies of the figures, set by build()


def _save(fig, path: Path) -> str:
    return _save_fig(fig, path, _FORMATS).name


def fig_ecdf(table, path, horizon):
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, (ctrl, df) in enumerate(table.groupby("controller", sort=False)):
        x = np.sort(_settling(df))
        y = np.arange(1, x.size + 1) / x.size
        fin = np.isfinite(x)
        xs, ys = np.concatenate([[0], x[fin], [horizon]]), np.concatenate([[0], y[fin], [y[fin][-1] if fin.any() else 0]])
        line = ax.step(xs, ys, where="post", color=_color(ctrl, i), ls=_ls(ctrl, i), lw=1.8,
                       label=f"{ctrl} ({fin.mean():.1%} settled, n = {x.size})")[0]  # fmt: skip
        # a curve that stays near 0 would hide under the axis: mark where it ends
        ax.plot([horizon], [ys[-1]], marker=">", ms=9, color=line.get_color(), clip_on=False)
        if fin.mean() < 0.05:
            ax.annotate(f"{ctrl}: {fin.sum()} of {x.size} settled", (horizon, ys[-1]), xytext=(-8, 12), textcoords="offset points",
                        ha="right", fontsize=8, color=line.get_color())  # fmt: skip
    ax.set(xlabel="settling time [s] (last exit from the tolerance)", ylabel="fraction of rollouts settled",
           title="ECDF of settling time (never-settled rollouts keep the curve below 1)", xlim=(0, horizon), ylim=(-0.02, 1.02))  # fmt: skip
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(0.0, -0.16), ncol=2, fontsize=9, frameon=False)  # below the axes: it covers no curve
    return _save(fig, path)


def requirement_names(table) -> list[str]:
    return [c.removeprefix("req.") for c in table.columns if c.startswith("req.") and not c.endswith(".smooth")]


def requirement_table(table) -> pd.DataFrame:
    """Per requirement and law: the violations k of n (a rollout that did not run to the end
    violates), the rate with its Wilson 95 % interval, and the median robustness."""
    rows = []
    ran = table.status.isin(["ok", "not_settled"])
    for name in requirement_names(table):
        holds = ran & (table[f"req.{name}"] > 0)
        for ctrl, idx in table.groupby("controller", sort=False).groups.items():
            n, k = len(idx), int((~holds.loc[idx]).sum())
            lo, hi = stats.wilson(k, n)
            rows.append({"requirement": name, "controller": ctrl, "n": n, "violations": k, "rate": k / n if n else math.nan,
                         "ci_low": lo, "ci_high": hi, "median_robustness": float(table.loc[idx, f"req.{name}"].median())})  # fmt: skip
    return pd.DataFrame(rows)


def fig_requirements(table, path):
    """ECDF of each requirement's robustness per law, with the violation line at 0."""
    names = requirement_names(table)
    if not names:
        return None
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 3.8), squeeze=False)
    for ax, name in zip(axes[0], names):
        for i, (ctrl, df) in enumerate(table.groupby("controller", sort=False)):
            x = np.sort(df[f"req.{name}"].to_numpy(float))
            x = x[np.isfinite(x)]
            y = np.arange(1, x.size + 1) / max(len(df), 1)
            ax.step(np.concatenate([x[:1], x]), np.concatenate([[0.0], y]), where="post", color=_color(ctrl, i), ls=_ls(ctrl, i), lw=1.6, label=ctrl)
        ax.axvline(0.0, color="k", lw=1, ls=":", label="violation line (robustness 0)")
        ax.set(xlabel=f"robustness of {name}", ylabel="fraction of rollouts", title=f"{name}: ECDF of robustness", ylim=(-0.02, 1.02))
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    return _save(fig, path)


def fig_hist(table, path):
    fig, ax = plt.subplots(figsize=(7, 4))
    x_all = table.final_position_error_m.to_numpy(float)
    x_all = x_all[np.isfinite(x_all) & (x_all > 0)]
    lo, hi = (x_all.min(), x_all.max()) if x_all.size else (1e-6, 1.0)
    bins = np.logspace(np.log10(lo), np.log10(max(hi, lo * 10)), 50)
    for i, (ctrl, df) in enumerate(table.groupby("controller", sort=False)):
        x = df.final_position_error_m.to_numpy(float)
        ax.hist(x[np.isfinite(x) & (x > 0)], bins=bins, histtype="step", lw=1.8, color=_color(ctrl, i), ls=_ls(ctrl, i), label=ctrl)
    ax.set_xscale("log")
    ax.set(xlabel="final position error |p_d - p| [m] (log scale)", ylabel="rollouts", title="Final position error")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)


def fig_traces(traces, path, tol):
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, (ctrl, df) in enumerate(traces.groupby("controller", sort=False)):
        piv = df.pivot_table(index="t", columns="sample", values="position_error")
        t, v = piv.index.to_numpy(), piv.to_numpy()
        ax.fill_between(t, np.quantile(v, 0.05, axis=1), np.quantile(v, 0.95, axis=1), color=_color(ctrl, i), alpha=0.2)
        ax.plot(t, np.median(v, axis=1), color=_color(ctrl, i), ls=_ls(ctrl, i), lw=1.8, label=f"{ctrl}: median, 5-95 % band ({v.shape[1]} rollouts)")
    ax.axhline(tol, color="gray", ls=":", label=f"tolerance {tol:g} m")
    ax.set_yscale("log")
    ax.set(xlabel="time [s]", ylabel="|p_d - p| [m] (log scale)", title="Position-error norm of the kept rollouts")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def _bins(x, n_bins=6):
    """Bins of a heat-map axis: the distinct values when there are few, else round edges
    (matplotlib's "nice" tick values) that cover the data."""
    from matplotlib.ticker import MaxNLocator

    u = np.unique(x)
    if u.size <= 10:
        return u, np.searchsorted(u, x), [f"{v:.3g}" for v in u]
    edges = MaxNLocator(nbins=n_bins, steps=[1, 2, 2.5, 5, 10]).tick_values(x.min(), x.max())
    edges = edges[(np.searchsorted(edges, x.min(), side="right") - 1).clip(0) : np.searchsorted(edges, x.max(), side="left") + 1]
    nb = len(edges) - 1
    idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, nb - 1)
    return edges, idx, [f"{edges[i]:.4g}-{edges[i + 1]:.4g}" for i in range(nb)]


def heat_axes(table: pd.DataFrame, manifest: dict) -> list[str]:
    if manifest.get("heatmap_columns"):
        return [c for c in manifest["heatmap_columns"] if c in table] if all(c in table for c in manifest["heatmap_columns"]) else _varying(table, manifest)[:2]
    chosen = manifest.get("sweep", {}).get("heatmap")
    cols = []
    if chosen:
        for c in chosen:
            cands = [c, f"{c}.norm", c.replace("gains.", "controller.gains.", 1), f"{c.replace('gains.', 'controller.gains.', 1)}.norm"]
            hit = next((x for x in cands if x in table), None)
            if hit is None:
                raise ConfigError(f"heatmap: {c!r} is not a column of the results; allowed: {', '.join(_varying(table, manifest))}")
            cols.append(hit)
        return cols
    return _varying(table, manifest)[:2]


def _varying(table, manifest):
    cols = []
    for path, names in manifest.get("axes", {}).items():
        pick = f"{path}.norm" if f"{path}.norm" in table else names[0]
        if pick in table and table[pick].nunique() > 1:
            cols.append(pick)
    return cols


def fig_heatmap(table, path, axes, horizon: float):
    """Per controller: convergence rate and median settling time over two swept columns (the
    same bins for every controller). A cell whose median is "never" (at least half its rollouts
    did not settle) is drawn hatched gray and says so; the colour bar spans 0 to the horizon for every controller (a
    narrow range of medians is not stretched over the whole scale), and says the cells' range."""
    ctrls = list(dict.fromkeys(table.controller))
    table = table[table.status != "rejected"]
    if table.empty:  # every draw rejected: no cell to colour
        return None
    fig, ax = plt.subplots(len(ctrls), 2, figsize=(11, 4 * len(ctrls)), squeeze=False)
    xa, ya = axes
    xe, _, xl = _bins(table[xa].to_numpy(float))
    ye, _, yl = _bins(table[ya].to_numpy(float))

    def index(edges, labels, x):
        if len(edges) == len(labels):  # distinct values
            return np.searchsorted(edges, x)
        return np.clip(np.searchsorted(edges, x, side="right") - 1, 0, len(labels) - 1)

    for r, ctrl in enumerate(ctrls):
        df = table[table.controller == ctrl]
        ix, iy = index(xe, xl, df[xa].to_numpy(float)), index(ye, yl, df[ya].to_numpy(float))
        rate = np.full((len(yl), len(xl)), np.nan)
        med = np.full_like(rate, np.nan)
        cnt = np.zeros_like(rate, dtype=int)
        conv = converged(df).to_numpy()
        st = _settling(df)
        for i in range(len(yl)):
            for j in range(len(xl)):
                sel = (iy == i) & (ix == j)
                cnt[i, j] = sel.sum()
                if sel.any():
                    rate[i, j] = conv[sel].mean()
                    med[i, j] = np.quantile(st[sel], 0.5, method="inverted_cdf")
        never = np.isinf(med)
        for c in (0, 1):
            a = ax[r, c]
            if c == 0:
                im = a.imshow(rate, origin="lower", cmap="RdYlGn", vmin=0, vmax=1, aspect="auto")
                fig.colorbar(im, ax=a, label="convergence rate")
                title = "convergence rate"
            else:
                title = "median settling time [s]"
                a.imshow(np.where(never, 1.0, np.nan), origin="lower", cmap="Greys", vmin=0, vmax=2.5, aspect="auto")
                if np.isfinite(med).any():
                    fin = med[np.isfinite(med)]
                    im = a.imshow(np.where(np.isfinite(med), med, np.nan), origin="lower", cmap="viridis", aspect="auto", vmin=0.0, vmax=horizon)
                    fig.colorbar(im, ax=a, label=f"median settling time [s]: scale 0 to {horizon:g} s (the horizon);\ncells {fin.min():.2f} to {fin.max():.2f} s")
                else:
                    title = "median settling: never (every cell)"
                for i, j in zip(*np.nonzero(never)):
                    a.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, hatch="//", edgecolor="0.45", lw=0))
            for i in range(len(yl)):
                for j in range(len(xl)):
                    if c == 0:
                        k = int(round(rate[i, j] * cnt[i, j])) if cnt[i, j] else 0
                        lo, hi = stats.wilson(k, int(cnt[i, j])) if cnt[i, j] else (math.nan, math.nan)
                        v = "" if np.isnan(rate[i, j]) else f"\n{k}/{cnt[i, j]}\n[{lo:.2f}, {hi:.2f}]"
                    else:
                        v = "\nnever settled" if never[i, j] else "" if np.isnan(med[i, j]) else f"\n{med[i, j]:.2f} s"
                    a.text(j, i, v.lstrip("\n") if c == 0 else f"n={cnt[i, j]}{v}", ha="center", va="center", fontsize=7)
            a.set_xticks(range(len(xl)), xl, rotation=30, fontsize=7)
            a.set_yticks(range(len(yl)), yl, fontsize=7)
            a.set(xlabel=axis_label(xa), ylabel=axis_label(ya), title=f"{ctrl}: {title}")
    return _save(fig, path)


def fig_estimates(table, path):
    pairs = [("wind.force.x", "gamma_x_hat", "gamma_x [N]"), ("wind.force.y", "gamma_y_hat", "gamma_y [N]"),
             ("vehicle.com.x", "com_x_hat_m", "r_C,x [m]"), ("vehicle.com.y", "com_y_hat_m", "r_C,y [m]")]  # fmt: skip
    pairs = [p for p in pairs if p[0] in table and table[p[0]].nunique() > 1]
    if not pairs:
        return None
    fig, ax = plt.subplots(1, len(pairs), figsize=(4 * len(pairs), 4), squeeze=False)
    for a, (true, est, label) in zip(ax[0], pairs):
        for i, (ctrl, df) in enumerate(table.groupby("controller", sort=False)):
            a.scatter(df[true], df[est], s=4, alpha=0.4, color=_color(ctrl, i), marker="os^vDP"[i % 6], label=ctrl)
        lim = [table[true].min(), table[true].max()]
        a.plot(lim, lim, color="gray", lw=1, label="estimate = truth")
        a.set(xlabel=f"true {label}", ylabel=f"final estimate of {label}", title=f"Estimated vs true {label.split(' ')[0]}")
        a.grid(alpha=0.3)
        a.legend(fontsize=7, markerscale=3)
    return _save(fig, path)


def fig_estimate_convergence(table, manifest, path):
    """The running convergence rate against the number of draws, per controller, with its
    time-uniform 95 % confidence sequence (valid at every n at once: the band a sequential
    stop uses) and, dashed, the fixed-n Wilson interval (valid only at one n chosen in advance)."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for i, (ctrl, df) in enumerate(table[table.status != "rejected"].groupby("controller", sort=False)):
        conv = converged(df.sort_values("sample")).to_numpy(float)
        n = np.arange(1, conv.size + 1)
        k = np.cumsum(conv)
        pick = np.unique(np.geomspace(1, conv.size, min(400, conv.size)).astype(int)) - 1
        lo, hi = stats.confidence_sequence(k[pick], n[pick])
        col, ls = _color(ctrl, i), _ls(ctrl, i)
        ax.fill_between(n[pick], lo, hi, color=col, alpha=0.15)
        ax.plot(n[pick], k[pick] / n[pick], color=col, ls=ls, lw=1.6, label=f"{ctrl}: running rate, 95 % confidence sequence")
        w = np.array([stats.wilson(int(kk), int(nn)) for kk, nn in zip(k[pick], n[pick])])
        ax.plot(n[pick], w[:, 0], color=col, lw=0.8, ls=(0, (2, 2)), alpha=0.8)
        ax.plot(n[pick], w[:, 1], color=col, lw=0.8, ls=(0, (2, 2)), alpha=0.8, label=f"{ctrl}: fixed-n Wilson 95 % (not valid for peeking)")
    seq = manifest.get("sequential")
    if seq and seq.get("stopped"):
        ax.axvline(seq["n_used"], color="gray", ls=":", label=f"stopped at n = {seq['n_used']} (half-width <= {seq['half_width']:g})")
    ax.set_xscale("log")
    ax.set(xlabel="draws n (log scale)", ylabel="convergence rate", ylim=(-0.02, 1.02), title="Convergence of the estimate")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:  # no draw ran (every one rejected): no line to name
        ax.legend(fontsize=7)
    return _save(fig, path)


def fig_grid(table, manifest, path, shown=()):
    """Convergence and speed over the grid axes (one axis: curves; two or more: the heat map of
    the first two, unless the page's heat map already shows those two)."""
    grid = manifest.get("grid_axes") or []
    if not grid:
        return None
    cols = [manifest["axes"][g][0] for g in grid]
    if len(cols) >= 2 and set(cols[:2]) == set(shown):
        return None
    ctrls = list(dict.fromkeys(table.controller))
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    if len(cols) == 1:
        for i, ctrl in enumerate(ctrls):
            g = table[table.controller == ctrl].groupby(cols[0])
            x = np.array(list(g.groups))
            rate = g.apply(lambda d: converged(d).mean(), include_groups=False).to_numpy()
            ci = np.array([stats.wilson(int(converged(d).sum()), len(d)) for _, d in g])
            yerr = np.clip([rate - ci[:, 0], ci[:, 1] - rate], 0, None)
            ax[0].errorbar(x, rate, yerr=yerr, marker="o", capsize=3, color=_color(ctrl, i), ls=_ls(ctrl, i), label=ctrl)
            ax[1].plot(x, g.apply(lambda d: np.median(_settling(d)), include_groups=False), marker="o", color=_color(ctrl, i), ls=_ls(ctrl, i), label=ctrl)
        ax[0].set(xlabel=cols[0], ylabel="convergence rate (95 % Wilson)", title="Convergence over the grid")
        ax[1].set(xlabel=cols[0], ylabel="median settling time [s]", title="Speed over the grid")
        for a in ax:
            a.grid(alpha=0.3)
            a.legend()
        return _save(fig, path)
    plt.close(fig)
    return fig_heatmap(table[table.controller == ctrls[0]], path, cols[:2], manifest["horizon_s"])


# ----------------------------------------------------------------------------- page


def ensure_sensitivity(out: Path, manifest: dict) -> None:
    """The gradient sensitivity a sweep asks for (``sensitivity_draws``) but ``--no-report``
    left out: computed now, with a line saying so (it compiles a gradient: it takes a while)."""
    import sys

    draws = manifest.get("sweep", {}).get("sensitivity_draws", 0)
    if not draws or (out / "sensitivity_gradient.csv").is_file() or "sweep_text" not in manifest:
        return
    from qjax.study import sensitivity
    from qjax.study import sweep as sweep_mod

    sw, _ = sweep_mod.from_manifest(out)
    print(f"gradient sensitivity: the exact derivative through {min(draws, sw.n_samples)} draws per controller (compiles it)", file=sys.stderr, flush=True)
    seconds = sensitivity.write(sw, out)
    manifest["phases_s"] = {**manifest.get("phases_s", {}), "sensitivity_s": seconds}
    manifest["wall_s"] = float(manifest.get("wall_s") or 0.0) + seconds
    storage.write_json(manifest, out / "manifest.json")


def build(out_dir: str | Path, k_worst: int = 10, formats: tuple[str, ...] = ()) -> Path:
    """Write ``report.html`` (and its PNGs and CSVs) into a finished sweep folder; ``formats``
    (``"svg"``, ``"pdf"``) adds vector copies of the figures."""

    global _FORMATS
    _FORMATS = tuple(formats)
    out = storage.check_writable(out_dir, "report folder")
    table, manifest, traces = load(out)
    ensure_sensitivity(out, manifest)
    tol = manifest["run_config"]["sim"]["settle_tol"]
    conv = convergence(table)
    quant = quantiles(table, seed=manifest.get("seed", 0))
    ctrls = list(dict.fromkeys(table.controller))
    ref = manifest.get("sweep", {}).get("reference_controller") or ctrls[0]
    ref = ref if ref in ctrls else ctrls[0]
    pair_df, tests, pw, rank_df = None, [], None, None
    if len(ctrls) >= 2:
        pair_df, tests = versus_reference(table, ctrls, ref, seed=manifest.get("seed", 0))
        pw = pairwise(table, ctrls)
        rank_df = ranking(table, conv, pw)
    worst_df = worst(table, manifest, out, k_worst)

    figs = {"ecdf": fig_ecdf(table, out / "ecdf_settling.png", manifest["horizon_s"]), "hist": fig_hist(table, out / "hist_final_error.png")}
    if traces is not None and len(traces):
        figs["traces"] = fig_traces(traces, out / "traces_band.png", tol)
    axes = heat_axes(table, manifest)
    if len(axes) == 2:
        figs["heatmap"] = fig_heatmap(table, out / "heatmap.png", axes, manifest["horizon_s"])
    figs["estimates"] = fig_estimates(table, out / "estimates.png")
    figs["grid"] = fig_grid(table, manifest, out / "grid.png", shown=axes if len(axes) == 2 else ())
    figs["estimate"] = fig_estimate_convergence(table, manifest, out / "estimate_convergence.png")
    figs["requirements"] = fig_requirements(table, out / "requirements.png")
    figs = {k: v for k, v in figs.items() if v}

    sens = sensitivity_tables(table, manifest, out)
    tables = {"convergence": conv, "quantiles": quant, "worst": worst_df, "sensitivity_spearman": sens["spearman"]}
    tables.update({"requirements": req_df} if len(req_df := requirement_table(table)) else {})
    for key in ("sobol", "levels"):
        if key in sens and len(sens[key]):
            tables[f"sensitivity_{key}"] = sens[key]
    worst_case = storage.read_json(out / "worst.json") if (out / "worst.json").is_file() else None
    rel = storage.read_json(out / "reliability.json") if (out / "reliability.json").is_file() else None
    if pair_df is not None:
        tables.update(paired=pair_df, pairwise=pw, ranking=rank_df)
    for name, df in tables.items():
        storage.write_atomic(out / f"{name}.csv", lambda tmp, df=df: df.to_csv(tmp, index=False))

    worst_hw = float(np.nanmax(conv.half_width)) if conv.half_width.notna().any() else math.nan
    target = worst_hw / 2
    p_worst = float(conv.rate.iloc[int(np.nanargmax(conv.half_width))]) if math.isfinite(worst_hw) else math.nan
    try:
        n_needed = stats.n_for_half_width(target, p_worst)
    except ValueError:
        n_needed = None
    plan = {"half_width": worst_hw, "target": target, "n_needed": n_needed, "p": p_worst}
    env = _environment()
    env.filters["plog"] = p_html
    env.filters["pval"] = pvalue_html
    env.filters["metric"] = metric_label
    env.filters["axis"] = axis_label
    shown = [st for st in ("ok", "not_settled", "diverged", "non_finite") if st in ("ok", "not_settled") or int(conv[f"n_{st}"].sum()) > 0]
    html = env.get_template("report.html").render(
        manifest=manifest, conv=conv.to_dict("records"), quant=quant.to_dict("records"),
        paired=None if pair_df is None else pair_df.to_dict("records"), tests=tests, reference=ref,
        pairwise=None if pw is None else pw.to_dict("records"), ranking=None if rank_df is None else rank_df.to_dict("records"),
        alpha=ALPHA, laws=LAW_NOTES, sens={k: (v.to_dict("records") if isinstance(v, pd.DataFrame) else v) for k, v in sens.items()},
        sequential=manifest.get("sequential"), worst_case=worst_case, sens_draws=sensitivity_draws_note(sens.get("gradient"), manifest),
        sens_flat=sensitivity_flat_note(sens.get("gradient")),
        worst=worst_df.to_dict("records"), worst_cols=list(worst_df.columns), worst_labels=worst_labels(worst_df.columns), figs=figs, tol=tol, plan=plan,
        n_rows=len(table), status_names=shown, hidden_statuses=[st for st in ("diverged", "non_finite") if st not in shown], k_worst=k_worst,
        rule_of_three=bool(conv.failure_upper_rule_of_three.notna().any()),
        baseline_note=BASELINE_NOTE if "non_adaptive" in ctrls else None, n_rejected=int((table.status == "rejected").sum()),
        n_redraws=int(table["redraws"].sum() // max(len(ctrls), 1)) if "redraws" in table else None,
        has_baseline="non_adaptive" in ctrls, requirements=req_df.to_dict("records"),
        formulas={r["name"]: r["formula"] for r in manifest.get("run_config", {}).get("requirement", [])},
        rel=rel, method_names=rare.METHOD_NAMES, method_notes=rare.METHOD_NOTES,
    )  # fmt: skip
    page = out / "report.html"
    storage.write_text(html, page)
    return page


def _environment():
    from jinja2 import Environment, PackageLoader, select_autoescape

    env = Environment(loader=PackageLoader("qjax", "templates"), autoescape=select_autoescape(["html"]))
    env.filters["num"] = _num
    return env


def reliability_page(out_dir: str | Path) -> Path:
    """``reliability.html`` beside a ``reliability.json`` (its section of a sweep's report, alone)."""
    out = Path(out_dir)
    rel = storage.read_json(out / "reliability.json")
    html = _environment().get_template("reliability.html").render(rel=rel, method_names=rare.METHOD_NAMES, method_notes=rare.METHOD_NOTES)
    page = out / "reliability.html"
    storage.write_text(html, page)
    return page


def p_html(log10_p: float):
    """A p-value from its log10: the number, or "p < 1e-300" with the log10 in the title."""
    from markupsafe import Markup, escape

    if log10_p > -300:
        return Markup(escape(stats.format_p(log10_p)))
    return Markup(f'<span title="log10 p = {log10_p:.1f}">p &lt; 1e-300</span>')


def pvalue_html(p: float):
    """A p-value that may have underflowed to 0 (scipy's): "< 1e-300" then, not "0"."""
    from markupsafe import Markup

    if p is not None and p == p and p < 1e-300:
        return Markup('<span title="below the smallest positive double scipy returns">&lt; 1e-300</span>')
    return _num(p, 2)


def _num(v, digits=3):
    if v is None:
        return "-"
    if isinstance(v, (int, np.integer)):
        return str(v)
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "-"
        if math.isinf(v):
            return "never" if v > 0 else "-inf"
        return f"{v:.{digits}g}"
    return str(v)
