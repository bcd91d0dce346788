"""The held values' own reverse pass against JAX's transpose, in one interleaved run.

    python3 examples/held_adjoint.py --n 4096 --horizon 2
    python3 examples/held_adjoint.py --loss worst --n 4096 --horizon 10 --rounds 1

Compiles, in one process, a loss on the main sweep's draws (checkpointed every 25 steps) and its
``jax.value_and_grad`` with ``SimConfig.held_adjoint`` on (the default: ``qjax.sim.plant.held``'s
``custom_vjp``) and off (JAX's own transpose of the held conditionals), then times the three in
rotated order and prints each one's median against the forward pass, XLA's temporaries, and how
far the two gradients are apart. ``--loss tune``: tune's loss of the adaptive law's log-gains
(``qjax.tune.batch_loss``); ``--loss worst``: ``qjax worst``'s, the summed final position error
surrogate of the sweep's seven continuous coordinates (wind, CoM, mass).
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
from qjax.rollout import rollout
from qjax.study import batch as batching
from qjax.study import objectives, sampling, worst
from qjax.tune import TuneSpec, batch_loss, problem

SWEEP = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "sweeps", "wind_com.toml")


def tune_loss(n: int, horizon: float):
    """tune's loss: ``(loss(params, batch, cfg), params, batch, cfg)``."""
    pb = problem(TuneSpec(sweep=SWEEP, horizon=horizon, n_train=n, n_val=1, checkpoint_every=25), dtype="float32")
    return (lambda th, b, cfg: batch_loss(th, b, cfg, pb.spec.loss)), pb.theta0, pb.train, pb.cfg


def worst_loss(n: int, horizon: float):
    """``qjax worst``'s objective on the first ``n`` draws, of the draws' scaled coordinates."""
    sw, _ = batching.one_controller(sampling.load(SWEEP, {"horizon": horizon}), "adaptive")
    cfg, sup = dataclasses.replace(sw.sim_config(), checkpoint_every=25), worst.supports(sw)
    values, host, _ = batching.draw_batch(sw, np.arange(n))
    u = {p: jnp.asarray(np.asarray(values[p]) / sup[p].scale, jnp.float32) for p in sup}

    def loss(u, b, cfg):
        res = jax.vmap(rollout, in_axes=(0, None))(batching.insert(b, {p: u[p] * sup[p].scale for p in u}), cfg)
        return jnp.sum(objectives.surrogate(res, cfg, "final_position_error"))

    return loss, u, jax.tree.map(jnp.asarray, host), cfg


def parser(doc: str) -> argparse.ArgumentParser:
    """The options of a loss comparison: ``--loss``, ``--n``, ``--horizon``, ``--rounds``."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--loss", choices=("tune", "worst"), default="tune")
    ap.add_argument("--n", type=int, default=4096)
    ap.add_argument("--horizon", type=float, default=2.0)
    ap.add_argument("--rounds", type=int, default=3)
    return ap


def main() -> None:
    a = parser(__doc__).parse_args()
    loss, theta, batch, cfg = (tune_loss if a.loss == "tune" else worst_loss)(a.n, a.horizon)
    jit = lambda f, cfg: xla.jit(f, static_argnums=2).lower(theta, batch, cfg).compile()  # noqa: E731
    progs = {"forward": jit(loss, cfg), "held adjoint on": jit(jax.value_and_grad(loss), cfg),
             "held adjoint off": jit(jax.value_and_grad(loss), dataclasses.replace(cfg, held_adjoint=False))}  # fmt: skip
    report(progs, ("held adjoint on", "held adjoint off"), theta, batch, a.rounds, f"{a.loss}'s loss, N = {a.n}, {a.horizon:g} s")


def report(progs: dict, pair: tuple[str, str], theta, batch, rounds: int, title: str) -> dict:
    """Run the compiled ``progs`` (a ``"forward"`` pass and value_and_grad programs) once, print
    whether the loss of ``pair[0]`` is the forward pass's bit for bit and how far the gradients
    of ``pair`` are apart, then time them all in rotated order; returns the medians."""
    out = {k: jax.block_until_ready(f(theta, batch)) for k, f in progs.items()}
    g_new, g_old = (ravel_pytree(out[k][1])[0] for k in pair)
    print(f"{title}: the loss equal bit for bit: {float(out['forward']) == float(out[pair[0]][0])}; "
          f"the gradients differ by {float(jnp.max(jnp.abs(g_new - g_old)) / jnp.max(jnp.abs(g_old))):.1e} of the largest component")  # fmt: skip
    times = xla.interleaved_times({k: (lambda f=f: f(theta, batch)) for k, f in progs.items()}, rounds)
    med = {k: float(np.median(v)) for k, v in times.items()}
    for k, t in med.items():
        mb = progs[k].memory_analysis().temp_size_in_bytes / 2**20
        print(f"  {k:>16}: {t:7.3f} s  {t / med['forward']:5.2f}x the forward pass, {mb:6.1f} MB of XLA temporaries "
              f"(rounds: {', '.join(f'{x:.3f}' for x in times[k])})")
    return med

if __name__ == "__main__":
    main()
