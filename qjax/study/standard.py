"""The map from a sweep's continuous axes to independent standard normals, and back.

Reliability methods work in standard-normal space U: the failure point nearest the origin is
the most likely failure, its distance is beta. Every continuous axis is an independent
isoprobabilistic map ``x = T(u)`` (Rosenblatt's, which for independent axes is each CDF followed
by the normal quantile):

* ``uniform`` / ``normal`` / ``relative``: one coordinate per component, ``x = F^-1(Phi(u))``
  (an untruncated normal is ``mean + std u`` exactly);
* ``horizontal``: the direction ``theta = 2 pi Phi(u_0)`` and, unless fixed, the magnitude
  ``F^-1(Phi(u_1))``;
* ``disk``: the radius ``R sqrt(Phi(u_0))`` and ``theta = 2 pi Phi(u_1)``; ``ball``: the radius
  ``R cbrt(Phi(u_0))``, ``cos(polar) = 1 - 2 Phi(u_1)`` and ``azimuth = 2 pi Phi(u_2)``.

These are the same laws the sweep draws from, so a standard normal ``u`` maps to a draw of the
sweep's distribution; the ordering of coordinates follows :mod:`qjax.study.design`. There are no
correlations (the sweep file has none), so no Nataf step. ``fixed`` axes have no coordinate; grid,
list and choice axes have no density to transform and are refused (condition on one value).

:meth:`Transform.forward` returns the values and their Jacobian ``dx/du`` (closed forms, tested
against central differences); :meth:`Transform.inverse` maps values back. Everything is float64
on the host; the rollout casts to the sweep's dtype.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import ndtr, ndtri

from qjax.errors import ConfigError
from qjax.study import distributions as s

TWO_PI = 2 * math.pi
EPS = 1e-300  # keeps quantiles of 0 and 1 finite
POLAR = {"horizontal": ("direction", "magnitude"), "disk": ("radius", "direction"), "ball": ("radius", "polar", "azimuth")}


def _pdf(u):
    return np.exp(-0.5 * u * u) / math.sqrt(TWO_PI)


def _arr(v, shape):
    return np.broadcast_to(np.asarray(v, float), shape)


def _marginal(dist, u, base=None):
    """``x = F^-1(Phi(u))`` and ``dx/du`` for a uniform, normal or relative law (``u`` elementwise)."""
    shape = u.shape
    if isinstance(dist, s.Uniform):
        lo, hi = _arr(dist.low, shape[1:]), _arr(dist.high, shape[1:])
        return lo + (hi - lo) * ndtr(u), (hi - lo) * _pdf(u)
    if isinstance(dist, s.Relative):
        b = _arr(base, shape[1:])
        if dist.spread is not None:
            return b * (1 + dist.spread * (2 * ndtr(u) - 1)), b * dist.spread * 2 * _pdf(u)
        return b * (1 + dist.std * u), b * dist.std * np.ones_like(u)
    mean, std = _arr(dist.mean, shape[1:]), _arr(dist.std, shape[1:])
    if dist.low is None and dist.high is None:
        return mean + std * u, std * np.ones_like(u)
    sd = np.where(std > 0, std, 1.0)
    a = ndtr((_arr(dist.low, shape[1:]) - mean) / sd) if dist.low is not None else np.zeros(shape[1:])
    b = ndtr((_arr(dist.high, shape[1:]) - mean) / sd) if dist.high is not None else np.ones(shape[1:])
    z = ndtri(np.clip(a + (b - a) * ndtr(u), EPS, 1 - 1e-16))
    return mean + std * z, std * (b - a) * _pdf(u) / np.maximum(_pdf(z), EPS)


def _marginal_inverse(dist, x, base=None):
    shape = x.shape
    if isinstance(dist, s.Uniform):
        lo, hi = _arr(dist.low, shape[1:]), _arr(dist.high, shape[1:])
        return ndtri(np.clip((x - lo) / np.where(hi > lo, hi - lo, 1.0), EPS, 1 - 1e-16))
    if isinstance(dist, s.Relative):
        b = _arr(base, shape[1:])
        noise = x / np.where(b != 0, b, 1.0) - 1
        if dist.spread is not None:
            return ndtri(np.clip((noise / max(dist.spread, EPS) + 1) / 2, EPS, 1 - 1e-16))
        return noise / max(dist.std, EPS)
    mean, std = _arr(dist.mean, shape[1:]), _arr(dist.std, shape[1:])
    if dist.low is None and dist.high is None:
        return (x - mean) / np.where(std > 0, std, 1.0)  # a zero-width component is dropped by the caller
    sd = np.where(std > 0, std, 1.0)
    a = ndtr((_arr(dist.low, shape[1:]) - mean) / sd) if dist.low is not None else np.zeros(shape[1:])
    b = ndtr((_arr(dist.high, shape[1:]) - mean) / sd) if dist.high is not None else np.ones(shape[1:])
    return ndtri(np.clip((ndtr((x - mean) / sd) - a) / (b - a), EPS, 1 - 1e-16))


def _angle(u):
    return TWO_PI * ndtr(u), TWO_PI * _pdf(u)


def _horizontal(dist, base, u):
    n = u.shape[0]
    theta, dtheta = _angle(u[:, 0])
    if isinstance(dist.magnitude, s.Fixed):
        mag, dmag = np.full(n, float(dist.magnitude.value)), None
    else:
        mag, dmag = _marginal(dist.magnitude, u[:, 1:2])
        mag, dmag = mag[:, 0], dmag[:, 0]
    x = np.broadcast_to(base, (n, base.size)).copy()
    x[:, 0], x[:, 1] = mag * np.cos(theta), mag * np.sin(theta)
    jac = np.zeros((n, base.size, u.shape[1]))
    jac[:, 0, 0], jac[:, 1, 0] = -mag * np.sin(theta) * dtheta, mag * np.cos(theta) * dtheta
    if dmag is not None:
        jac[:, 0, 1], jac[:, 1, 1] = np.cos(theta) * dmag, np.sin(theta) * dmag
    return x, jac


def _disk(dist, base, u):
    n, R = u.shape[0], dist.radius
    p, dp = ndtr(u[:, 0]), _pdf(u[:, 0])
    x = np.broadcast_to(np.where(np.arange(base.size) < (2 if dist.dist == "disk" else 3), 0.0, base), (n, base.size)).copy()
    jac = np.zeros((n, base.size, u.shape[1]))
    if dist.dist == "disk":
        r, dr = R * np.sqrt(p), R * dp / (2 * np.sqrt(np.maximum(p, EPS)))
        theta, dtheta = _angle(u[:, 1])
        x[:, 0], x[:, 1] = r * np.cos(theta), r * np.sin(theta)
        jac[:, 0, 0], jac[:, 1, 0] = dr * np.cos(theta), dr * np.sin(theta)
        jac[:, 0, 1], jac[:, 1, 1] = -r * np.sin(theta) * dtheta, r * np.cos(theta) * dtheta
        return x, jac
    r, dr = R * np.cbrt(p), R * dp / (3 * np.cbrt(np.maximum(p, EPS)) ** 2)
    z, dz = 1 - 2 * ndtr(u[:, 1]), -2 * _pdf(u[:, 1])
    rho = np.sqrt(np.clip(1 - z * z, 0, None))
    drho = -z / np.maximum(rho, 1e-300) * dz
    phi, dphi = _angle(u[:, 2])
    unit = np.stack([rho * np.cos(phi), rho * np.sin(phi), z], 1)
    x[:, :3] = r[:, None] * unit
    jac[:, :3, 0] = dr[:, None] * unit
    jac[:, :3, 1] = r[:, None] * np.stack([drho * np.cos(phi), drho * np.sin(phi), dz], 1)
    jac[:, :3, 2] = r[:, None] * np.stack([-rho * np.sin(phi) * dphi, rho * np.cos(phi) * dphi, np.zeros(n)], 1)
    return x, jac


def _polar_inverse(dist, base, x):
    if isinstance(dist, s.Horizontal):
        theta = np.mod(np.arctan2(x[:, 1], x[:, 0]), TWO_PI)
        cols = [ndtri(np.clip(theta / TWO_PI, EPS, 1 - 1e-16))]
        if not isinstance(dist.magnitude, s.Fixed):
            cols.append(_marginal_inverse(dist.magnitude, np.hypot(x[:, 0], x[:, 1])[:, None])[:, 0])
        return np.stack(cols, 1)
    if dist.dist == "disk":
        r, theta = np.hypot(x[:, 0], x[:, 1]), np.mod(np.arctan2(x[:, 1], x[:, 0]), TWO_PI)
        return np.stack([ndtri(np.clip((r / dist.radius) ** 2, EPS, 1 - 1e-16)), ndtri(np.clip(theta / TWO_PI, EPS, 1 - 1e-16))], 1)
    r = np.linalg.norm(x[:, :3], axis=1)
    z = np.where(r > 0, x[:, 2] / np.where(r > 0, r, 1), 0.0)
    phi = np.mod(np.arctan2(x[:, 1], x[:, 0]), TWO_PI)
    q = lambda p: ndtri(np.clip(p, EPS, 1 - 1e-16))  # noqa: E731
    return np.stack([q((r / dist.radius) ** 3), q((1 - z) / 2), q(phi / TWO_PI)], 1)


def active(dist, shape, base) -> np.ndarray:
    """The components of an elementwise axis that vary (a zero-width one has no coordinate)."""
    if isinstance(dist, s.Uniform):
        width = _arr(dist.high, shape) - _arr(dist.low, shape)
    elif isinstance(dist, s.Normal):
        width = _arr(dist.std, shape)
    else:
        width = (dist.spread if dist.spread is not None else dist.std) * np.abs(_arr(base, shape))
    return np.asarray(width > 0).ravel()


def dims(dist, shape, base=1.0) -> int:
    """Standard-normal coordinates of one axis (0 for a fixed one)."""
    if isinstance(dist, s.Fixed):
        return 0
    if isinstance(dist, (s.Uniform, s.Normal, s.Relative)):
        return int(active(dist, shape, base).sum())
    if isinstance(dist, s.Horizontal):
        return 1 + (0 if isinstance(dist.magnitude, s.Fixed) else 1)
    if isinstance(dist, s.Disk):
        return 2 if dist.dist == "disk" else 3
    raise ValueError(dist.dist)


class Transform:
    """``x = T(u)`` for the continuous axes of a sweep (``axes``: path -> (dist, shape),
    ``bases``: path -> the base value, read by relative, horizontal and disk axes)."""

    def __init__(self, axes: dict, bases: dict, source: str = "sweep"):
        self.axes, self.slices, self.active, self.names, col = {}, {}, {}, [], 0
        for path, (dist, shape) in axes.items():
            if isinstance(dist, (s.Grid, s.Choice)):
                raise ConfigError(f"{source}: axes.{path}: a {dist.dist} axis has no density to map to standard normals; reliability "
                                  "conditions on discrete axes: make it fixed (each value is its own question)")  # fmt: skip
            k = dims(dist, shape, bases[path])
            if k == 0:
                continue
            self.axes[path] = (dist, tuple(shape), np.asarray(bases[path], float))
            self.slices[path] = slice(col, col + k)
            if isinstance(dist, (s.Uniform, s.Normal, s.Relative)):
                self.active[path] = active(dist, shape, bases[path])
                self.names += [f"{path}[{j}]" for j in np.flatnonzero(self.active[path])]
            else:
                self.names += [f"{path}.{c}" for c in POLAR[dist.dist][:k]]
            col += k
        self.dim = col
        if not col:
            raise ConfigError(f"{source}: no continuous random axis: a failure probability needs at least one")

    def forward(self, u: np.ndarray) -> tuple[dict, dict]:
        """Values ``(n, *shape)`` per path and their Jacobians ``(n, size, k)`` w.r.t. the axis's own coordinates."""
        u = np.atleast_2d(np.asarray(u, float))
        xs, jacs = {}, {}
        for path, (dist, shape, base) in self.axes.items():
            ui = u[:, self.slices[path]]
            if isinstance(dist, s.Horizontal):
                x, jac = _horizontal(dist, base.ravel(), ui)
            elif isinstance(dist, s.Disk):
                x, jac = _disk(dist, base.ravel(), ui)
            else:
                on = self.active[path]
                full = np.zeros((len(u), on.size))
                full[:, on] = ui  # a zero-width component sits at u = 0: its only value
                x, d = _marginal(dist, full.reshape((-1,) + shape), base)
                x, d = x.reshape(len(u), -1), d.reshape(len(u), -1)
                jac = d[:, :, None] * np.eye(on.size)[None][:, :, on]
            xs[path], jacs[path] = x.reshape((len(u),) + shape), jac
        return xs, jacs

    def pullback(self, jacs: dict, grads: dict) -> np.ndarray:
        """``dg/du`` from ``dg/dx`` per path (the chain rule through :meth:`forward`'s Jacobians)."""
        n = next(iter(jacs.values())).shape[0]
        out = np.zeros((n, self.dim))
        for path, jac in jacs.items():
            out[:, self.slices[path]] = np.einsum("ns,nsk->nk", np.asarray(grads[path], float).reshape(n, -1), jac)
        return out

    def directions(self, jacs: dict, rows: int, dtype) -> dict:
        """The tangent in ``x`` of each standard-normal coordinate, per row (forward mode's
        counterpart of :meth:`pullback`): path -> ``(dim, rows, *shape)``, :meth:`forward`'s
        Jacobian columns, zero past its rows (padding) and for another axis's coordinates."""
        out = {}
        for path, jac in jacs.items():
            n, shape = jac.shape[0], self.axes[path][1]
            t = np.zeros((self.dim, rows, jac.shape[1]), dtype)
            t[self.slices[path], :n] = np.moveaxis(jac, 2, 0)
            out[path] = t.reshape((self.dim, rows) + shape)
        return out

    def inverse(self, xs: dict) -> np.ndarray:
        """The standard-normal point of values ``xs`` (one row per value)."""
        n = len(next(iter(xs.values())))
        u = np.zeros((n, self.dim))
        for path, (dist, shape, base) in self.axes.items():
            x = np.asarray(xs[path], float).reshape(n, -1)
            if isinstance(dist, (s.Horizontal, s.Disk)):
                u[:, self.slices[path]] = _polar_inverse(dist, base.ravel(), x)
            else:
                u[:, self.slices[path]] = _marginal_inverse(dist, x.reshape((n,) + shape), base).reshape(n, -1)[:, self.active[path]]
        return u
