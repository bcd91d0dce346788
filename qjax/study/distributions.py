"""The distributions of a sweep file's axes, and their reproducible draws (the bottom of the
study layer: it knows nothing of sweeps, folders or rollouts).

Draws are made on the host with NumPy's PCG64, in blocks of ``BLOCK`` samples: block ``b`` of
axis ``path`` has its own stream, seeded by ``(seed, crc32(path), b)``. A draw is therefore a pure
function of (seed, axis, sample index): the same seed gives the same draws whatever the chunk
size, device count or shard, a chunk draws only its own samples (memory does not grow with
``n``), raising ``n`` keeps the first draws, and adding an axis does not change the others.
"""

from __future__ import annotations

import math
import zlib
from typing import Annotated, Literal, Union

import numpy as np
from pydantic import Field, model_validator

from qjax.config import Finite, NonNegative, Positive
from qjax.schema import Section

Number = Finite


Value = Union[Finite, list[Finite], list[list[Finite]]]


class _Dist(Section):
    pass


class Fixed(_Dist):
    dist: Literal["fixed"]
    value: Value


class Uniform(_Dist):
    dist: Literal["uniform"]
    low: Value
    high: Value

    @model_validator(mode="after")
    def _order(self):
        low, high = np.asarray(self.low, float), np.asarray(self.high, float)
        if np.any(low > high):
            raise ValueError("high: must be >= low")
        with np.errstate(over="ignore"):
            if not np.all(np.isfinite(high - low)):  # numpy draws low + (high - low) u: [-1e308, 1e308] was its OverflowError
                raise ValueError(f"high: high - low must be a finite float64 (at most {np.finfo(float).max:.4g}), got {low.tolist()} to {high.tolist()}")
        return self


class Normal(_Dist):
    dist: Literal["normal"]
    mean: Value
    std: Value
    low: Value | None = None
    high: Value | None = None

    @model_validator(mode="after")
    def _std(self):
        if np.any(np.asarray(self.std, float) < 0):
            raise ValueError("std: must be >= 0")
        if self.low is not None and self.high is not None:
            try:
                crossed = np.any(np.asarray(self.low, float) >= np.asarray(self.high, float))
            except ValueError:
                raise ValueError("high: low and high must have the same shape") from None
            if crossed:
                raise ValueError("high: the truncation needs low < high")
        point = np.asarray(self.std, float) == 0  # every draw is the mean: it was drawn outside a truncation that excludes it
        mean = np.asarray(self.mean, float)
        outside = (self.low is not None and np.any(point & (mean < np.asarray(self.low, float)))) or (
            self.high is not None and np.any(point & (mean > np.asarray(self.high, float))))
        if outside:
            raise ValueError(f"std: 0 puts every draw at the mean, {mean.tolist()}, outside the truncation [{self.low}, {self.high}]")
        return self


Magnitude = Annotated[Union[Fixed, Uniform, Normal], Field(discriminator="dist")]


class Horizontal(_Dist):
    dist: Literal["horizontal"]
    magnitude: Magnitude


class Disk(_Dist):
    dist: Literal["disk", "ball"]
    radius: Positive


class Relative(_Dist):
    dist: Literal["relative"]
    spread: NonNegative | None = None  # uniform +- spread
    std: NonNegative | None = None  # or normal

    @model_validator(mode="after")
    def _one(self):
        if (self.spread is None) == (self.std is None):
            raise ValueError("spread: give exactly one of spread (uniform) or std (normal)")
        return self


class Grid(_Dist):
    dist: Literal["grid", "list"]
    values: list[Value] | None = None
    # at most a million points (num = 1e9 was an 8 GB linspace, and the machine ran out of memory)
    linspace: tuple[Finite, Finite, Annotated[int, Field(strict=True, ge=1, le=1_000_000)]] | None = None

    @model_validator(mode="after")
    def _one(self):
        if (self.values is None) == (self.linspace is None):
            raise ValueError("values: give exactly one of values or linspace = [start, stop, num]")
        if self.values is not None and not self.values:
            raise ValueError("values: must not be empty")
        return self

    def points(self) -> list:
        if self.values is not None:
            return list(self.values)
        a, b, num = self.linspace
        return list(np.linspace(a, b, num))


class Choice(_Dist):
    dist: Literal["choice"]
    values: list[Value] = Field(min_length=1)
    weights: list[NonNegative] | None = None

    @model_validator(mode="after")
    def _weights(self):
        if self.weights is not None:
            if len(self.weights) != len(self.values):
                raise ValueError(f"weights: needs one weight per value ({len(self.values)}), got {len(self.weights)}")
            if sum(self.weights) <= 0:
                raise ValueError("weights: at least one weight must be > 0")
        return self


Dist = Annotated[Union[Fixed, Uniform, Normal, Horizontal, Disk, Relative, Grid, Choice], Field(discriminator="dist")]


def get_path(p, path: str):
    """The leaf of a params pytree at a dotted path (``wind.force``)."""
    node = p
    for part in path.split("."):
        node = getattr(node, part)
    return node


BLOCK = 1024  # samples per random stream (a constant: changing it changes every draw)


def stream(seed: int, path: str, *counter: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(path.encode()), *counter])


