"""Matplotlib figures of one run (the paper's Figs. 4-7 and a position plot). Agg backend.

Every figure is a 200 dpi PNG; ``formats`` (``"svg"``, ``"pdf"``) adds vector copies beside it.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

# one colour and line style per controller, the same on every figure of qjax run and of the
# report (colour-blind-safe Okabe-Ito hues; the line style tells them apart in grayscale too)
STYLES = {
    "adaptive": ("#0072B2", "-"), "non_adaptive": ("#D55E00", "--"), "adaptive_full": ("#009E73", "-."),
    "pid": ("#CC79A7", ":"), "geometric": ("#E69F00", (0, (5, 1, 1, 1))), "geometric_integral": ("#56B4E9", (0, (3, 1, 1, 1, 1, 1))),
    "tuned": ("#0072B2", "-"), "initial": ("#D55E00", "--"),
}  # fmt: skip
LINESTYLES = ("-", "--", "-.", ":", (0, (5, 1, 1, 1)), (0, (3, 1, 1, 1, 1, 1)))


def color_of(name, i=0):
    return STYLES[name][0] if name in STYLES else f"C{i % 10}"


def linestyle_of(name, i=0):
    return STYLES[name][1] if name in STYLES else LINESTYLES[i % len(LINESTYLES)]


def _style(name, i=0):
    return dict(color=color_of(name, i), ls=linestyle_of(name, i), lw=1.6, label=name)


DPI = 200
VECTOR_FORMATS = ("svg", "pdf")


def save(fig, path: Path, formats=()) -> Path:
    """Write ``fig`` as ``path`` (PNG, 200 dpi) and as each vector format beside it."""
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    for fmt in formats:
        fig.savefig(path.with_suffix(f".{fmt}"))
    plt.close(fig)
    return path


def _fig4(groups, truth, first_seconds):
    fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for name, df in groups.items():
        ax[0].plot(df.t, df.position_error, **_style(name))
        ax[1].plot(df.t, np.degrees(np.abs(df.yaw_error)), **_style(name))
    ax[0].set(ylabel="|p_d - p| [m]", title="Fig. 4: position error norm (top) and yaw error (bottom)")
    ax[0].set_yscale("log")
    ax[1].set(xlabel="time [s]", ylabel="|yaw error| [deg]")
    ax[1].set_yscale("log")
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend()
    return fig, "fig4_errors.png"


def _fig5(groups, truth, first_seconds):
    fig, ax = plt.subplots(len(groups), 1, figsize=(8, 3 * len(groups)), sharex=True, sharey=True, squeeze=False)
    for a, (name, df) in zip(ax[:, 0], groups.items()):
        for col, lab, c in (("phi", "roll", "tab:blue"), ("theta", "pitch", "tab:orange")):
            a.plot(df.t, np.degrees(df[col + "_d"]), color=c, ls=(0, (4, 2)), lw=1.2, alpha=0.8, label=f"{lab} desired")
            a.plot(df.t, np.degrees(df[col]), color=c, lw=1.6, label=f"{lab} actual")
        a.set(ylabel="angle [deg]", title=f"Fig. 5: roll and pitch, {name.replace('_', '-')}")
        a.grid(True, alpha=0.3)
        a.legend(ncol=2, fontsize=8)
    ax[-1, 0].set_xlabel("time [s]")
    return fig, "fig5_attitude.png"


def _fig6(groups, truth, first_seconds):
    fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for name, df in groups.items():
        d = df[df.t <= first_seconds]
        st = _style(name)
        ax[0].plot(d.t, d.Z, **st)
        for col, c in (("K", "tab:blue"), ("M", "tab:orange"), ("N", "tab:green")):
            ax[1].plot(d.t, d[col], color=c, ls=st.get("ls", "-"), label=f"{col} {st['label']}")
    ax[0].set(ylabel="Z_c [N]", title=f"Fig. 6: thrust (top) and moments (bottom), first {first_seconds:g} s")
    ax[1].set(xlabel="time [s]", ylabel="moment [N m] (linear)")
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=8, ncol=2)
    return fig, "fig6_effort.png"


def _fig7(groups, truth, first_seconds):
    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for name, df in groups.items():
        st = _style(name)
        ax[0].plot(df.t, df.gamma_z_hat, **st)
        ax[1].plot(df.t, df.gamma_x_hat, color=st.get("color"), ls=st.get("ls", "-"), label=f"x {st['label']}")
        ax[1].plot(df.t, df.gamma_y_hat, color=st.get("color"), ls=st.get("ls", "-"), alpha=0.5, label=f"y {st['label']}")
        ax[2].plot(df.t, 100 * df.com_x_hat, color=st.get("color"), ls=st.get("ls", "-"), label=f"x {st['label']}")
        ax[2].plot(df.t, 100 * df.com_y_hat, color=st.get("color"), ls=st.get("ls", "-"), alpha=0.5, label=f"y {st['label']}")
    ax[0].axhline(truth["gamma_z"], color="gray", lw=2, alpha=0.6, label=f"true m g + wind_z = {truth['gamma_z']:.4g} N")
    for v, axis, ls in zip(truth["gamma_xy"], "xy", ("-", ":")):
        ax[1].axhline(v, color="gray", lw=2, alpha=0.6, ls=ls, label=f"true {axis} = {v:.3g} N")
    for v, axis, ls in zip(truth["com_m"][:2], "xy", ("-", ":")):
        ax[2].axhline(100 * v, color="gray", lw=2, alpha=0.6, ls=ls, label=f"true {axis} = {100 * v:.3g} cm")
    ax[0].set(ylabel="gamma_z_hat [N]", title="Fig. 7: estimates (colour; y paler) and true values (gray)")
    ax[1].set(ylabel="gamma_xy_hat [N]")
    ax[2].set(xlabel="time [s]", ylabel="r_C_hat [cm]")
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=8, ncol=3)
    return fig, "fig7_estimates.png"


def _fig_position(groups, truth, first_seconds):
    fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    first = next(iter(groups.values()))
    for a, col in zip(ax, "xyz"):
        if f"{col}_d" in first:
            a.plot(first.t, first[f"{col}_d"], color="gray", lw=2.5, alpha=0.6, label="reference")
    for name, df in groups.items():
        for a, col in zip(ax, "xyz"):
            a.plot(df.t, df[col], **_style(name))
    for a, col in zip(ax, "xyz"):
        a.set(ylabel=f"{col} [m]")
        a.grid(True, alpha=0.3)
        a.legend(fontsize=8)
    ax[0].set_title("Position of O_b (gray: the reference)")
    ax[-1].set_xlabel("time [s]")
    return fig, "position.png"


def run_figures(traces, summary: dict, out_dir: Path, first_seconds: float = 5.0, formats=()) -> list[Path]:
    """``qjax run``'s figures: the paper's Figs. 4-7 and the position, one file each."""
    out_dir = Path(out_dir)
    groups = {name: df for name, df in traces.groupby("controller", sort=False)}
    paths = []
    for make in (_fig4, _fig5, _fig6, _fig7, _fig_position):
        fig, name = make(groups, summary["truth"], first_seconds)
        paths.append(save(fig, out_dir / name, formats))
    return paths
