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

Draws are made on the host with NumPy's PCG64, in blocks of ``BLOCK`` samples: block ``b`` of
axis ``path`` has its own stream, seeded by ``(seed, crc32(path), b)``. A draw is therefore a pure
function of (seed, axis, sample index): the same seed gives the same draws whatever the chunk
size, device count or shard, a chunk draws only its own samples (memory does not grow with
``n``), raising ``n`` keeps the first draws, and adding an axis does not change the others.

Drawn values must satisfy the same constraints as a config (positive masses, gains and
coefficients, a positive-definite inertia about the centre of mass, ...). A distribution whose
support crosses one is refused when the sweep is loaded, unless the sweep names a policy:
``on_invalid = "resample"`` redraws an invalid sample (its random axes, from streams of their
own: the result is the distribution conditioned on validity) and ``"reject"`` keeps it in the
table with status ``rejected`` and no metrics. The report states the count.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import math
from pathlib import Path
from typing import Annotated, Literal

import jax
import numpy as np
from pydantic import Field, ValidationError, model_validator

from qjax import config, rollout
from qjax.config import Positive, Word32, format_validation_error
from qjax.controllers import registry, spec_of
from qjax.errors import ConfigError, HorizonTooShort
from qjax.schema import Section
from qjax.sim.params import Params
from qjax.study import constraints, design
from qjax.study.distributions import (  # noqa: F401
    BLOCK,
    Choice,
    Disk,
    Dist,
    Fixed,
    Grid,
    Horizontal,
    Magnitude,
    Normal,
    Number,
    Relative,
    Uniform,  # fmt: skip
    Value,
    draw_axis,
    get_path,
    redraw_value,
)

FROZEN = {"controller.adapt_z", "controller.adapt_xy", "controller.adapt_com", "noise.seed", "noise.sample", "vehicle.rotor_spin",
          "controller.geometric.lee_frame"}  # set by the sweep, or a choice of the config (geometric.desired_frame)
# a swept path under one of these prefixes compiles its scenario in (see qjax.sim.scenarios)
FEATURE_OF = {
    "wind.air_velocity": "air", "wind.drag_": "air", "wind.step_": "air", "wind.turbulence.": "turbulence",
    "wind.gust.": "gust", "sensors.": "sensors", "actuator.tau_m": "motor_lag", "actuator.effectiveness": "rotor_fault",
    "actuator.fault_time": "rotor_fault", "actuator.delay_steps": "max_delay", "sensors.delay_steps": "max_measurement_delay",
    "vehicle.rotor_dir": "rotors", "vehicle.rotor_drag": "rotor_aero", "vehicle.induced_inflow": "rotor_aero",
    "vehicle.translational_lift": "rotor_aero", "vehicle.flapping": "rotor_aero", "vehicle.parasitic_drag": "rotor_aero",
}  # fmt: skip


class SweepSpec(Section):
    base: str = "../configs/paper.toml"  # run config, relative to the sweep file
    set: dict[str, object] = {}  # overrides of the base config, KEY = VALUE
    n: Annotated[int, Field(strict=True, gt=0)]  # draws (per grid cell when there are grid axes)
    seed: Word32 = 0  # the rollouts' noise key is (seed, sample index)
    horizon: Positive | None = None  # s, overrides sim.horizon
    settle_tol: Positive | None = None  # m, overrides sim.settle_tol
    final_window: Positive | None = None  # s, overrides sim.final_window (window metrics)
    # convergence: settled at the end, final-window max |e| <= tol, or a [[requirement]]'s robustness > 0
    criterion: Annotated[str, Field(strict=True, pattern=r"^(settled|bounded|requirement:[A-Za-z_][A-Za-z0-9_]*)$")] = "settled"
    requirement: tuple[dict, ...] = ()  # [[requirement]] tables added to the base config's (name, formula, temperature)
    controllers: tuple[config.ControllerName, ...] = ("adaptive", "non_adaptive")
    reference_controller: config.ControllerName | None = None  # the report's paired differences are against it (default: the first)
    keep_traces: Annotated[int, Field(strict=True, ge=0)] = 8  # rollouts per controller with traces
    trace_every: Annotated[int, Field(strict=True, ge=1)] = 20  # steps between trace samples
    chunk_size: Annotated[int, Field(strict=True, ge=1)] | None = None  # draws per chunk (default: memory)
    memory_budget_mb: Positive = 1024.0
    heatmap: tuple[str, str] | None = None  # report axes (sampled paths or columns); default: first two
    on_invalid: Literal["error", "resample", "reject"] = "error"  # drawn values that break a constraint
    sampling: Literal["random", "saltelli"] = "random"  # saltelli: Sobol'-index design, n (axes + 2) draws
    # > 0: gradient sensitivity on the first draws, one batch through value_and_grad (its size bounds the memory)
    sensitivity_draws: Annotated[int, Field(strict=True, ge=0, le=4096)] = 0
    sensitivity_metric: Literal["ise", "final_position_error", "final_window_rms", "peak_tilt"] = "ise"
    axes: dict[str, Dist] = {}

    @model_validator(mode="after")
    def _controllers(self):
        config.check_controllers(self.controllers)
        if self.reference_controller is not None and self.reference_controller not in self.controllers:
            raise ValueError(f"reference_controller: {self.reference_controller!r} is not in controllers ({', '.join(self.controllers)})")
        return self