def _normal(rng, mean, std, low, high, size):
    mean, std = np.asarray(mean, float), np.asarray(std, float)
    if low is None and high is None:
        return mean + std * rng.standard_normal(size)
    from scipy.special import log_ndtr, ndtri_exp  # noqa: PLC0415  (scipy only for truncated normals)

    s = np.where(std > 0, std, 1)
    lo = np.broadcast_to(-np.inf if low is None else (np.asarray(low, float) - mean) / s, size)
    hi = np.broadcast_to(np.inf if high is None else (np.asarray(high, float) - mean) / s, size)
    # inverse CDF in log space, on the lower tail (an interval above the mean is mirrored), so an
    # interval far out in a tail (150 sigma) still draws inside it instead of at +-inf
    flip = lo > 0
    a, b = np.where(flip, -hi, lo), np.where(flip, -lo, hi)
    la, lb = log_ndtr(a), log_ndtr(b)
    u = rng.uniform(0.0, 1.0, size)
    log_p = lb + np.log1p(-(1 - u) * -np.expm1(la - lb))  # log(Phi(a) + u (Phi(b) - Phi(a)))
    z = np.clip(ndtri_exp(log_p), a, b)
    return mean + std * np.where(flip, -z, z)


def _scalar(rng, d, size):
    if isinstance(d, Fixed):
        return np.full(size, float(d.value))
    if isinstance(d, Uniform):
        return rng.uniform(float(d.low), float(d.high), size)
    return _normal(rng, d.mean, d.std, d.low, d.high, size)


def _probabilities(weights) -> np.ndarray:
    """Weights over their sum; scaled by the largest first where the sum overflows (1e308 twice
    made every probability 0, and numpy's choice refused them)."""
    w = np.asarray(weights, float)
    total = np.sum(w)
    if not np.isfinite(total):
        w = w / w.max()
        total = np.sum(w)
    return w / total


def draw_values(rng, dist, shape: tuple[int, ...], base, total: int) -> np.ndarray:
    """``total`` draws of one random axis from one stream."""
    size = (total,) + shape
    base = np.asarray(base, float)
    if isinstance(dist, Fixed):
        return np.broadcast_to(np.asarray(dist.value, float), size).copy()
    if isinstance(dist, Uniform):
        return rng.uniform(np.broadcast_to(np.asarray(dist.low, float), shape), np.broadcast_to(np.asarray(dist.high, float), shape), size)
    if isinstance(dist, Normal):
        return _normal(rng, dist.mean, dist.std, dist.low, dist.high, size)
    if isinstance(dist, Relative):
        noise = rng.uniform(-dist.spread, dist.spread, size) if dist.spread is not None else dist.std * rng.standard_normal(size)
        return base * (1.0 + noise)
    if isinstance(dist, Horizontal):
        theta = rng.uniform(0.0, 2 * math.pi, total)
        mag = _scalar(rng, dist.magnitude, total)
        out = np.broadcast_to(base, size).copy()
        out[:, 0], out[:, 1] = mag * np.cos(theta), mag * np.sin(theta)
        return out
    if isinstance(dist, Disk):
        out = np.broadcast_to(base, size).copy()
        if dist.dist == "disk":
            r = dist.radius * np.sqrt(rng.uniform(0.0, 1.0, total))
            theta = rng.uniform(0.0, 2 * math.pi, total)
            out[:, 0], out[:, 1] = r * np.cos(theta), r * np.sin(theta)
        else:
            v = rng.standard_normal((total, 3))
            v /= np.linalg.norm(v, axis=1, keepdims=True)
            out[:, :3] = v * (dist.radius * np.cbrt(rng.uniform(0.0, 1.0, total)))[:, None]
        return out
    if isinstance(dist, Choice):
        vals = np.stack([np.broadcast_to(np.asarray(v, float), shape) for v in dist.values])
        w = None if dist.weights is None else _probabilities(dist.weights)
        return vals[rng.choice(len(vals), size=total, p=w)]
    raise TypeError(f"not a random axis: {dist!r}")


def draw_axis(path: str, dist, shape: tuple[int, ...], base, total: int, seed: int, start: int = 0) -> np.ndarray:
    """Draws ``start .. start + total - 1`` (``(total, *shape)``) of one random axis, assembled
    from the per-block streams (the same values whatever ``start`` and ``total`` cut out)."""
    if total <= 0:
        return np.zeros((0,) + shape)
    first, last = start // BLOCK, (start + total - 1) // BLOCK
    blocks = [draw_values(stream(seed, path, b), dist, shape, base, BLOCK) for b in range(first, last + 1)]
    out = np.concatenate(blocks) if len(blocks) > 1 else blocks[0]
    return out[start - first * BLOCK : start - first * BLOCK + total]


def redraw_value(seed: int, path: str, dist, shape: tuple[int, ...], base, sample: int, attempt: int) -> np.ndarray:
    """Draw ``attempt`` (1, 2, ...) of one sample of a random axis, from a stream of its own:
    independent of the first draws and of every other sample (``on_invalid = "resample"``)."""
    return draw_values(stream(seed, path, 2**32 - 1, sample, attempt), dist, shape, base, 1)[0]
