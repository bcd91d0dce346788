"""References: pure functions of time with analytic velocity, acceleration and jerk.

* ``step``: the paper's regulation task, a constant target from t = 0.
* ``min_jerk``: a quintic (minimum-jerk) transition from the start to the target over
  ``duration`` seconds, then constant; smooth, so the velocity error term of s starts at 0.
* ``circle``: ``c + r (cos wt, sin wt, 0)``, ``w = 2 pi / period`` (counter-clockwise from +x).
* ``helix``: the circle climbing at ``climb_rate`` (m/s).
* ``figure8``: the lemniscate of Gerono, ``c + r (sin wt, sin wt cos wt, 0)`` (a figure-eight
  through the centre, ``r`` wide in x, ``r / 2`` in y).
* ``lissajous``: ``c + r (sin(wt + delta), b sin(k wt), 0)`` with ``shape = (k, b, delta)``:
  ``(1, 1, pi/2)`` is the circle, ``(2, 1/2, 0)`` the figure-eight above, so a sweep can draw
  the shape as data (a grid or choice axis over ``reference.shape``) in one compiled rollout.
* ``waypoints``: min-jerk segments of ``segment_time`` seconds through the rows of
  ``waypoints`` (K x 3), then the last one held.

The yaw is ``reference.yaw`` (``yaw_mode = "constant"``) or the direction of the horizontal
velocity (``"tangent"``; where the vehicle would stand still, ``reference.yaw``).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax.numpy as jnp

from qjax.sim.params import Reference
from qjax.sim.rotations import V3, atan2

KINDS = ("step", "min_jerk", "circle", "helix", "figure8", "lissajous", "waypoints")
YAW_MODES = ("constant", "tangent")


class RefPoint(NamedTuple):
    position: V3  # m
    velocity: V3  # m/s
    acceleration: V3  # m/s^2
    yaw: Any  # rad
    jerk: V3 | None = None  # m/s^3


def _quintic(tau, duration):
    """Min-jerk profile s(tau) and its time derivatives (tau in [0, 1] over ``duration``)."""
    s = tau**3 * (10 - 15 * tau + 6 * tau**2)
    ds = 30 * tau**2 * (1 - tau) ** 2 / duration
    dds = 60 * tau * (1 - tau) * (1 - 2 * tau) / duration**2
    ddds = 60 * (1 - 6 * tau + 6 * tau**2) / duration**3
    return s, ds, dds, ddds


def _path(kind: str, ref: Reference, t) -> tuple[V3, V3, V3, V3]:
    z = jnp.zeros_like(ref.yaw)
    zero = V3(z, z, z)
    if kind == "step":
        return V3.of(ref.position), zero, zero, zero
    if kind == "min_jerk":
        start, target = V3.of(ref.start_position), V3.of(ref.position)
        inside = (t >= 0) & (t <= ref.duration)
        tau = jnp.clip(t / ref.duration, 0.0, 1.0)
        s, ds, dds, ddds = _quintic(tau, ref.duration)
        dp = target - start
        return start + dp * s, dp * ds, dp * dds, dp * jnp.where(inside, ddds, 0.0)
    if kind in ("circle", "helix", "figure8"):
        c, r = V3.of(ref.centre), ref.radius
        w = 2 * math.pi / ref.period
        cw, sw = jnp.cos(w * t), jnp.sin(w * t)
        if kind == "figure8":
            c2, s2 = jnp.cos(2 * w * t), jnp.sin(2 * w * t)  # y = r/2 sin 2wt
            pos = c + V3(r * sw, 0.5 * r * s2, z)
            vel = V3(r * w * cw, r * w * c2, z)
            acc = V3(-r * w**2 * sw, -2 * r * w**2 * s2, z)
            jerk = V3(-r * w**3 * cw, -4 * r * w**3 * c2, z)
            return pos, vel, acc, jerk
        climb = ref.climb_rate if kind == "helix" else z
        pos = c + V3(r * cw, r * sw, climb * t)
        vel = V3(-r * w * sw, r * w * cw, climb)
        acc = V3(-r * w**2 * cw, -r * w**2 * sw, z)
        jerk = V3(r * w**3 * sw, -r * w**3 * cw, z)
        return pos, vel, acc, jerk
    if kind == "lissajous":
        c, r = V3.of(ref.centre), ref.radius
        w = 2 * math.pi / ref.period
        k, b, delta = ref.shape[0], ref.shape[1], ref.shape[2]
        cx, sx = jnp.cos(w * t + delta), jnp.sin(w * t + delta)
        wy = k * w
        cy, sy = jnp.cos(wy * t), jnp.sin(wy * t)
        rb = r * b
        pos = c + V3(r * sx, rb * sy, z)
        vel = V3(r * w * cx, rb * wy * cy, z)
        acc = V3(-r * w**2 * sx, -rb * wy**2 * sy, z)
        jerk = V3(-r * w**3 * cx, -rb * wy**3 * cy, z)
        return pos, vel, acc, jerk
    if kind == "waypoints":
        pts = ref.waypoints  # (K, 3)
        k = pts.shape[0]
        seg = jnp.clip(jnp.floor(t / ref.segment_time), 0, k - 2).astype(jnp.int32)
        local = t - seg.astype(t.dtype) * ref.segment_time
        inside = (local >= 0) & (local <= ref.segment_time)
        tau = jnp.clip(local / ref.segment_time, 0.0, 1.0)
        s, ds, dds, ddds = _quintic(tau, ref.segment_time)
        onehot = (jnp.arange(k - 1) == seg).astype(pts.dtype)
        a = V3(*(onehot @ pts[:-1, i] for i in range(3)))
        b = V3(*(onehot @ pts[1:, i] for i in range(3)))
        dp = b - a
        return a + dp * s, dp * ds, dp * dds, dp * jnp.where(inside, ddds, 0.0)
    raise ValueError(f"reference.kind: unknown {kind!r}; allowed: {', '.join(KINDS)}")


def evaluate(kind: str, ref: Reference, t, yaw_mode: str = "constant") -> RefPoint:
    pos, vel, acc, jerk = _path(kind, ref, t)
    if kind == "min_jerk":
        s = _quintic(jnp.clip(t / ref.duration, 0.0, 1.0), ref.duration)[0]
        yaw = ref.start_yaw + s * (ref.yaw - ref.start_yaw)
    else:
        yaw = ref.yaw
    if yaw_mode == "tangent":
        moving = vel.x * vel.x + vel.y * vel.y > 1e-12
        yaw = jnp.where(moving, atan2(vel.y, vel.x), yaw)
    elif yaw_mode != "constant":
        raise ValueError(f"reference.yaw_mode: unknown {yaw_mode!r}; allowed: {', '.join(YAW_MODES)}")
    return RefPoint(pos, vel, acc, yaw, jerk)
