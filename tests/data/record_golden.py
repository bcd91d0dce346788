"""Re-record tests/data/paper_golden.json (the paper case, 3 s, every scenario off) after a
jax / jaxlib / numpy version bump: ``python3 tests/data/record_golden.py`` records the class
this process compiles for (``qjax.xla.bits_class()``: the bits hold per vector ISA, with or without
XLA's multi-output fusion) and keeps the other classes' values. Record the command line's class
too, with ``XLA_FLAGS=--xla_backend_extra_options=xla_cpu_use_multi_output_fusion``; on an
AVX-512 machine, ``--xla_cpu_max_isa=AVX2`` in ``XLA_FLAGS`` records the AVX2 classes as well. Check first that the float64
validation tests still pass (they hold the physics), then commit the file with the bump."""

import json
import os

import jax
import numpy as np

from qjax import config, xla
from qjax.rollout import rollout_batch

PATH = os.path.join(os.path.dirname(__file__), "paper_golden.json")


def record(dtype: str) -> dict:
    spec = config.load("configs/paper.toml", ["sim.horizon=3.0", f"sim.dtype='{dtype}'", "sim.trace_every=0"])
    res = jax.device_get(rollout_batch(config.stack([config.to_params(spec, c) for c in spec.sim.controllers]), spec.sim_config()))
    hexes = lambda x: [float(v).hex() for v in np.ravel(np.asarray(x, dtype=float))]  # noqa: E731
    out = {k: hexes(v) for k, v in res._asdict().items() if k not in ("trace", "metrics", "event_time")}
    out.update({f"metrics.{k}": hexes(v) for k, v in res.metrics.__dict__.items()})
    return out


def golden(dtype: str) -> dict:
    """The recorded values of ``dtype`` for this process's ISA class, as :func:`record` gives
    them (a test failure naming the recorder where the class has none)."""
    recorded = json.load(open(PATH))
    isa = xla.bits_class()
    if isa not in recorded:
        raise AssertionError(f"{PATH}: no golden values for the class {isa!r} (recorded: {sorted(recorded)}); "
                             "record them with tests/data/record_golden.py after the float64 validation tests pass")  # fmt: skip
    return {k: [float(x).hex() if isinstance(x, bool) else x for x in v] for k, v in recorded[isa][dtype].items()}


def mismatches(dtype: str) -> dict:
    """``{leaf: (computed, recorded)}`` for every leaf whose bits differ from the golden values."""
    got, gold = record(dtype), golden(dtype)
    return {k: (got.get(k), want) for k, want in gold.items() if got.get(k) != want}


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)  # for the float64 values (importing golden leaves the mode alone)
    recorded = json.load(open(PATH)) if os.path.exists(PATH) else {}
    recorded[xla.bits_class()] = {dtype: record(dtype) for dtype in ("float32", "float64")}
    with open(PATH, "w") as f:
        json.dump(dict(sorted(recorded.items())), f, indent=1)
    print(f"wrote {PATH} ({xla.bits_class()})")
