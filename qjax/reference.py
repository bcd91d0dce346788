"""References: pure functions of time giving position, velocity, acceleration and yaw.

* ``step``: the paper's regulation task, a constant target from t = 0.
* ``min_jerk``: a quintic (minimum-jerk) transition from the start to the target over
  ``duration`` seconds, then constant; smooth, so the velocity error term of s starts at 0.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from qjax.params import Reference

KINDS = ("step", "min_jerk")


class RefPoint(NamedTuple):
    position: jnp.ndarray  # (3,) m
    velocity: jnp.ndarray  # (3,) m/s
    acceleration: jnp.ndarray  # (3,) m/s^2
    yaw: jnp.ndarray  # () rad


def evaluate(kind: str, ref: Reference, t) -> RefPoint:
    if kind == "step":
        z = jnp.zeros_like(ref.position)
        return RefPoint(ref.position, z, z, ref.yaw)
    if kind == "min_jerk":
        tau = jnp.clip(t / ref.duration, 0.0, 1.0)
        s = tau**3 * (10 - 15 * tau + 6 * tau**2)
        ds = 30 * tau**2 * (1 - tau) ** 2 / ref.duration
        dds = 60 * tau * (1 - tau) * (1 - 2 * tau) / ref.duration**2
        dp = ref.position - ref.start_position
        yaw = ref.start_yaw + s * (ref.yaw - ref.start_yaw)
        return RefPoint(ref.start_position + s * dp, ds * dp, dds * dp, yaw)
    raise ValueError(f"reference.kind: unknown {kind!r}; allowed: {', '.join(KINDS)}")