# ----------------------------------------------------------------------------- paths


def aliases() -> dict[str, str]:
    """A gains table's config name as a path prefix (``pid.k_p`` = ``controller.pid.k_p``,
    ``l1.a_s`` = ``controller.plugins.l1.a_s`` for a plug-in law's table)."""
    return {f"{t}.": law.table_path(t) + "." for t, (law, _) in registry().tables().items()}


def canonical(path: str) -> str:
    for short, full in aliases().items():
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


ROW_NAMES = {p: ("position", "velocity", "attitude", "rates") for p in ("sensors.noise_std", "sensors.bias", "sensors.bias_walk")}


def component_names(path: str, shape: tuple[int, ...]) -> list[str]:
    """Column names of a leaf: ``mass``; ``com.x, com.y, com.z``; ``inertia.xx ...``;
    ``sensors.noise_std.attitude.x``; indices where x, y, z do not fit."""
    axes = lambda n: "xyz" if n <= 3 else [str(i) for i in range(n)]  # noqa: E731
    if shape == ():
        return [path]
    if len(shape) == 1:
        return [f"{path}.{a}" for a in axes(shape[0])]
    rows = ROW_NAMES.get(path, axes(shape[0]))
    sep = "." if path in ROW_NAMES else ""
    return [f"{path}.{r}{sep}{c}" for r in rows for c in axes(shape[1])]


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
            if path not in shapes and path.startswith(gain_tables()):
                raise ConfigError(f"{source}: axes.{raw}: has no effect on any rollout: none of the sweep's controllers ({', '.join(spec.controllers)}) reads it")
            if path not in shapes:
                near = difflib.get_close_matches(path, list(shapes), n=2)
                hint = f" (did you mean {' or '.join(near)}?)" if near else ""
                raise ConfigError(f"{source}: axes.{raw}: unknown parameter path{hint}; allowed: {', '.join(sorted(shapes))}")
            if path in self.axes:
                raise ConfigError(f"{source}: axes.{raw}: given twice")
            _check_shape(source, raw, dist, shapes[path])
            _check_integer(source, raw, path, dist, run.sim_config().n_steps)
            self.axes[path] = (dist, shapes[path])
        self.grid_axes = [p for p, (d, _) in self.axes.items() if isinstance(d, Grid)]
        self.grid_sizes = [len(self.axes[p][0].points()) for p in self.grid_axes]
        self.n_cells = math.prod(self.grid_sizes)
        self.n_samples = spec.n * self.n_cells
        if spec.sampling == "saltelli":
            if self.grid_axes:
                raise ConfigError(f'{source}: sampling: "saltelli" draws every axis from its distribution; grid axes ({", ".join(self.grid_axes)}) are not allowed')
            if spec.on_invalid == "resample":
                raise ConfigError(f'{source}: on_invalid: "resample" would break the Saltelli design; use "error" or "reject"')
            design.problem(self.axes)  # every axis has a unit-cube form
            if spec.n & (spec.n - 1):
                raise ConfigError(f"{source}: n: sampling = \"saltelli\" needs a power of two, got {spec.n}")
            self.n_samples = design.saltelli_rows(spec.n, len(self.axes))
        if self.n_samples > 2**32:  # a draw's index is the second uint32 word of its noise key: past it, keys would repeat
            raise ConfigError(f"{source}: n: {self.n_samples} draws (n = {spec.n}, {self.n_cells} grid cells); at most 2**32 = {2**32}, "
                              "the range of the sample index in the rollouts' noise keys")  # fmt: skip
        self.heatmap_columns = self._heatmap_columns()
        _check_effect(self)
        n_steps = run.sim_config().n_steps
        if spec.criterion == "bounded" and run.sim.final_window <= 0:
            raise ConfigError(f"{source}: criterion: \"bounded\" needs a final window (final_window = seconds, > 0)")
        names = [r.name for r in run.requirement]
        if spec.criterion.startswith("requirement:") and spec.criterion.removeprefix("requirement:") not in names:
            raise ConfigError(f"{source}: criterion: {spec.criterion!r} names no [[requirement]]; the requirements: {', '.join(names) or '(none)'}")
        if spec.keep_traces > 0 and spec.trace_every > n_steps:
            raise ConfigError(f"{source}: trace_every: must be at most the number of steps ({n_steps}) when keep_traces > 0, got {spec.trace_every}")
        if spec.on_invalid == "error":
            constraints.check_supports(self)

    def columns(self) -> list[str]:
        """Names of the sample columns of the results table (components and norms)."""
        cols = []
        for path, (_, shape) in self.axes.items():
            cols += component_names(path, shape) + ([f"{path}.norm"] if len(shape) == 1 else [])
        return cols

    def _heatmap_columns(self) -> list[str] | None:
        """The report's heat-map columns, checked when the sweep is loaded, not after it ran."""
        if self.spec.heatmap is None:
            return None
        cols, out = self.columns(), []
        for name in self.spec.heatmap:
            c = canonical(name)
            hit = next((x for x in (c, f"{c}.norm") if x in cols), None)
            if hit is None:
                raise ConfigError(f"{self.source}: heatmap: {name!r} is not a swept column; allowed: {', '.join(cols) or '(no axes)'}")
            out.append(hit)
        if out[0] == out[1]:
            raise ConfigError(f"{self.source}: heatmap: needs two different columns, got {out[0]!r} twice")
        return out

    @property
    def digest(self) -> str:
        """Hash of what determines the results (resolved sweep and base config)."""
        blob = json.dumps({"sweep": self.spec.model_dump(mode="json"), "run": self.run.model_dump(mode="json")}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def with_sim(self, **changes) -> "Sweep":
        """The same sweep with ``sim`` settings of the base run config changed (e.g. dtype)."""
        raw = self.run.model_dump(mode="json")
        raw["sim"] = {**raw["sim"], **changes}
        return Sweep(self.spec, config.validate(raw, self.source, alone=False), self.source, self.text)

    def with_config(self, overrides: dict) -> "Sweep":
        """The same sweep with base-config values changed by dotted key (validated again)."""
        raw = self.run.model_dump(mode="json")
        for key, value in overrides.items():
            config.set_path(raw, key.split("."), value)
        return Sweep(self.spec, config.validate(raw, self.source, alone=False), self.source, self.text)

    def features(self) -> dict:
        """The base config's scenario switches, plus those that a swept axis needs."""
        feats = self.run.features()
        for path, (dist, shape) in self.axes.items():
            matching = [p for p in FEATURE_OF if path.startswith(p)]
            feat = FEATURE_OF[max(matching, key=len)] if matching else None  # the most specific prefix decides
            if feat == "sensors" and path.startswith(("sensors.noise_std", "sensors.bias_walk")):
                # a swept noise or walk draws for every group of its kind (values may be > 0)
                first = 0 if path.startswith("sensors.noise_std") else 4
                feats["sensor_draws"] = tuple(on or first <= g < first + 4 for g, on in enumerate(feats["sensor_draws"]))
            if feat in ("max_delay", "max_measurement_delay"):
                lo, hi = constraints.support(dist, shape, get_path(self.base_params, path))
                feats[feat] = max(feats[feat], int(math.ceil(float(np.max(hi)))))
            elif feat in ("rotors", "rotor_aero"):  # the general rotor model (which the aerodynamics need)
                feats["rotors"] = "general"
                feats["rotor_aero"] = feats["rotor_aero"] or feat == "rotor_aero"
            elif feat is not None:
                feats[feat] = True
            if feat in ("turbulence", "gust"):
                feats["air"] = True
            if path.startswith("wind.drag_quadratic"):
                feats["quadratic_drag"] = True
            if path.startswith("payload.") and feats["payload"] == "none":
                raise ConfigError(f"{self.source}: axes.{path}: set payload.mode = \"attach\" or \"release\" (and a payload.mass > 0) in the base config to sweep the payload")
        return feats

    def formula_of_criterion(self) -> str:
        """The formula the criterion names ("" for settled / bounded)."""
        name = self.spec.criterion.removeprefix("requirement:")
        return next((r.formula for r in self.run.requirement if r.name == name), "")

    def sim_config(self, trace_every: int = 0):
        return self.run.sim_config(trace_every=trace_every, **self.features())

    def draws_at_random(self, level: str | None = None) -> bool:
        """Does a draw depend on the seed: an axis drawn at random (not a grid or a fixed value),
        or noise in the rollouts (turbulence, sensor noise)? ``level``: an axis that a stress
        level replaces (a scalar's value is the level; a vector keeps its drawn direction)."""
        random = any(not isinstance(d, (Fixed, Grid)) and (p != level or shape) for p, (d, shape) in self.axes.items())
        return random or rollout.draws_noise(self.sim_config())


def _inert_reason(sw: "Sweep", path: str, off: dict) -> str | None:
    """Why a swept ``path`` cannot change any rollout under the base config's switches (None if
    it can). ``off``: run-config key -> why, of the settings the switches leave off
    (:func:`qjax.config.switched_off`, the rule a run config's own settings are held to)."""
    if config.spec_key(path) in off:
        return off[config.spec_key(path)]
    laws = [spec_of(c) for c in sw.spec.controllers]
    if path.startswith(gain_tables()) and not any(path.startswith(law.read_prefixes()) for law in laws):
        return f"none of the sweep's controllers ({', '.join(sw.spec.controllers)}) reads it"
    readers = [c for c, law in zip(sw.spec.controllers, laws) if path.startswith(law.read_prefixes())]
    if readers and all(path in law.idle_paths(v) for law, v in map(registry().lookup, readers)):  # a controller name (or reference) -> its law and variant
        return f"the switches of {', '.join(readers)} leave it idle (a variant of the same law may use it)"
    return None


def gain_tables() -> tuple[str, ...]:
    """The params prefix of every registered law's gains tables."""
    return tuple(law.table_path(t) + "." for t, (law, _) in registry().tables().items())


def _check_effect(sw: "Sweep") -> None:
    """Refuse an axis that cannot change the simulation (a study would read 'no effect' into it)."""
    off = {key: why for keys, why in config.switched_off(sw.run, sw.axes) for key in keys}
    for path in sw.axes:
        why = _inert_reason(sw, path, off)
        if why is not None:
            raise ConfigError(f"{sw.source}: axes.{path}: has no effect on any rollout: {why}")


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


# parameters that are whole numbers (a count of control periods): the axis must draw whole
# numbers, in [0, the config's bound], and shorter than the horizon. A continuous distribution is
# refused rather than rounded, so the table records exactly what was simulated.
INTEGER_AXES = {"actuator.delay_steps": ("actuator", "delay_steps"), "sensors.delay_steps": ("sensors", "delay_steps")}


def integer_bound(path: str) -> int:
    """The config's upper bound of an integer parameter (from its pydantic field, stated once)."""
    section, field = INTEGER_AXES[path]
    info = config.RunSpec.model_fields[section].annotation.model_fields[field]
    return int(next(m.le for m in info.metadata if getattr(m, "le", None) is not None))


def _check_integer(source, raw, path, dist, n_steps: int) -> None:
    if path not in INTEGER_AXES:
        return
    where = f"{source}: axes.{raw}"
    if not isinstance(dist, (Fixed, Grid, Choice)):
        raise ConfigError(f"{where}: is a whole number of control periods; draw it with dist = \"grid\", \"list\", \"choice\" or "
                          f"\"fixed\" and whole values (a dist = {dist.dist!r} draw would be rounded, not simulated as recorded)")
    values = [dist.value] if isinstance(dist, Fixed) else dist.points() if isinstance(dist, Grid) else dist.values
    top = min(integer_bound(path), n_steps - 1)
    for v in np.asarray(values, float).ravel():
        if v != math.floor(v) or not 0 <= v <= top:
            raise ConfigError(f"{where}: values must be whole numbers in [0, {top}] (the config's bound, and shorter than the "
                              f"horizon's {n_steps} steps), got {v:g}")


def resolve(name: str | Path, referrer: str | Path) -> Path:
    """A path named inside a file, relative to that file's folder (never to the cwd)."""
    p = Path(name).expanduser()
    return p if p.is_absolute() else Path(referrer).parent / p


def _check_partners(own: dict, path) -> None:
    """Refuse a key the file gives that another of its own keys leaves unused (an override,
    such as tune's ``keep_traces = 0``, is not the file's claim)."""
    if "trace_every" in own and own.get("keep_traces", SweepSpec.model_fields["keep_traces"].default) == 0:
        raise ConfigError(f"{path}: trace_every: has no effect: keep_traces is 0 (no rollout keeps a trace): set keep_traces > 0")
    if "memory_budget_mb" in own and "chunk_size" in own:
        raise ConfigError(f"{path}: memory_budget_mb: has no effect: chunk_size is given, and it sizes the chunks")


def _given_by(path, key: str, given: dict) -> str:
    """What a refusal of ``key`` names: the sweep file, or the override that gave the key."""
    return f"{path} (overridden: {key} = {given[key]!r})" if key in given else str(path)


def _base_overrides(spec: SweepSpec, path, given: dict) -> tuple[list[str], dict]:
    """The sweep's keys that set its base config's (``[set]``, ``horizon``, ...) as overrides,
    each with what gave it: the sweep file's key, or the override of it (``given``)."""
    def label(key):
        return _given_by(path, key, given) if key in given else f"{path}: {key}"

    pairs = [("set", k, v) for k, v in spec.set.items()]
    pairs += [(k, f"sim.{k}", getattr(spec, k)) for k in ("horizon", "settle_tol", "final_window")]
    pairs.append(("controllers", "sim.controllers", list(spec.controllers)))
    sets, named = [], {}
    for key, target, value in pairs:
        if value is not None:
            sets.append(f"{target}={json.dumps(value)}")
            named[sets[-1]] = label(key)
    return sets, named


def load(path: str | Path, overrides: dict | None = None, files: list | tuple = ()) -> Sweep:
    """Read and validate a sweep file (``overrides``: top-level keys such as ``n``, ``seed``;
    ``files``: TOML files merged into the base run config, e.g. tuned gains). A ``horizon``
    override that is too short for what the sweep sets is refused as such
    (:class:`HorizonTooShort`, naming the least horizon the sweep takes), not as the sweep's key
    that it made fail."""
    try:
        return _load(Path(path), overrides, files)
    except ConfigError as e:
        if (overrides or {}).get("horizon") is None:
            raise
        raise _too_short(Path(path), overrides, files, e) from None


def _too_short(path: Path, overrides: dict, files, error: ConfigError) -> ConfigError:
    """``error`` as a :class:`HorizonTooShort` when the sweep loads at its own horizon and the
    override, a whole number of periods, lies below the least one it takes (found by bisection
    over periods); otherwise ``error`` itself."""
    rest = {k: v for k, v in overrides.items() if k != "horizon"}
    try:
        own = _load(path, rest, files)
    except ConfigError:
        return error  # the sweep fails without the override too
    horizon, dt = float(overrides["horizon"]), own.run.sim.dt

    def fails(steps: int) -> bool:
        try:
            _load(path, {**rest, "horizon": steps * dt}, files)
        except ConfigError:
            return True
        return False

    lo, hi = round(horizon / dt), round(own.run.sim.horizon / dt)
    if not 0 < lo < hi or not math.isclose(lo * dt, horizon, rel_tol=1e-9) or not fails(lo) or fails(hi):
        return error  # not a whole number of periods below a horizon that loads: its own words
    hi = config.least_passing(fails, lo, hi)
    reason = str(error).removeprefix(f"{path}: ")
    reason = reason.removeprefix(f"{_given_by(path, 'horizon', {'horizon': overrides['horizon']})}: ")
    return HorizonTooShort(f"{_given_by(path, 'horizon', overrides)}: horizon: must be at least {hi * dt:g} s for this sweep, got {horizon:g} "
                           f"(at {horizon:g} s: {reason})", hi * dt, reason)  # fmt: skip


def _load(path: Path, overrides: dict | None, files) -> Sweep:
    text = config.read_text(path)
    raw = config.parse_toml(text, path)
    own = dict(raw)  # the file's own keys, before the overrides
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    raw.update(given)
    try:
        spec = SweepSpec.model_validate(raw)
    except ValidationError as e:  # an override (the command line's --n, --seed, ...) is named as one
        label = f"{path} (overridden: {', '.join(f'{k} = {v!r}' for k, v in given.items())})" if given else str(path)
        raise ConfigError(format_validation_error(e, label)) from None
    _check_partners(own, path)
    base = resolve(spec.base, path)
    if not base.is_file():
        raise ConfigError(f"{path}: base: {base}: file not found (a relative base is taken from the sweep file's folder)")
    sets, named = _base_overrides(spec, path, given)
    try:
        raw, origins = config.read(base, sets, files, spec.requirement, named, requirements_from=str(path))
        run = config.validate(raw, str(base), origins, alone=False)
        config.check_inert(run, str(base), {canonical(a) for a in spec.axes}, origins)  # a drawn partner gives a setting its effect
    except ConfigError as e:  # a key the sweep gave (horizon, set, ...) or its [[requirement]] names the sweep alone
        raise ConfigError(str(e) if str(e).startswith((f"{path}: ", f"{path} (")) else f"{path}: {e}") from None
    config.check_laws(run, str(path))  # its controllers are the sweep's
    sweep = Sweep(spec, run, str(path), text)
    _check_deterministic(sweep, own, given, path)
    return sweep


def _check_deterministic(sweep: Sweep, own: dict, given: dict, path) -> None:
    """A sweep that draws nothing at random: its ``n`` draws per grid cell would be copies of one
    rollout (counted as independent by every interval of the report), and its seed changes nothing."""
    if sweep.draws_at_random():
        return
    why = "no axis is drawn at random (grids and fixed values) and nothing is noisy"
    if sweep.spec.n > 1:
        raise ConfigError(f"{_given_by(path, 'n', given)}: n: {sweep.spec.n} draws per grid cell would be {sweep.spec.n} copies of one rollout, since {why}; "
                          "the report would count them as independent: set n = 1, or draw an axis at random")
    if "seed" in own or "seed" in given:
        raise ConfigError(f"{_given_by(path, 'seed', given)}: seed: has no effect: {why}")


# ----------------------------------------------------------------------------- drawing


def redraw(sweep: Sweep, path: str, sample: int, attempt: int) -> np.ndarray:
    """Draw ``attempt`` of one sample of a random axis (``on_invalid = "resample"``)."""
    dist, shape = sweep.axes[path]
    return redraw_value(sweep.spec.seed, path, dist, shape, get_path(sweep.base_params, path), sample, attempt)


def grid_values(sweep: Sweep, path: str, cell: np.ndarray) -> np.ndarray:
    """Values of grid axis ``path`` in grid cells ``cell`` (cells enumerate the Cartesian
    product in C order: the last grid axis varies fastest)."""
    j = sweep.grid_axes.index(path)
    point = np.unravel_index(cell, sweep.grid_sizes)[j]
    shape = sweep.axes[path][1]
    pts = np.stack([np.broadcast_to(np.asarray(v, float), shape) for v in sweep.axes[path][0].points()])
    return pts[point]


def draw(sweep: Sweep, idx: np.ndarray | None = None) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Draws of samples ``idx`` (a contiguous range; default: all): ``{path: (len(idx), *shape)}``
    and the grid cell of every sample. Samples are ordered cell-major: sample ``i`` lies in grid
    cell ``i // n``. Invalid draws are resampled when the sweep says so (see the module doc)."""
    idx = np.arange(sweep.n_samples) if idx is None else np.asarray(idx, np.int64)
    if idx.size and np.any(np.diff(idx) != 1):
        raise ValueError("draw: idx must be a contiguous range")
    start = int(idx[0]) if idx.size else 0
    cell = (idx // sweep.spec.n) % sweep.n_cells  # past the last cell (stress draws more), the cells repeat
    values: dict[str, np.ndarray] = {}
    if sweep.spec.sampling == "saltelli":
        return design.saltelli_values(sweep.axes, lambda p: get_path(sweep.base_params, p), sweep.spec.n, sweep.spec.seed, idx), np.zeros(idx.size, np.int64)
    for path, (dist, shape) in sweep.axes.items():
        if path in sweep.grid_axes:
            values[path] = grid_values(sweep, path, cell)
        else:
            values[path] = draw_axis(path, dist, shape, get_path(sweep.base_params, path), idx.size, sweep.spec.seed, start)
    if sweep.spec.on_invalid == "resample":
        values = constraints.resample(sweep, values, idx)
    return values, cell


def sample_columns(values: dict[str, np.ndarray], shapes: dict[str, tuple[int, ...]]) -> dict[str, np.ndarray]:
    """Flatten draws into named columns (``wind.force.x`` ...) plus the norm of vector axes."""
    cols = {}
    for path, arr in values.items():
        if path == "__redraws__":
            cols["redraws"] = arr
        if path.startswith("__"):
            continue
        shape = shapes[path]
        flat = arr.reshape(arr.shape[0], -1)
        for j, name in enumerate(component_names(path, shape)):
            cols[name] = flat[:, j]
        if len(shape) == 1:
            cols[f"{path}.norm"] = np.linalg.norm(arr, axis=1)
    return cols
