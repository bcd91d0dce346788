"""Where tune's gradient runs its rows: one batch, or blocks of rows that fit the caches, with
chunks checkpointed or every step's residuals kept; one interleaved run.

    python3 examples/gradient_layouts.py --n 4096 --horizon 1 --blocks 512 256
    python3 examples/gradient_layouts.py --n 4096 --horizon 2 --blocks --chunks 5 100 --all-residuals

The forward pass of tune's loss (the adaptive law's log-gains, the main sweep's draws, float32,
one device) against its ``jax.value_and_grad`` laid out three ways:

* ``checkpointed``: what ``qjax tune`` runs, all rows in one batch, the scan checkpointed every
  25 steps (a chunk's forward runs twice: once plain, once keeping its residuals);
* ``blocks B, checkpointed``: the rows in blocks of B (``lax.map``), each block as above: a
  block's residuals and its carries stay nearer the caches;
* ``blocks B, all residuals``: each block's own value_and_grad with no checkpoints (every
  step's residuals kept, so no forward work is done twice), the gradients summed: the loss's
  mean is a sum over rows. Memory grows with the horizon: about 0.5 KB per row and step;
* ``checkpointed every K`` (``--chunks``): one batch, the checkpoint placed every K steps
  instead of 25 (memory: the carries, one per chunk, and one chunk's residuals);
* ``all residuals`` (``--all-residuals``): one batch with no checkpoints, as XLA estimates it
  at about 23 GB over tune's 10 s (so for short horizons only).

With ``--devices`` the process runs one device per core, as the command line does (with
``--fusion`` also XLA's multi-output fusion, opt in: see ``qjax.xla``), and compares one batch with the layout ``qjax tune`` trains with where it
can (``tune.blocked_value_and_grad``: each device's rows in blocks, each block's value_and_grad
whole):

    python3 examples/gradient_layouts.py --devices [--fusion] --n 4096 --horizon 10 --blocks 512 256 --rounds 2

Prints each one's median time against the forward pass, XLA's temporaries and how far its
gradient is from the checkpointed one's.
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
from qjax.tune import TuneSpec, aggregate, batch_loss, blocked_value_and_grad, problem, sample_loss, smooth_robustness, with_gains

SWEEP = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "sweeps", "wind_com.toml")


def per_row(theta, rows, cfg, loss):
    """Tune's per-rollout loss of a batch of rows."""
    res = jax.vmap(rollout, in_axes=(0, None))(with_gains(rows, theta, cfg.controller), cfg)
    return sample_loss(res.metrics, loss, cfg.horizon, smooth_robustness(res, cfg, loss))


def in_blocks(batch, b: int):
    return jax.tree.map(lambda a: a.reshape((a.shape[0] // b, b) + a.shape[1:]), batch)


def layouts(pb, blocks, devices: bool = False, chunks=(), all_residuals: bool = False):
    """name -> the function of ``(theta, batch)`` each layout compiles."""
    cfg, loss, n = pb.cfg, pb.spec.loss, pb.spec.n_train
    plain = dataclasses.replace(cfg, checkpoint_every=0)
    one_batch = lambda c: jax.value_and_grad(lambda th, bt: batch_loss(th, bt, c, loss))  # noqa: E731
    out = {"forward": lambda th, bt: batch_loss(th, bt, cfg, loss), "checkpointed": one_batch(cfg)}
    out |= {f"checkpointed every {k}": one_batch(dataclasses.replace(cfg, checkpoint_every=k)) for k in chunks}
    if all_residuals:
        out["all residuals"] = one_batch(plain)
    if devices:
        nd = len(jax.devices())
        for b in blocks:
            out[f"{nd} devices, blocks {b} (tune)"] = lambda th, bt, b=b: blocked_value_and_grad(th, bt, cfg, loss, (nd, b))
        return out
    for b in blocks:
        mapped = lambda th, bt, b=b: aggregate(jax.lax.map(lambda r: per_row(th, r, cfg, loss), in_blocks(bt, b)).reshape(n), loss)  # noqa: E731
        out[f"blocks {b}, checkpointed"] = jax.value_and_grad(mapped)

        def kept(th, bt, b=b):
            one = jax.value_and_grad(lambda t, r: jnp.sum(per_row(t, r, plain, loss)))
            vals, grads = jax.lax.map(lambda r: one(th, r), in_blocks(bt, b))
            return jnp.sum(vals) / n, jax.tree.map(lambda g: jnp.sum(g, 0) / n, grads)

        out[f"blocks {b}, all residuals"] = kept
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=4096)
    ap.add_argument("--horizon", type=float, default=1.0)
    ap.add_argument("--blocks", type=int, nargs="*", default=[512, 256])
    ap.add_argument("--chunks", type=int, nargs="*", default=[], help="also one batch checkpointed every K steps")
    ap.add_argument("--all-residuals", action="store_true", help="also one batch with no checkpoints (memory grows with the horizon)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--devices", action="store_true", help="one device per core")
    ap.add_argument("--fusion", action="store_true", help="XLA's multi-output fusion (with --devices)")
    a = ap.parse_args()
    if a.devices:
        import qjax

        qjax.use_cpu_devices()
        if a.fusion:
            xla.use_multi_output_fusion()
    pb = problem(TuneSpec(sweep=SWEEP, horizon=a.horizon, n_train=a.n, n_val=1, checkpoint_every=25), dtype="float32")
    if pb.spec.loss.aggregate != "mean" or any(a.n % (b * len(jax.devices())) for b in a.blocks):
        raise SystemExit("the block layouts need the mean loss and blocks that divide --n")
    args = (pb.theta0, pb.train)
    progs = {name: xla.jit(f).lower(*args).compile() for name, f in layouts(pb, a.blocks, a.devices, a.chunks, a.all_residuals).items()}
    outs = {name: p(*args) for name, p in progs.items()}
    ref = ravel_pytree(outs["checkpointed"][1])[0]
    times = xla.interleaved_times({name: (lambda p=p: p(*args)) for name, p in progs.items()}, a.rounds)
    fwd = float(np.median(times["forward"]))
    print(f"tune's loss, N = {a.n} over {a.horizon:g} s, float32, {len(jax.devices())} devices ({xla.bits_class()}), "
          f"{a.rounds} interleaved rounds: forward {fwd:.3f} s")  # fmt: skip
    for name, p in progs.items():
        if name == "forward":
            continue
        t = float(np.median(times[name]))
        g = ravel_pytree(outs[name][1])[0]
        mem = p.memory_analysis()
        mb = getattr(mem, "temp_size_in_bytes", 0) / 2**20 if mem is not None else float("nan")
        print(f"  {name:26s} {t:7.3f} s  {t / fwd:5.2f}x the forward pass  {mb:8.1f} MB  "
              f"gradient within {float(jnp.max(jnp.abs(g - ref)) / jnp.max(jnp.abs(ref))):.1e} of the checkpointed one")  # fmt: skip


if __name__ == "__main__":
    main()
