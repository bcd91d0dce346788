"""Re-record tests/data/paper_golden.json (the paper case, 3 s, every scenario off) after a
jax / jaxlib / numpy version bump: ``python3 tests/data/record_golden.py``. Check first that the
float64 validation tests still pass (they hold the physics), then commit the file with the bump."""

import json
import os

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from qjax import config  # noqa: E402
from qjax.rollout import rollout_batch  # noqa: E402


def record(dtype: str) -> dict:
    spec = config.load("configs/paper.toml", ["sim.horizon=3.0", f"sim.dtype='{dtype}'", "sim.trace_every=0"])
    res = jax.device_get(rollout_batch(config.stack([config.to_params(spec, c) for c in spec.sim.controllers]), spec.sim_config()))
    hexes = lambda x: [float(v).hex() for v in np.ravel(np.asarray(x, dtype=float))]  # noqa: E731
    out = {k: hexes(v) for k, v in res._asdict().items() if k not in ("trace", "metrics", "event_time")}
    out.update({f"metrics.{k}": hexes(v) for k, v in res.metrics.__dict__.items()})
    return out


if __name__ == "__main__":
    path = os.path.join(os.path.dirname(__file__), "paper_golden.json")
    with open(path, "w") as f:
        json.dump({dtype: record(dtype) for dtype in ("float32", "float64")}, f, indent=1)
    print(f"wrote {path}")
