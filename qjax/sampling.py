"""Sweep files: distributions over dotted paths into the params pytree, drawn reproducibly.

A sweep file (TOML) names a base run config, the number of draws, a seed, the controllers to
compare (paired: every controller sees the same draws) and one distribution per swept
parameter path (``"wind.force"``, ``"vehicle.com"``, ``"gains.k_pxy"`` = ``controller.gains.k_pxy``).

Distributions (``dist = ...``):

* ``fixed``: ``value``
* ``uniform``: ``low``, ``high`` (scalars or per component: a box)
* ``normal``: ``mean``, ``std``, optional ``low`` / ``high`` truncation (rejection-free: inverse CDF)
* ``horizontal``: a direction uniform on the circle in the x-y plane and a ``magnitude``
  distribution (fixed, uniform or normal); z keeps the base value (for wind forces)
* ``disk``: uniform in the x-y disk of ``radius`` (z keeps the base); ``ball``: uniform in the
  3-D ball (for CoM offsets)
* ``relative``: the base value times ``1 + U(-spread, spread)`` (or ``1 + N(0, std)``)
* ``grid`` / ``list``: explicit ``values`` or ``linspace = [start, stop, num]``; all grid axes
  form a Cartesian product and ``n`` draws of the random axes are made per grid cell
* ``choice``: one of ``values`` at random (optional ``weights``)

Draws are made on the host with NumPy's PCG64, one stream per axis seeded by ``(seed, crc32(path))``:
the same seed gives the same draws whatever the chunk size or device count, and adding an axis
does not change the draws of the others.
"""

from __future__ import annotations

import difflib
import hashlib
import itertools
import json
import math
import zlib
from pathlib import Path
from typing import Annotated, Literal, Union

import jax
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from qjax import config
from qjax.config import ConfigError, Finite, NonNegative, Positive, format_validation_error
from qjax.params import Params

Number = Finite
Value = Union[Finite, list[Finite], list[list[Finite]]]
ALIASES = {"gains.": "controller.gains."}
FROZEN = {"controller.adapt_z", "controller.adapt_xy", "controller.adapt_com"}  # set by `controllers`


