"""float32 atan2 and asin differentiated as the exact functions against their polynomial.

    python3 examples/exact_derivatives.py --n 4096 --horizon 2
    python3 examples/exact_derivatives.py --loss worst --n 4096 --horizon 2
    python3 examples/exact_derivatives.py --scenario all-on --n 4096 --horizon 2

qjax's float32 ``atan2`` is a polynomial with octant selects (``qjax.sim.rotations``); its
derivative is arctan2's own closed form, and ``asin``'s arcsin's; so are those of
``qjax.sim.exact``'s ``sincos``, ``sincos_turns``, ``exp`` and ``log`` (the sensed attitude, the
gust, the Dryden filters). This compiles, in one process, a loss on the main sweep's draws (the
losses of ``examples/held_adjoint.py``; ``--scenario``: with one of ``qjax bench``'s scenarios'
base-config changes, tune's loss only) and its ``jax.value_and_grad`` both ways
(``polynomial``: the functions patched back to their polynomials differentiated through their
selects, as before 2026-12-22), times the three in rotated order, and prints each one's median
against the forward pass and how far the two gradients are apart.
"""

from __future__ import annotations

import contextlib
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from held_adjoint import SWEEP, parser, report, tune_loss, worst_loss

from qjax import xla
from qjax.bench import SCENARIOS
from qjax.controllers import common
from qjax.sim import exact, reference, rotations
from qjax.study import batch as batching
from qjax.tune import TuneSpec, batch_loss, problem


def polynomial_atan2(y, x):
    return rotations.atan2_polynomial(y, x) if jnp.result_type(y, x) == jnp.float32 else jnp.arctan2(y, x)


def polynomial_asin(x):
    return polynomial_atan2(x, jnp.sqrt(jnp.maximum(1.0 - x * x, 0.0)))


def scenario_tune_loss(n: int, horizon: float, scenario: str):
    """tune's loss on the main sweep with a ``qjax bench`` scenario's base-config changes."""
    pb = problem(TuneSpec(sweep=SWEEP, horizon=horizon, n_train=2, n_val=1, checkpoint_every=25), dtype="float32")
    sw = pb.sweep.with_config(SCENARIOS[scenario])
    cfg = dataclasses.replace(sw.sim_config(), controller=pb.cfg.controller, trace_every=0, checkpoint_every=25, tilt_bound=pb.cfg.tilt_bound,
                              clip_grad=pb.cfg.clip_grad)  # fmt: skip
    _, host, _ = batching.draw_batch(sw, np.arange(n))
    return (lambda th, b, cfg: batch_loss(th, b, cfg, pb.spec.loss)), pb.theta0, jax.tree.map(jnp.asarray, host), cfg


@contextlib.contextmanager
def polynomial_derivatives():
    """Trace with every such function differentiated through its polynomial (in every module
    that reads it)."""
    polynomial = {"atan2": polynomial_atan2, "asin": polynomial_asin}
    polynomial.update({k: getattr(exact, k).fun for k in ("sincos", "sincos_turns", "exp", "log")})  # the custom_jvp's own function
    sites = ((rotations, "atan2"), (rotations, "asin"), (common, "asin"), (reference, "atan2"), (rotations, "sincos"), (exact, "sincos"),
             (exact, "sincos_turns"), (exact, "exp"), (exact, "log"))  # fmt: skip
    saved = [(m, k, getattr(m, k)) for m, k in sites]
    for m, k, _ in saved:
        setattr(m, k, polynomial[k])
    try:
        yield
    finally:
        for m, k, f in saved:
            setattr(m, k, f)


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--scenario", choices=tuple(SCENARIOS), default="all-off")
    a = ap.parse_args()
    if a.scenario != "all-off":
        if a.loss != "tune":
            ap.error("--scenario: tune's loss only")
        loss, theta, batch, cfg = scenario_tune_loss(a.n, a.horizon, a.scenario)
    else:
        loss, theta, batch, cfg = (tune_loss if a.loss == "tune" else worst_loss)(a.n, a.horizon)
    jit = lambda f: xla.jit(f, static_argnums=2).lower(theta, batch, cfg).compile()  # noqa: E731
    progs = {"forward": jit(loss), "exact": jit(jax.value_and_grad(loss))}
    with polynomial_derivatives():
        progs["polynomial"] = jit(jax.value_and_grad(loss))
    med = report(progs, ("exact", "polynomial"), theta, batch, a.rounds, f"{a.loss}'s loss ({a.scenario}), N = {a.n}, {a.horizon:g} s")
    print(f"  exact over polynomial: {med['polynomial'] / med['exact']:.2f}x faster")

if __name__ == "__main__":
    main()
