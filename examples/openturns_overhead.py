"""qjax's batched limit state as an OpenTURNS function, and what OpenTURNS's own FORM and subset
sampling cost around it, against qjax's estimators on the same limit state.

    python3 examples/openturns_overhead.py [SWEEP] [REQUIREMENT]

(default: sweeps/reliability_offset.toml, x_within). The wrapper evaluates a whole OpenTURNS
sample as one batch of rollouts (``func_sample``) and gives the exact jax gradient; the time
spent inside it is measured, so the rest is OpenTURNS's own overhead. It prints, per algorithm,
the calls, the rollouts (a gradient row counted as one), the wall time, the time inside qjax,
and the estimate.
"""

from __future__ import annotations

import sys
import time
import warnings

import numpy as np

from qjax.study import rare, reliability, sampling

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import openturns as ot


class Wrapped:
    """``g`` and its gradient as OpenTURNS wants them, with the calls, rows and time inside."""

    def __init__(self, ls: rare.LimitState):
        self.ls, self.calls, self.rows, self.inside = ls, 0, 0, 0.0

    def _timed(self, fn, u):
        t0 = time.perf_counter()
        out = fn(np.asarray(u, float))
        self.inside += time.perf_counter() - t0
        self.calls += 1
        self.rows += len(u)
        return out

    def sample(self, u):
        return self._timed(self.ls.value_fn, u)[:, None]

    def gradient(self, u):
        return self._timed(lambda x: self.ls.grad_fn(x)[1], [u])[0][:, None]  # OpenTURNS's layout: (d, 1)

    def function(self) -> ot.Function:
        f = ot.PythonFunction(self.ls.dim, 1, func_sample=self.sample, gradient=self.gradient)
        return f


def _openturns_form(w: Wrapped, dim: int):
    event = ot.ThresholdEvent(ot.CompositeRandomVector(w.function(), ot.RandomVector(ot.Normal(dim))), ot.LessOrEqual(), 0.0)
    solver = ot.AbdoRackwitz()
    solver.setStartingPoint([0.3] * dim)  # the origin is a kink of |err_x|: start beside it
    algo = ot.FORM(solver, event)
    algo.run()
    r = algo.getResult()
    return r.getEventProbability(), r.getHasoferReliabilityIndex()


def _openturns_subset(w: Wrapped, dim: int):
    ot.RandomGenerator.SetSeed(0)
    event = ot.ThresholdEvent(ot.CompositeRandomVector(w.function(), ot.RandomVector(ot.Normal(dim))), ot.LessOrEqual(), 0.0)
    algo = ot.SubsetSampling(event)
    algo.setMaximumOuterSampling(1)
    algo.setBlockSize(1000)  # 1000 per level, as qjax's default: one func_sample call per MCMC step and chain batch
    algo.run()
    r = algo.getResult()
    return r.getProbabilityEstimate(), r.getCoefficientOfVariation()


def main(sweep: str = "sweeps/reliability_offset.toml", requirement: str = "x_within") -> None:
    ot.Log.Show(ot.Log.NONE)
    pb = reliability.problem(sampling.load(sweep), f"requirement:{requirement}", None)
    ls = reliability.limit_state(pb)
    u0 = np.full((1, ls.dim), 0.3)
    ls.value_fn(np.zeros((1000, ls.dim))), ls.value_fn(u0), ls.grad_fn(u0), ls.value_fn(np.zeros((100, ls.dim)))  # compile first
    print("| algorithm | calls | rollouts | wall [s] | inside qjax [s] | OpenTURNS's own [s] | estimate |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, run in (("OpenTURNS FORM (Abdo-Rackwitz)", _openturns_form), ("OpenTURNS SubsetSampling", _openturns_subset)):
        w = Wrapped(ls)
        t0 = time.perf_counter()
        p, extra = run(w, ls.dim)
        wall = time.perf_counter() - t0
        print(f"| {name} | {w.calls} | {w.rows} | {wall:.2f} | {w.inside:.2f} | {wall - w.inside:.2f} | P = {p:.4g} ({extra:.4g}) |")
    for name, fn in (("qjax FORM (batched iHLRF, 4 starts)", lambda: rare.form(ls, np.random.default_rng(0).standard_normal((4, ls.dim)))),
                     ("qjax subset simulation", lambda: rare.subset(ls, np.random.default_rng(0), 1000, 0.1, 1.0, 10**6))):  # fmt: skip
        ls.grad_cost, spent = 1.0, ls.mark()
        t0 = time.perf_counter()
        r = fn()
        print(f"| {name} | - | {ls.since(spent):.0f} | {time.perf_counter() - t0:.2f} | - | - | P = {r['p']:.4g} |")


if __name__ == "__main__":
    main(*sys.argv[1:])