class _Dist(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Fixed(_Dist):
    dist: Literal["fixed"]
    value: Value


class Uniform(_Dist):
    dist: Literal["uniform"]
    low: Value
    high: Value

    @model_validator(mode="after")
    def _order(self):
        if np.any(np.asarray(self.low, float) > np.asarray(self.high, float)):
            raise ValueError("high: must be >= low")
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
    linspace: tuple[Finite, Finite, Annotated[int, Field(strict=True, ge=1)]] | None = None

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


Dist = Annotated[Union[Fixed, Uniform, Normal, Horizontal, Disk, Relative, Grid, Choice], Field(discriminator="dist")]


class SweepSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    base: str = "configs/paper.toml"  # run config, relative to the sweep file (or the cwd)
    set: dict[str, object] = {}  # overrides of the base config, KEY = VALUE
    n: Annotated[int, Field(strict=True, gt=0)]  # draws (per grid cell when there are grid axes)
    seed: Annotated[int, Field(strict=True, ge=0)] = 0
    horizon: Positive | None = None  # s, overrides sim.horizon
    settle_tol: Positive | None = None  # m, overrides sim.settle_tol
    controllers: tuple[config.ControllerName, ...] = ("adaptive", "non_adaptive")
    keep_traces: Annotated[int, Field(strict=True, ge=0)] = 8  # rollouts per controller with traces
    trace_every: Annotated[int, Field(strict=True, ge=1)] = 20  # steps between trace samples
    chunk_size: Annotated[int, Field(strict=True, ge=1)] | None = None  # draws per chunk (default: memory)
    memory_budget_mb: Positive = 1024.0
    heatmap: tuple[str, str] | None = None  # report axes (sampled paths or columns); default: first two
    axes: dict[str, Dist] = {}

    @model_validator(mode="after")
    def _controllers(self):
        if not self.controllers:
            raise ValueError("controllers: needs at least one of " + ", ".join(config.CONTROLLERS))
        return self


# ----------------------------------------------------------------------------- paths


def canonical(path: str) -> str:
    for short, full in ALIASES.items():
        if path.startswith(short):
            return full + path[len(short):]
    return path


def leaf_paths(p: Params) -> dict[str, tuple[int, ...]]:
    """Every swept-able dotted path of a params pytree and its per-rollout shape."""
    out = {}
    for keypath, leaf in jax.tree_util.tree_flatten_with_path(p)[0]:
        name = ".".join(k.name for k in keypath)
        if name not in FROZEN:
            out[name] = tuple(np.shape(leaf))
    return out


def get_path(p: Params, path: str):
    node = p
    for part in path.split("."):
        node = getattr(node, part)
    return node


def component_names(path: str, shape: tuple[int, ...]) -> list[str]:
    """Column names of a leaf: ``mass``; ``com.x, com.y, com.z``; ``inertia.xx ...``."""
    axes = "xyz"
    if shape == ():
        return [path]
    if len(shape) == 1:
        return [f"{path}.{axes[i]}" for i in range(shape[0])]
    return [f"{path}.{axes[i]}{axes[j]}" for i in range(shape[0]) for j in range(shape[1])]


# ----------------------------------------------------------------------------- loading


class Sweep:
    """A validated sweep: the spec, its base run config and the canonical axis paths."""

    def __init__(self, spec: SweepSpec, run: config.RunSpec, source: str, text: str):
        self.spec = spec
        self.run = run
        self.source = source
        self.text = text
        self.base_params = config.to_params(run, spec.controllers[0])
        shapes = leaf_paths(self.base_params)
        self.axes: dict[str, tuple[Dist, tuple[int, ...]]] = {}
        for raw, dist in spec.axes.items():
            path = canonical(raw)
            if path not in shapes:
                near = difflib.get_close_matches(path, list(shapes), n=2)
                hint = f" (did you mean {' or '.join(near)}?)" if near else ""
                raise ConfigError(f"{source}: axes.{raw}: unknown parameter path{hint}; allowed: {', '.join(sorted(shapes))}")
            if path in self.axes:
                raise ConfigError(f"{source}: axes.{raw}: given twice")
            _check_shape(source, raw, dist, shapes[path])
            self.axes[path] = (dist, shapes[path])
        self.grid_axes = [p for p, (d, _) in self.axes.items() if isinstance(d, Grid)]
        cells = [len(self.axes[p][0].points()) for p in self.grid_axes]
        self.n_cells = int(np.prod(cells)) if cells else 1
        self.n_samples = spec.n * self.n_cells

    @property
    def digest(self) -> str:
        """Hash of what determines the results (resolved sweep and base config)."""
        blob = json.dumps({"sweep": self.spec.model_dump(mode="json"), "run": self.run.model_dump(mode="json")}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def with_sim(self, **changes) -> "Sweep":
        """The same sweep with ``sim`` settings of the base run config changed (e.g. dtype)."""
        raw = self.run.model_dump(mode="json")
        raw["sim"] = {**raw["sim"], **changes}
        return Sweep(self.spec, config.validate(raw, self.source), self.source, self.text)

    def sim_config(self, trace_every: int = 0):
        return self.run.sim_config(trace_every=trace_every)


def _check_shape(source, raw, dist, shape):
    where = f"{source}: axes.{raw}"
    if isinstance(dist, (Horizontal, Disk)):
        if len(shape) != 1 or shape[0] < (3 if dist.dist == "ball" else 2):
            raise ConfigError(f"{where}: dist = {dist.dist!r} needs a vector parameter, this one has shape {shape}")
    values = []
    if isinstance(dist, Fixed):
        values = [dist.value]
    elif isinstance(dist, Uniform):
        values = [dist.low, dist.high]
    elif isinstance(dist, Normal):
        values = [v for v in (dist.mean, dist.std, dist.low, dist.high) if v is not None]
    elif isinstance(dist, (Grid, Choice)):
        values = dist.points() if isinstance(dist, Grid) else dist.values
    for v in values:
        try:
            np.broadcast_to(np.asarray(v, float), shape)
        except ValueError:
            raise ConfigError(f"{where}: value {v!r} does not fit the parameter's shape {shape}") from None


def load(path: str | Path, overrides: dict | None = None, files: list | tuple = ()) -> Sweep:
    """Read and validate a sweep file (``overrides``: top-level keys such as ``n``, ``seed``;
    ``files``: TOML files merged into the base run config, e.g. tuned gains)."""
    path = Path(path)
    raw = config.read_toml(path)
    raw.update({k: v for k, v in (overrides or {}).items() if v is not None})
    try:
        spec = SweepSpec.model_validate(raw)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, str(path))) from None
    base = Path(spec.base)
    if not base.is_absolute() and not base.is_file() and (path.parent / base).is_file():
        base = path.parent / base
    sets = [f"{k}={json.dumps(v)}" for k, v in spec.set.items()]
    if spec.horizon is not None:
        sets.append(f"sim.horizon={spec.horizon}")
    if spec.settle_tol is not None:
        sets.append(f"sim.settle_tol={spec.settle_tol}")
    sets.append(f"sim.controllers={json.dumps(list(spec.controllers))}")
    run = config.load(base, sets, files)
    return Sweep(spec, run, str(path), path.read_text())


