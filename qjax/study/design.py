"""Saltelli's design for Sobol' indices (``sampling = "saltelli"``): SALib's Sobol'-sequence
sampler over the unit cube, one group of dimensions per axis, mapped through each axis's
distribution; ``n (G + 2)`` draws for ``G`` axes. Below the sweep: it knows only distributions.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import ndtr, ndtri

from qjax.errors import ConfigError
from qjax.study import distributions as s

TWO_PI = 2 * math.pi


def _dims(dist, shape) -> int:
    size = int(np.prod(shape)) if shape else 1
    if isinstance(dist, s.Fixed):
        return 0
    if isinstance(dist, (s.Uniform, s.Normal, s.Relative)):
        return size
    if isinstance(dist, s.Horizontal):
        return 1 + (0 if isinstance(dist.magnitude, s.Fixed) else 1)
    if isinstance(dist, s.Disk):
        return 2 if dist.dist == "disk" else 3
    if isinstance(dist, s.Choice):
        return 1
    raise ConfigError(f'sampling = "saltelli": a {dist.dist} axis has no continuous distribution; use uniform, normal, relative, horizontal, disk, ball or choice')


def _scalar_ppf(dist, u, size_shape):
    """Inverse CDF of a scalar-or-componentwise distribution at ``u`` (same shape)."""
    if isinstance(dist, s.Uniform):
        lo, hi = (np.broadcast_to(np.asarray(v, float), size_shape) for v in (dist.low, dist.high))
        return lo + u * (hi - lo)
    mean, std = (np.broadcast_to(np.asarray(v, float), size_shape) for v in (dist.mean, dist.std))
    a = ndtr((np.broadcast_to(np.asarray(dist.low, float), size_shape) - mean) / np.where(std > 0, std, 1)) if dist.low is not None else 0.0
    b = ndtr((np.broadcast_to(np.asarray(dist.high, float), size_shape) - mean) / np.where(std > 0, std, 1)) if dist.high is not None else 1.0
    return mean + std * ndtri(np.clip(a + u * (b - a), 1e-16, 1 - 1e-16))


def axis_from_unit(dist, shape, base, u: np.ndarray) -> np.ndarray:
    """Values of one axis from its columns ``u`` (``(rows, dims)``) of the unit cube."""
    rows = u.shape[0]
    base = np.asarray(base, float)
    if isinstance(dist, s.Fixed):
        return np.broadcast_to(np.asarray(dist.value, float), (rows,) + shape).copy()
    if isinstance(dist, (s.Uniform, s.Normal)):
        return _scalar_ppf(dist, u.reshape((rows,) + shape), (rows,) + shape)
    if isinstance(dist, s.Relative):
        x = u.reshape((rows,) + shape)
        noise = dist.spread * (2 * x - 1) if dist.spread is not None else dist.std * ndtri(np.clip(x, 1e-16, 1 - 1e-16))
        return base * (1.0 + noise)
    if isinstance(dist, s.Horizontal):
        mag = np.full(rows, float(np.asarray(dist.magnitude.value, float))) if isinstance(dist.magnitude, s.Fixed) else _scalar_ppf(dist.magnitude, u[:, 1], (rows,))
        out = np.broadcast_to(base, (rows,) + shape).copy()
        out[:, 0], out[:, 1] = mag * np.cos(TWO_PI * u[:, 0]), mag * np.sin(TWO_PI * u[:, 0])
        return out
    if isinstance(dist, s.Disk):
        out = np.broadcast_to(base, (rows,) + shape).copy()
        if dist.dist == "disk":
            r = dist.radius * np.sqrt(u[:, 0])
            out[:, 0], out[:, 1] = r * np.cos(TWO_PI * u[:, 1]), r * np.sin(TWO_PI * u[:, 1])
        else:
            r, z, phi = dist.radius * np.cbrt(u[:, 0]), 1 - 2 * u[:, 1], TWO_PI * u[:, 2]
            rho = np.sqrt(np.clip(1 - z * z, 0, None))
            out[:, 0], out[:, 1], out[:, 2] = r * rho * np.cos(phi), r * rho * np.sin(phi), r * z
        return out
    vals = np.stack([np.broadcast_to(np.asarray(v, float), shape) for v in dist.values])
    k = np.minimum((u[:, 0] * len(vals)).astype(int), len(vals) - 1)
    return vals[k]


def problem(axes: dict) -> dict:
    """SALib's problem for a sweep's axes: one group of unit-cube dimensions per axis."""
    names, groups = [], []
    for path, (dist, shape) in axes.items():
        for j in range(_dims(dist, shape)):
            names.append(f"{path}[{j}]")
            groups.append(path)
    if not names:
        raise ConfigError('sampling = "saltelli": the sweep has no random axis')
    return {"num_vars": len(names), "names": names, "bounds": [[0.0, 1.0]] * len(names), "groups": groups}


def saltelli_rows(n: int, n_groups: int) -> int:
    return n * (n_groups + 2)


def saltelli_unit(axes: dict, n: int, seed: int) -> np.ndarray:
    """The whole Saltelli design on the unit cube (first-order and total indices only)."""
    from SALib.sample import sobol

    if n & (n - 1):
        raise ConfigError(f'n: sampling = "saltelli" needs a power of two (Sobol\' sequence balance), got {n}')
    return sobol.sample(problem(axes), n, calc_second_order=False, seed=seed)


def saltelli_values(axes: dict, base_of, n: int, seed: int, idx: np.ndarray) -> dict:
    """Draws ``idx`` of the Saltelli design, mapped through each axis's distribution."""
    u = saltelli_unit(axes, n, seed)[idx]
    out, col = {}, 0
    for path, (dist, shape) in axes.items():
        d = _dims(dist, shape)
        out[path] = axis_from_unit(dist, shape, base_of(path), u[:, col : col + d])
        col += d
    return out
