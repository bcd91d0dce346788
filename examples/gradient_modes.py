"""Reverse against forward mode for tune's loss, or for worst's, in one interleaved run.

    python3 examples/gradient_modes.py --controller geometric --n 1024 --horizon 2
    python3 examples/gradient_modes.py --loss worst --n 16 --horizon 2
    python3 examples/gradient_modes.py --loss worst --n 1024 --horizon 2 --axes vehicle.mass

``--loss worst``: ``qjax worst``'s gradient program on the main sweep's first N draws as its
starts (seven coordinates: wind 3, CoM 3, mass 1; ``--axes``: only these, the others held at
each draw), both ways (``qjax.study.worst.gradient_program``):
forward mode is one tangent per coordinate of a start; ``qjax worst`` takes it where
``qjax.study.objectives.forward_cheaper`` says it is the cheaper one.

Compiles, in one process, the forward pass of tune's loss (``qjax.tune.batch_loss``, the
sweep's draws with the law's tunable log-gains), its ``jax.value_and_grad`` as qjax runs it
(reverse mode, checkpointed every 25 steps) and the same gradient in forward mode (``jax.jvp``
vmapped over the basis of the log-gains: one tangent per parameter, no stored residuals), then
times them in rotated order and prints each one's median against the forward pass. Forward
mode pays about one forward pass per tangent on top of the value, so it wins only where the
parameters are fewer than reverse mode's ratio. Forward mode runs with ``SimConfig.held_adjoint``
off: the held values' reverse pass is a ``custom_vjp``, which ``jax.jvp`` cannot pass through.
"""

from __future__ import annotations

import argparse
import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from qjax import xla
from qjax.tune import TuneSpec, batch_loss, problem

SWEEP = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "sweeps", "wind_com.toml")


def forward_mode(theta, batch, cfg, loss):
    """The loss and its gradient by one jvp per parameter (the value computed once)."""
    flat, unravel = ravel_pytree(theta)
    cfg = dataclasses.replace(cfg, held_adjoint=False)
    f = lambda th: batch_loss(th, batch, cfg, loss)  # noqa: E731
    values, tangents = jax.vmap(lambda t: jax.jvp(f, (theta,), (unravel(t),)))(jnp.eye(flat.size, dtype=flat.dtype))
    return values[0], unravel(tangents)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--controller", default="geometric")
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--horizon", type=float, default=2.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--loss", choices=("tune", "worst"), default="tune")
    ap.add_argument("--axes", nargs="+", help="--loss worst: the axes searched (default: all)")
    a = ap.parse_args()
    if a.loss == "worst":
        return worst_modes(a.n, a.horizon, a.rounds, a.axes)
    spec = TuneSpec(sweep=SWEEP, horizon=a.horizon, n_train=a.n, n_val=1, checkpoint_every=25, controller=a.controller)
    pb = problem(spec, dtype="float32")
    args = (pb.theta0, pb.train)
    fns = {"forward": batch_loss, "reverse": jax.value_and_grad(batch_loss), "forward mode": forward_mode}
    progs = {k: xla.jit(f, static_argnums=(2, 3)).lower(*args, pb.cfg, spec.loss).compile() for k, f in fns.items()}
    out = {k: jax.block_until_ready(f(*args)) for k, f in progs.items()}
    g_rev, g_fwd = (ravel_pytree(out[k][1])[0] for k in ("reverse", "forward mode"))
    print(f"{a.controller}: {g_rev.size} parameters, N = {a.n}, {a.horizon:g} s; the two gradients differ by "
          f"{float(jnp.max(jnp.abs(g_rev - g_fwd)) / jnp.max(jnp.abs(g_rev))):.1e} of the largest component")  # fmt: skip
    times = xla.interleaved_times({k: (lambda f=f: f(*args)) for k, f in progs.items()}, a.rounds)
    med = {k: float(np.median(v)) for k, v in times.items()}
    for k, t in med.items():
        print(f"  {k:>12}: {t:7.3f} s  {t / med['forward']:5.2f}x the forward pass")


def worst_modes(n: int, horizon: float, rounds: int, axes=None) -> None:
    """worst's gradient program at ``n`` starts, forward and reverse mode, against its forward pass."""
    from qjax.study import batch as batching
    from qjax.study import objectives, sampling, worst

    sw, _ = batching.one_controller(sampling.load(SWEEP, {"horizon": horizon}), "adaptive")
    cfg, sup, metric = dataclasses.replace(sw.sim_config(), checkpoint_every=25), worst.supports(sw), "final_position_error"
    sup = {p: v for p, v in sup.items() if axes is None or p in axes}
    values, host, _ = batching.draw_batch(sw, np.arange(n))
    batch, scales = jax.tree.map(jnp.asarray, host), {p: jnp.asarray(v.scale) for p, v in sup.items()}
    u = {p: jnp.asarray(np.asarray(values[p], float) / sup[p].scale, jnp.float32) for p in sup}

    objective = worst.ascent_objective(cfg, metric, scales)
    progs = {"forward pass": xla.jit(objective), **{f"{m} mode": worst.gradient_program(cfg, metric, u, scales, m) for m in ("reverse", "forward")}}
    out = {k: jax.block_until_ready(f(u, batch)) for k, f in progs.items()}
    g_rev, g_fwd = (ravel_pytree(out[k][1])[0] for k in ("reverse mode", "forward mode"))
    tangents = len(objectives.unit_tangents(u)[1])
    print(f"worst: {n} starts x {tangents} tangents, {horizon:g} s (qjax worst takes {objectives.cheaper_mode(u)} "
          f"mode here); the two gradients differ by {float(jnp.max(jnp.abs(g_rev - g_fwd)) / jnp.max(jnp.abs(g_rev))):.1e} of the largest component")  # fmt: skip
    times = xla.interleaved_times({k: (lambda f=f: f(u, batch)) for k, f in progs.items()}, rounds)
    med = {k: float(np.median(v)) for k, v in times.items()}
    for k, t in med.items():
        print(f"  {k:>12}: {t:7.3f} s  {t / med['forward pass']:5.2f}x the forward pass")


if __name__ == "__main__":
    main()