# ----------------------------------------------------------------------------- drawing


def _rng(seed: int, path: str) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(path.encode())])


def _normal(rng, mean, std, low, high, size):
    mean, std = np.asarray(mean, float), np.asarray(std, float)
    if low is None and high is None:
        return mean + std * rng.standard_normal(size)
    from scipy.special import ndtr, ndtri  # noqa: PLC0415  (scipy only for truncated normals)

    lo = -np.inf if low is None else (np.asarray(low, float) - mean) / np.where(std > 0, std, 1)
    hi = np.inf if high is None else (np.asarray(high, float) - mean) / np.where(std > 0, std, 1)
    u = rng.uniform(ndtr(lo), ndtr(hi), size)
    return mean + std * ndtri(u)


def _scalar(rng, d, size):
    if isinstance(d, Fixed):
        return np.full(size, float(d.value))
    if isinstance(d, Uniform):
        return rng.uniform(float(d.low), float(d.high), size)
    return _normal(rng, d.mean, d.std, d.low, d.high, size)


def draw_axis(path: str, dist, shape: tuple[int, ...], base, total: int, seed: int) -> np.ndarray:
    """``total`` draws (``(total, *shape)``) of one random axis."""
    rng = _rng(seed, path)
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
        w = None if dist.weights is None else np.asarray(dist.weights, float) / np.sum(dist.weights)
        return vals[rng.choice(len(vals), size=total, p=w)]
    raise TypeError(f"not a random axis: {dist!r}")


def draw(sweep: Sweep) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """All draws: ``{path: (n_samples, *shape)}`` and the grid-cell index of every sample.

    Samples are ordered cell-major: sample ``i`` lies in grid cell ``i // n``.
    """
    n, total = sweep.spec.n, sweep.n_samples
    values: dict[str, np.ndarray] = {}
    cell = np.arange(total) // n
    if sweep.grid_axes:
        grids = [sweep.axes[p][0].points() for p in sweep.grid_axes]
        combos = list(itertools.product(*grids))
        for j, path in enumerate(sweep.grid_axes):
            shape = sweep.axes[path][1]
            pts = np.stack([np.broadcast_to(np.asarray(c[j], float), shape) for c in combos])
            values[path] = pts[cell]
    for path, (dist, shape) in sweep.axes.items():
        if path in values:
            continue
        values[path] = draw_axis(path, dist, shape, get_path(sweep.base_params, path), total, sweep.spec.seed)
    return values, cell


def sample_columns(values: dict[str, np.ndarray], shapes: dict[str, tuple[int, ...]]) -> dict[str, np.ndarray]:
    """Flatten draws into named columns (``wind.force.x`` ...) plus the norm of vector axes."""
    cols = {}
    for path, arr in values.items():
        shape = shapes[path]
        flat = arr.reshape(arr.shape[0], -1)
        for j, name in enumerate(component_names(path, shape)):
            cols[name] = flat[:, j]
        if len(shape) == 1:
            cols[f"{path}.norm"] = np.linalg.norm(arr, axis=1)
    return cols
