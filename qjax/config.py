"""Run configs: TOML -> validated, frozen spec -> (Params pytree, static SimConfig).

Every problem with a config raises :class:`ConfigError` with one line naming the key and the
allowed range, e.g. ``configs/x.toml: vehicle.mass: Input should be greater than 0 (got -1.5)``.
Overrides (``--set vehicle.com=[0.03,0.01,0]``) are TOML values applied to the raw file before
validation, so they are checked by the same rules.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
import typing
from pathlib import Path
from typing import Annotated, Any, Iterator, Literal

import jax
import jax.numpy as jnp
import numpy as np
from pydantic import AfterValidator, Field, ValidationError, create_model, model_validator

from qjax import controllers, rollout, vehicles
from qjax.controllers.interface import NEEDS
from qjax.errors import ConfigError, LawError, PrecisionError  # noqa: F401  (re-exported: qjax.config.ConfigError)
from qjax.rollout import SimConfig, n_steps_for
from qjax.schema import (  # noqa: F401  (re-exported: the value types of config tables)
    Degrees,
    Finite,
    NonNegative,
    NonNegVec3,
    Positive,
    PositiveOrInf,
    PosVec3,
    Section,
    StrictInt,
    Vec2,
    Vec3,
    Word32,
    field_bounds,
    repeated,
)
from qjax.sim.params import (
    GRAVITY,
    Actuator,
    Controller,
    Gust,
    Initial,
    Noise,
    Params,
    Payload,
    Reference,  # fmt: skip
    Sensors,
    Turbulence,
    Vehicle,
    Wind,
)
from qjax.sim.pytrees import Table


def steps_of(horizon: float, dt: float, key: str = "horizon") -> int:
    """The control periods of a horizon a config accepts: a positive whole multiple of ``dt``,
    at most ``MAX_STEPS`` (a ValueError naming ``key`` otherwise)."""
    n = n_steps_for(horizon, dt, key)
    if n > MAX_STEPS:
        raise ValueError(f"{key}: at most {MAX_STEPS} control periods ({MAX_STEPS * dt:g} s at dt = {dt:g} s), got {n} ({horizon:g} s)")
    return n


def least_passing(fails, lo: int, hi: int) -> int:
    """The least whole number in ``(lo, hi]`` that does not ``fails``, by bisection, given that
    ``lo`` fails, ``hi`` does not, and a number fails whenever a larger one does (the least
    control periods a horizon rule takes)."""
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if fails(mid) else (lo, mid)
    return hi


def last_start(horizon: float, dt: float, dtype: str) -> float:
    """The start of the last control period as the rollout computes it (``rollout.time_of``:
    ``(n - 1) dt`` in ``dtype``): the latest time an event acts at, since an event takes effect
    at the first period that starts at or after its time."""
    return float(np.asarray(n_steps_for(horizon, dt) - 1, dtype) * np.asarray(dt, dtype))


def too_late(path: str, t, horizon: float, dt: float, dtype: str, from_zero=False) -> np.ndarray:
    """Where event times ``t`` of ``path`` (a key of ``RunSpec.EVENT_TIMES``) act on no control
    period: after the last one's start (in ``dtype``, as the rollout compares them), or inf
    where the event must happen. ``from_zero`` (a bool or one per time): the event's effect is
    zero at its own time (a "1 - cos" gust, a ramped wind step: :func:`starts_from_zero`), so it
    acts only on a period that starts after it, and the last period's start is too late too."""
    t = np.asarray(t, float)
    with np.errstate(over="ignore"):
        t_run, last = t.astype(dtype), np.asarray(last_start(horizon, dt, dtype), dtype)
    late = (t_run > last) | (np.asarray(from_zero, bool) & (t_run == last))
    return (late & np.isfinite(t)) | (np.isinf(t) & (t > 0) & (not RunSpec.EVENT_TIMES[path]))


def starts_from_zero(path: str, ramp) -> bool | np.ndarray:
    """Whether an event of ``path`` has no effect at its own time: a gust (``1 - cos 0 = 0``),
    and a wind step whose ``ramp`` (s; one per time, or one) is not 0 (the ramp starts at 0)."""
    return path == "wind.gust.onset" or (path == "wind.step_time" and np.asarray(ramp, float) > 0)


def event_rule(path: str, horizon: float, dt: float, dtype: str, from_zero: bool = False) -> str:
    """What an event time of ``path`` must be, in words (a config's and a sweep's refusal)."""
    if from_zero:
        return (f"must lie inside the horizon, before the start of its last control period ({last_start(horizon, dt, dtype):g} s of {horizon:g} s: "
                "its effect is zero at its own time, so it acts from the first period after it)")
    return (f"must lie inside the horizon, by the start of its last control period ({last_start(horizon, dt, dtype):g} s of {horizon:g} s: "
            "an event acts from the first period at or after its time)")


def shortest(path: str, dt: float) -> float:
    """The shortest duration ``path`` (a key of ``RunSpec.DURATIONS``) may take, in s."""
    return RunSpec.DURATIONS[path] * dt


def duration_rule(path: str, dt: float) -> str:
    """What a duration of ``path`` must be, in words (a config's and a sweep's refusal)."""
    return (f"must span at least {RunSpec.DURATIONS[path]} control periods ({shortest(path, dt):g} s): the air is sampled "
            "once a period, and a shorter gust is cut below its peak or missed")


def _known_controller(name: str) -> str:
    try:
        controllers.registry().lookup(name)
    except ConfigError as e:
        msg = str(e).removeprefix("controllers: ")
        raise ValueError(msg.replace("; allowed: ", " (allowed ", 1) + ")" if "; allowed: " in msg else msg) from None  # ")" closes "(allowed"
    return name


# a controller name: built-in, registered, installed (entry point) or "package.module:NAME"
ControllerName = Annotated[str, Field(strict=True), AfterValidator(_known_controller)]

# the longest rollout: t = k dt is formed in the state's dtype, and in float32 its resolution
# at 1e4 s (2^-10 s ~ 1 ms) reaches a 1 ms control period
MAX_STEPS = 10_000_000
# the main job's sweep, which bench and tune's timings run on (it ships beside the package)
MAIN_SWEEP = str(Path(__file__).resolve().parent.parent / "sweeps" / "wind_com.toml")
MAX_MASS = 1e6  # kg: far above any multirotor; products like m |r|^2 stay finite in float32


def check_controllers(names) -> None:
    if not names:
        raise ValueError("controllers: needs at least one of " + ", ".join(controllers.names()))
    twice = repeated(names)
    if twice:
        raise ValueError(f"controllers: {', '.join(twice)} listed twice (each controller runs once per draw)")


_Section = Section


Spin = Literal[-1, 1]


class VehicleSpec(_Section):
    """The true vehicle (Table I by default). ``preset`` fills the table from a named airframe
    (:mod:`qjax.vehicles`); keys given beside it override the preset's."""

    preset: Literal[tuple(vehicles.PRESETS)] | None = None
    mass: Positive = 1.5  # kg
    inertia: PosVec3 | tuple[Vec3, Vec3, Vec3] = (0.025, 0.025, 0.025)  # kg m^2 about O_b
    arm_length: Positive = 0.30  # m (a custom layout: its farthest rotor's distance, derived)
    thrust_coeff: Positive = 1.0  # b, N/(rad/s)^2
    drag_coeff: Positive = 1.0  # d, N m/(rad/s)^2
    com: Vec3 = (0.05, 0.0, 0.0)  # m, body frame
    max_rotor_speed_sq: PositiveOrInf = math.inf
    min_rotor_speed_sq: NonNegative = 0.0
    layout: Literal["+", "x", "custom"] = "+"  # "+": the paper's; "custom": rotor_positions
    rotor_positions: tuple[Vec2, Vec2, Vec2, Vec2] | None = None  # m, body x-y from O_b (layout = "custom")
    rotor_spin: tuple[Spin, Spin, Spin, Spin] | None = None  # sign of each drag moment along z_b (default: -1, 1, -1, 1)
    rotor_drag: NonNegative = 0.0  # k_d, N/(rad/s m/s): the H-force (RotorPy's model; 0: off)
    induced_inflow: NonNegative = 0.0  # k_z, N/(rad/s m/s)
    translational_lift: NonNegative = 0.0  # k_h, N/(m/s)^2
    flapping: NonNegative = 0.0  # k_flap, N m/(rad/s m/s)
    parasitic_drag: NonNegVec3 = (0.0, 0.0, 0.0)  # c_D, N/(m/s)^2, body axes, at the CoM

    @model_validator(mode="before")
    @classmethod
    def _preset(cls, data):
        if not isinstance(data, dict):
            return data
        given = set(data)
        if isinstance(data.get("preset"), str) and data["preset"] in vehicles.PRESETS:
            data = {**vehicles.PRESETS[data["preset"]], **data}
        if data.get("layout") == "custom" and data.get("rotor_positions") is not None:
            if "arm_length" in given:
                which = f"preset {data['preset']!r} is a custom layout, whose" if "layout" not in given else "a custom layout's"
                raise ValueError(f"arm_length: {which} arm length is its farthest rotor's distance (from rotor_positions); remove it")
            try:
                pos = np.asarray(data["rotor_positions"], float)
                data = {**data, "arm_length": float(np.max(np.hypot(pos[:, 0], pos[:, 1])))}
            except (TypeError, ValueError, IndexError):
                pass  # the field's own validation names what is wrong
        return data

    @model_validator(mode="after")
    def _layout(self):
        if (self.layout == "custom") != (self.rotor_positions is not None):
            raise ValueError('rotor_positions: needed with layout = "custom", and only then' if self.layout == "custom" else
                             f'rotor_positions: given with layout = "{self.layout}"; set layout = "custom" to use them')
        if self.layout == "custom":
            r = np.hypot(*np.asarray(self.rotor_positions, float).T)
            if r.min() <= 0:
                raise ValueError("rotor_positions: a rotor at O_b has no moment arm")
        _, dirs, spin = self.geometry()
        # the map from the rotor commands to [Z, K, M, N], each row scaled to unit size: singular, the
        # allocation's inverse is not finite (rotor_spin = [1, 1, 1, 1] flew as non_finite)
        rows = np.stack([np.ones(4), dirs[:, 1], -dirs[:, 0], spin])
        if np.linalg.matrix_rank(rows / np.linalg.norm(rows, axis=1, keepdims=True), tol=1e-9) < 4:
            raise ValueError("rotor_spin / rotor_positions: the rotors cannot command thrust and all three moments apart "
                             "(the allocation is singular): spins must not be all equal and the rotors not on one line")
        return self

    def geometry(self):
        """``(arm_length, rotor_dir (4, 2), rotor_spin (4,))`` (:func:`qjax.vehicles.geometry`)."""
        return vehicles.geometry(self.layout, self.arm_length, self.rotor_positions, self.rotor_spin)

    @property
    def aero(self) -> bool:
        return any((self.rotor_drag, self.induced_inflow, self.translational_lift, self.flapping, *self.parasitic_drag))

    @property
    def rotors(self) -> str:
        """``"plus"``: the paper's layout by its closed forms; ``"general"``: any other."""
        plus = self.layout == "+" and (self.rotor_spin is None or tuple(self.rotor_spin) == vehicles.LAYOUTS["+"][1])
        return "plus" if plus and not self.aero else "general"

    @model_validator(mode="after")
    def _rotor_window(self):
        if self.min_rotor_speed_sq >= self.max_rotor_speed_sq:
            raise ValueError(f"min_rotor_speed_sq: must be < max_rotor_speed_sq ({self.max_rotor_speed_sq:g}), got {self.min_rotor_speed_sq:g}")
        return self

    def inertia_matrix(self) -> np.ndarray:
        i = np.asarray(self.inertia, float)
        return np.diag(i) if i.ndim == 1 else i

    @model_validator(mode="after")
    def _physical(self):
        i_o = self.inertia_matrix()
        if not np.allclose(i_o, i_o.T):
            raise ValueError("inertia: must be symmetric")
        lam_o = np.linalg.eigvalsh(i_o).min()
        if lam_o <= 0:
            raise ValueError(f"inertia: must be positive definite (its smallest eigenvalue is {lam_o:.3g} kg m^2)")
        r = np.asarray(self.com)
        with np.errstate(over="ignore", invalid="ignore"):
            i_c = i_o - self.mass * (r @ r * np.eye(3) - np.outer(r, r))  # parallel axis
        if not np.all(np.isfinite(i_c)) or self.mass > MAX_MASS:
            raise ValueError(f"mass: must be at most {MAX_MASS:g} kg (the parallel-axis terms overflow), got {self.mass:g}")
        if np.linalg.eigvalsh(i_c).min() <= 0:
            raise ValueError(
                "com: the inertia about the centre of mass (inertia - m (|r|^2 I - r r^T)) must be "
                f"positive definite; |com| = {np.linalg.norm(r):.3g} m is too large for this inertia"
            )
        return self


Time = Annotated[float, Field(strict=True, ge=0)]  # s, may be inf (never)


class TurbulenceSpec(_Section):
    """Dryden turbulence: a named ``level`` at ``altitude``, or ``sigma`` and ``length``."""

    level: Literal["none", "light", "moderate", "severe"] = "none"
    altitude: Annotated[float, Field(strict=True, gt=0, lt=304.8)] = 6.0  # m (the low-altitude forms)
    sigma: NonNegVec3 | None = None  # m/s, u, v, w (default: from level)
    length: PosVec3 | None = None  # m (default: from level and altitude)
    intensity: NonNegative = 1.0  # multiplies sigma
    speed_floor: Positive = 1.0  # m/s, V = max(|mean wind|, speed_floor)

    def resolved(self) -> tuple[tuple, tuple]:
        from qjax.sim.scenarios import dryden_level

        sig, length = dryden_level(self.level if self.level != "none" else "light", self.altitude)
        if self.level == "none":
            sig = (0.0, 0.0, 0.0)
        return (self.sigma or sig), (self.length or length)

    @property
    def on(self) -> bool:
        return self.intensity * max(self.resolved()[0]) > 0


class GustSpec(_Section):
    onset: Time = 5.0  # s
    length: Positive = 1.0  # s
    peak: Finite = 0.0  # m/s (0: no gust)
    direction: Vec3 = (1.0, 0.0, 0.0)

    @model_validator(mode="after")
    def _dir(self):
        if self.peak != 0 and not any(self.direction):
            raise ValueError("direction: must not be zero")
        return self


class WindSpec(_Section):
    force: Vec3 = (0.5, 0.6, 0.0)  # N, inertial, paper's gamma_vW sign
    moment: Vec3 = (0.0, 0.0, 0.0)  # N m, inertial
    model: Literal["auto", "force", "air"] = "auto"  # air: drag from the air-relative velocity
    air_velocity: Vec3 = (0.0, 0.0, 0.0)  # m/s, inertial mean wind
    drag_linear: NonNegVec3 = (0.3, 0.3, 0.15)  # N s/m, body axes (used with the air model)
    drag_quadratic: NonNegVec3 = (0.0, 0.0, 0.0)  # N s^2/m^2
    step_time: Time = math.inf  # s
    step_velocity: Vec3 = (0.0, 0.0, 0.0)  # m/s
    step_ramp: NonNegative = 0.0  # s
    turbulence: TurbulenceSpec = TurbulenceSpec()
    gust: GustSpec = GustSpec()

    @property
    def air(self) -> bool:
        """Is the air-velocity model on (explicitly, or because an air feature is used)?"""
        if self.model != "auto":
            return self.model == "air"
        used = any(self.air_velocity) or (any(self.step_velocity) and math.isfinite(self.step_time))
        return used or self.turbulence.on or self.gust.peak != 0

    @model_validator(mode="after")
    def _needs_air(self):
        step = any(self.step_velocity) and math.isfinite(self.step_time)  # (was ignored without a word under "force")
        if self.model == "force" and (self.turbulence.on or self.gust.peak != 0 or any(self.air_velocity) or step):
            raise ValueError("model: turbulence, gusts, air_velocity and wind steps act through drag: set model = \"air\" or \"auto\"")
        return self


class PayloadSpec(_Section):
    mode: Literal["none", "attach", "release"] = "none"
    mass: NonNegative = 0.0  # kg
    position: Vec3 = (0.0, 0.0, -0.05)  # m, body frame
    time: Time = 5.0  # s
    velocity: Literal["rest", "vehicle"] = "rest"  # attach: the payload at rest (inertial) before the capture, or moving with the vehicle


class SensorSpec(_Section):
    """Per group ``[position m, velocity m/s, attitude deg, rates deg/s]``: scalars or (x, y, z)."""

    noise_std: tuple[NonNegative | NonNegVec3, NonNegative | NonNegVec3, NonNegative | NonNegVec3, NonNegative | NonNegVec3] = (0.0, 0.0, 0.0, 0.0)
    bias: tuple[Finite | Vec3, Finite | Vec3, Finite | Vec3, Finite | Vec3] = (0.0, 0.0, 0.0, 0.0)
    bias_walk: tuple[NonNegative | NonNegVec3, NonNegative | NonNegVec3, NonNegative | NonNegVec3, NonNegative | NonNegVec3] = (0.0, 0.0, 0.0, 0.0)
    period: Annotated[int, Field(strict=True, ge=1, le=1000)] = 1  # control periods between measurements
    delay_steps: Annotated[int, Field(strict=True, ge=0, le=1000)] = 0  # control periods from measurement to controller (latency)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(4, 3) arrays in SI units (degrees converted to radians)."""
        scale = np.array([1.0, 1.0, math.pi / 180, math.pi / 180])[:, None]
        grid = lambda groups: np.stack([np.broadcast_to(np.asarray(g, float), (3,)) for g in groups]) * scale  # noqa: E731
        return grid(self.noise_std), grid(self.bias), grid(self.bias_walk)

    @property
    def on(self) -> bool:
        return self.period > 1 or any(np.any(a != 0) for a in self.arrays())

    @property
    def draws(self) -> tuple[bool, ...]:
        """Which groups (noise std per group, then bias walk per group) are not all zero."""
        noise, _, walk = self.arrays()
        return tuple(bool(np.any(g != 0)) for g in (*noise, *walk))


class ActuatorSpec(_Section):
    tau_m: Positive | None = None  # s, motor time constant (none: instantaneous motors)
    effectiveness: tuple[Annotated[float, Field(strict=True, ge=0, le=1)], ...] = (1.0, 1.0, 1.0, 1.0)
    fault_time: Time = math.inf  # s, effectiveness applies from here
    delay_steps: Annotated[int, Field(strict=True, ge=0, le=1000)] = 0  # control periods

    @model_validator(mode="after")
    def _four(self):
        if len(self.effectiveness) != 4:
            raise ValueError(f"effectiveness: needs 4 values (one per rotor), got {len(self.effectiveness)}")
        return self

    @property
    def fault(self) -> bool:
        return math.isfinite(self.fault_time) and any(e != 1.0 for e in self.effectiveness)


class ControllerSpec(_Section):
    mass_estimate: Positive = 1.49  # kg: gamma_z_hat(0) = mass_estimate * g
    gamma_xy0: Vec2 = (0.0, 0.0)  # N
    com0: Vec2 = (0.0, 0.0)  # m
    max_tilt_deg: Annotated[float, Field(strict=True, gt=0, lt=90)] = 60.0
    assumed_thrust_coeff: Positive | None = None  # b the allocation uses (default: the vehicle's)
    assumed_drag_coeff: Positive | None = None  # d
    assumed_arm_length: Positive | None = None  # l
    inertia_estimate: PosVec3 | None = None  # kg m^2, diagonal (default: the vehicle's diagonal)
    # true: the gains tables' defaults rescaled from the paper's vehicle to this one, so that
    # every loop keeps the paper's bandwidths (qjax.vehicles.scaled_gains); keys given in a table win
    scale_gains: Annotated[bool, Field(strict=True)] = False


# the fields of [reference] each kind reads (yaw_deg and yaw_mode: every kind)
REFERENCE_READS = {
    "step": ("position",), "min_jerk": ("position", "start_position", "start_yaw_deg", "duration"),
    "circle": ("centre", "radius", "period"), "helix": ("centre", "radius", "period", "climb_rate"),
    "figure8": ("centre", "radius", "period"), "lissajous": ("centre", "radius", "period", "shape"),
    "waypoints": ("waypoints", "segment_time"),
}  # fmt: skip


class ReferenceSpec(_Section):
    """See :mod:`qjax.sim.reference` for each kind."""

    kind: Literal["step", "min_jerk", "circle", "helix", "figure8", "lissajous", "waypoints"] = "step"
    position: Vec3 = (1.0, 1.0, 1.0)  # m
    yaw_deg: Degrees = 20.0
    yaw_mode: Literal["constant", "tangent"] = "constant"
    start_position: Vec3 = (0.0, 0.0, 0.0)  # m, for min_jerk
    start_yaw_deg: Degrees = 0.0
    duration: Positive = 5.0  # s, for min_jerk
    centre: Vec3 = (0.0, 0.0, 1.0)  # m, circle / helix / figure8
    radius: Positive = 1.0  # m
    period: Positive = 2 * math.pi  # s
    climb_rate: Finite = 0.0  # m/s, helix
    shape: tuple[Positive, Positive, Finite] = (1.0, 1.0, math.pi / 2)  # lissajous (k, b, delta): the circle; (2, 0.5, 0): figure-eight
    waypoints: Annotated[list[Vec3], Field(min_length=2)] = [(0.0, 0.0, 0.0), (1.0, 1.0, 1.0)]  # m
    segment_time: Positive = 5.0  # s per waypoint segment


class InitialSpec(_Section):
    position: Vec3 = (0.0, 0.0, 0.0)
    euler_deg: tuple[Degrees, Degrees, Degrees] = (0.0, 0.0, 0.0)
    velocity: Vec3 = (0.0, 0.0, 0.0)  # inertial
    omega: Vec3 = (0.0, 0.0, 0.0)  # body


class RequirementSpec(_Section):
    """A ``[[requirement]]``: a name and an STL formula over the rollout's signals
    (:mod:`qjax.sim.stl`); ``temperature`` is the smooth robustness's beta (1 / the atoms' unit)."""

    name: Annotated[str, Field(strict=True, pattern=r"^[A-Za-z_][A-Za-z0-9_]*$", max_length=64)]
    formula: Annotated[str, Field(strict=True, min_length=1, max_length=2000)]
    temperature: Positive = 10.0

    def tree(self) -> tuple:
        from qjax.sim import stl

        try:
            return stl.parse(self.formula, stl.SIGNALS)
        except stl.FormulaError as e:
            raise ValueError(f"formula: {e}") from None


class SimSpec(_Section):
    dt: Positive = 1e-3  # s
    horizon: Positive = 60.0  # s
    substeps: Annotated[int, Field(strict=True, ge=1, le=100)] = 1
    plant: Literal["physical", "paper"] = "physical"
    allocation: Literal["exact", "paper"] = "exact"
    dtype: Literal["float32", "float64"] = "float32"
    settle_tol: Positive = 0.02  # m
    trace_every: Annotated[int, Field(strict=True, ge=0)] = 10  # steps between trace samples
    diverge_position: Positive = 100.0  # m
    controllers: tuple[ControllerName, ...] = ("adaptive", "non_adaptive")
    seed: Word32 = 0  # key of the rollout's noise (qjax run)
    noise_sample: Word32 = 0  # its sample index (a sweep's draw, for replays)
    final_window: NonNegative = 0.0  # s, window of the final-window metrics (0: none)

    @model_validator(mode="after")
    def _horizon(self):
        n = steps_of(self.horizon, self.dt)
        if self.trace_every > n:
            raise ValueError(f"trace_every: must be at most the number of steps ({n}), got {self.trace_every}")
        check_controllers(self.controllers)
        if self.final_window > self.horizon:
            raise ValueError(f"final_window: must be at most the horizon ({self.horizon:g} s), got {self.final_window:g}")
        if self.final_window > 0:  # whole control periods (0.0105 s ran as 10 of 1 ms, 0.0005 s as none)
            n_steps_for(self.final_window, self.dt, "final_window")
        return self


class RunSpec(_Section):
    """A run config. The gains tables (``[gains]``, ``[pid]``, a plug-in law's own table) are not
    fields of this class: each law declares its own, and :func:`run_model` adds every registered
    law's tables to it (validate with :func:`validate`)."""

    vehicle: VehicleSpec = VehicleSpec()
    wind: WindSpec = WindSpec()
    controller: ControllerSpec = ControllerSpec()
    reference: ReferenceSpec = ReferenceSpec()
    initial: InitialSpec = InitialSpec()
    payload: PayloadSpec = PayloadSpec()
    sensors: SensorSpec = SensorSpec()
    actuator: ActuatorSpec = ActuatorSpec()
    sim: SimSpec = SimSpec()
    requirement: tuple[RequirementSpec, ...] = ()

    @model_validator(mode="after")
    def _requirements(self):
        from qjax.sim import stl

        n = n_steps_for(self.sim.horizon, self.sim.dt)
        seen = set()
        for i, r in enumerate(self.requirement):
            if r.name in seen:
                raise ValueError(f"requirement.{i}.name: {r.name!r} is given twice")
            seen.add(r.name)
            try:
                stl.windows(r.tree(), self.sim.dt, n)
            except ValueError as e:  # a FormulaError, from parsing or from the windows
                raise ValueError(f"requirement.{r.name}.formula: {str(e).removeprefix('formula: ')}") from None
        return self

    def requirements(self) -> tuple:
        """``SimConfig.requirements``: ``((name, formula tree, beta), ...)``."""
        return tuple((r.name, r.tree(), r.temperature) for r in self.requirement)

    @model_validator(mode="before")
    @classmethod
    def _scale_gains(cls, data):
        ctrl = data.get("controller") if isinstance(data, dict) else None
        if not (isinstance(ctrl, dict) and ctrl.get("scale_gains") is True):
            return data
        try:
            v = VehicleSpec.model_validate(data.get("vehicle", {}))
        except ValidationError:
            return data  # the vehicle's own error is reported by its field
        out = dict(data)
        for table, gains in vehicles.scaled_gains(v.mass, np.diag(v.inertia_matrix())).items():
            if isinstance(out.get(table, {}), dict):
                out[table] = {**gains, **out.get(table, {})}
        return out

    @model_validator(mode="after")
    def _airframe(self):
        w = self.wind
        if w.air and not any(w.drag_linear) and not any(w.drag_quadratic) and not self.vehicle.aero:
            raise ValueError("wind.drag_linear: the air model needs some drag (wind.drag_linear or drag_quadratic > 0, or the vehicle's rotor aerodynamics)")
        if self.vehicle.rotors == "general" and (self.sim.plant != "physical" or self.sim.allocation != "exact"):
            key = "sim.plant" if self.sim.plant != "physical" else "sim.allocation"
            raise ValueError(f'{key}: "paper" is the paper\'s "+" model; this vehicle (layout "{self.vehicle.layout}", rotor aerodynamics '
                             f'{"on" if self.vehicle.aero else "off"}) needs "{"physical" if key == "sim.plant" else "exact"}"')
        return self

    # the event times, in s, that an event needs inside the horizon (True: inf, never, is allowed)
    EVENT_TIMES: typing.ClassVar[dict] = {"payload.time": False, "wind.gust.onset": False, "actuator.fault_time": True, "wind.step_time": True}
    # the durations, in s, that the air, sampled once a control period, must resolve: at least so
    # many periods (a "1 - cos" gust shorter than two is cut below its peak, or missed: Nyquist)
    DURATIONS: typing.ClassVar[dict] = {"wind.gust.length": 2}

    @model_validator(mode="after")
    def _events(self):
        h = self.sim.horizon
        n = n_steps_for(h, self.sim.dt)
        for key, d in (("actuator.delay_steps", self.actuator.delay_steps), ("sensors.delay_steps", self.sensors.delay_steps)):
            if d >= n:
                raise ValueError(f"{key}: must be shorter than the horizon ({n} steps), got {d}")
        ramp = self.wind.step_ramp
        late = lambda key, t: too_late(key, t, h, self.sim.dt, self.sim.dtype, starts_from_zero(key, ramp))  # noqa: E731
        rule = lambda key, t: f"{key}: {event_rule(key, h, self.sim.dt, self.sim.dtype, starts_from_zero(key, ramp))}, got {t:g}"  # noqa: E731
        if self.payload.mode != "none":
            if late("payload.time", self.payload.time):
                raise ValueError(rule("payload.time", self.payload.time))
            m, r = self.vehicle.mass + self.payload.mass, np.asarray(self.payload.position)
            i_o = self.vehicle.inertia_matrix() + self.payload.mass * (r @ r * np.eye(3) - np.outer(r, r))
            com = (self.vehicle.mass * np.asarray(self.vehicle.com) + self.payload.mass * r) / m
            if np.linalg.eigvalsh(i_o - m * (com @ com * np.eye(3) - np.outer(com, com))).min() <= 0:
                raise ValueError("payload.position: with the payload the inertia about the centre of mass is not positive definite")
        if self.wind.gust.peak != 0 and late("wind.gust.onset", self.wind.gust.onset):
            raise ValueError(rule("wind.gust.onset", self.wind.gust.onset))
        if self.wind.gust.peak != 0 and self.wind.gust.length < shortest("wind.gust.length", self.sim.dt):
            raise ValueError(f"wind.gust.length: {duration_rule('wind.gust.length', self.sim.dt)}, got {self.wind.gust.length:g}")
        if self.actuator.fault and late("actuator.fault_time", self.actuator.fault_time):
            raise ValueError(rule("actuator.fault_time", self.actuator.fault_time))
        if any(self.wind.step_velocity) and late("wind.step_time", self.wind.step_time):
            raise ValueError(rule("wind.step_time", self.wind.step_time))
        return self

    def features(self) -> dict:
        """The static switches of the scenarios this config uses (off: not compiled in)."""
        return {
            "air": self.wind.air,
            "quadratic_drag": self.wind.air and any(self.wind.drag_quadratic),
            "turbulence": self.wind.turbulence.on,
            "gust": self.wind.gust.peak != 0,
            "payload": self.payload.mode if self.payload.mass > 0 else "none",
            "payload_velocity": self.payload.velocity,
            "sensors": self.sensors.on,
            "sensor_period": self.sensors.period,
            "sensor_draws": self.sensors.draws,
            "motor_lag": self.actuator.tau_m is not None,
            "rotor_fault": self.actuator.fault,
            "max_delay": self.actuator.delay_steps,
            "max_measurement_delay": self.sensors.delay_steps,
            "rotors": self.vehicle.rotors,
            "rotor_aero": self.vehicle.aero,
        }

    def sim_config(self, trace_every: int | None = None, **features) -> SimConfig:
        s = self.sim
        return SimConfig(
            dt=s.dt,
            n_steps=n_steps_for(s.horizon, s.dt),
            substeps=s.substeps,
            plant=s.plant,
            allocation=s.allocation,
            reference=self.reference.kind,
            yaw_mode=self.reference.yaw_mode,
            trace_every=s.trace_every if trace_every is None else trace_every,
            settle_tol=s.settle_tol,
            diverge_position=s.diverge_position,
            window_steps=int(round(s.final_window / s.dt)),
            requirements=self.requirements(),
            **{**self.features(), **features},
        )


# ----------------------------------------------------------------------------- bounds of swept values

# the spec section behind each params section whose leaves map by name (see to_params); the gains
# tables come from the laws (spec_of_section)
SPEC_OF = {
    "vehicle": VehicleSpec, "wind": WindSpec, "wind.turbulence": TurbulenceSpec, "wind.gust": GustSpec, "controller": ControllerSpec,
    "reference": ReferenceSpec, "initial": InitialSpec, "payload": PayloadSpec, "sensors": SensorSpec, "actuator": ActuatorSpec,
}  # fmt: skip


def spec_of_section(section: str):
    """The spec class behind a params section (``controller.pid``, ``controller.plugins.l1``), or None."""
    if section in SPEC_OF:
        return SPEC_OF[section]
    for table, (law, schema) in controllers.registry().tables().items():
        if law.table_path(table) == section:
            return schema
    return None


def swept_bounds(path: str) -> dict:
    """The bounds a drawn value of params leaf ``path`` must meet, from its spec field's own
    annotation (the one place they are stated); ``{}`` where the leaf maps to no spec field."""
    section, _, name = path.rpartition(".")
    spec = spec_of_section(section)
    if spec is None or name not in spec.model_fields:
        return {}
    return field_bounds(spec.model_fields[name])


# ----------------------------------------------------------------------------- errors


def _member(part) -> str | None:
    """The kind of union member an error's location part names (pydantic puts the member's type
    in the path: ``constrained-float``, ``tuple[constrained-float, ...]``), else None."""
    if not isinstance(part, str):
        return None
    if part in ("tuple", "list") or part.startswith(("tuple[", "list[")):
        return "sequence"
    if part in ("float", "int") or part.startswith("constrained-"):
        return "scalar"
    return None


def _fmt_loc(loc) -> str:
    return ".".join(str(p) for p in loc if _member(p) is None)


def _members(tag: str) -> int:
    """The number of items of a ``tuple[...]`` member's type (its top-level commas, plus one)."""
    depth, count = 0, 1
    for ch in tag:
        depth += ch == "["
        depth -= ch == "]"
        count += ch == "," and depth == 1
    return count


def _telling(errors: list) -> dict:
    """The error of a union (a gain that is one number or three) that says what is wrong: for a
    list, the sequence member's ('k_p_att.1: must be > 0'), not the scalar's ('a valid number')."""
    first = errors[0]
    scalar = any(_member(p) == "scalar" for p in first["loc"])
    if scalar and isinstance(first.get("input"), (list, tuple)):
        field = _fmt_loc(first["loc"])
        for e in errors[1:]:
            if any(_member(p) == "sequence" for p in e["loc"]) and _fmt_loc(e["loc"]).startswith(field):
                return e
    return first


def _short_repr(value) -> str:
    import reprlib

    r = reprlib.Repr()
    r.maxlevel, r.maxstring, r.maxother = 3, 60, 60
    return r.repr(value)


def format_validation_error(err: ValidationError, source: str = "") -> str:
    """One line naming the first failing key (and how many more failed)."""
    errors = err.errors()
    e = _telling(errors)
    loc = _fmt_loc(e["loc"])
    msg = e["msg"].removeprefix("Value error, ")
    tags = [p for p in e["loc"] if _member(p) == "sequence"]
    if e["type"] == "missing" and tags and isinstance(e["loc"][-1], int):  # a tuple given too few values
        loc, msg = _fmt_loc(e["loc"][:-1]), f"needs {_members(tags[-1])} values"
        e = {**e, "type": "too_short"}
    got = "" if e["type"] in ("missing", "value_error") else f" (got {_short_repr(e['input'])})"
    more = f" [+{len(errors) - 1} more]" if len(errors) > 1 else ""
    prefix = f"{source}: " if source else ""
    field, _, rest = msg.partition(": ")
    if e["type"] == "value_error" and rest and field.replace("_", "a").replace(".", "a").isalnum():  # model validators name their field
        loc, msg = (f"{loc}.{field}" if loc else field), rest
    return f"{prefix}{loc}: {msg}{got}{more}"


# ----------------------------------------------------------------------------- loading


def read_text(path: str | Path) -> str:
    """A config file's text: UTF-8, with or without a byte-order mark."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: file not found" if not path.exists() else f"{path}: not a file")
    try:
        return path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text (byte {e.start}: {e.reason}); save it as UTF-8") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot be read ({e.strerror})") from None


MAX_DEPTH = 32  # tables and arrays nested deeper than any qjax key needs (the deepest: 4)


def nesting_depth(obj) -> int:
    """How deeply tables and arrays nest (iterative: a hostile file cannot exhaust the stack)."""
    depth, todo = 0, [(obj, 1)]
    while todo:
        node, d = todo.pop()
        if isinstance(node, (dict, list, tuple)):
            depth = max(depth, d)
            if d <= MAX_DEPTH:
                todo.extend((v, d + 1) for v in (node.values() if isinstance(node, dict) else node))
    return depth


def parse_toml(text: str, path: str | Path) -> dict:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    except RecursionError:
        raise ConfigError(f"{path}: tables or arrays nested too deeply (at most {MAX_DEPTH} levels)") from None
    if nesting_depth(raw) > MAX_DEPTH:
        raise ConfigError(f"{path}: tables or arrays nested too deeply (at most {MAX_DEPTH} levels)")
    return raw


def read_toml(path: str | Path) -> dict:
    return parse_toml(read_text(path), path)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"vehicle.com=[0.03,0.01,0]"`` -> (["vehicle", "com"], [0.03, 0.01, 0])."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE, e.g. vehicle.mass=1.6")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()  # a bare word: a string (e.g. sim.plant=paper)
    except RecursionError:
        parsed = None
    if parsed is None or nesting_depth(parsed) > MAX_DEPTH:
        raise ConfigError(f"--set {key.strip()}: value nested too deeply (at most {MAX_DEPTH} levels)")
    return key.strip().split("."), parsed


def set_path(raw: dict, path: list[str], value, what: str = "--set") -> None:
    node = raw
    for part in path[:-1]:
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"{what} {'.'.join(path)}: {part} is not a section")
        node = nxt
    node[path[-1]] = value


_MODELS: dict[int, type] = {}


def run_model() -> type[RunSpec]:
    """:class:`RunSpec` with a table per registered law's gains table (rebuilt when a law is
    registered)."""
    reg = controllers.registry()
    if reg.generation not in _MODELS:
        tables = {t: (schema, schema()) for t, (_, schema) in reg.tables().items()}
        _MODELS[reg.generation] = create_model("RunSpec", __base__=RunSpec, __module__=__name__, **tables)
    return _MODELS[reg.generation]


def _resolve_named(raw: dict, source: str) -> None:
    """Register the laws a config names by entry point or ``"package.module:NAME"`` before it is
    validated, so that their gains tables are known (an unknown name is reported by the field)."""
    names = raw.get("sim", {}).get("controllers", ()) if isinstance(raw.get("sim"), dict) else ()
    for name in names if isinstance(names, (list, tuple)) else ():
        if isinstance(name, str):
            try:
                controllers.registry().lookup(name)
            except ConfigError as e:
                if "cannot be" in str(e):  # a plug-in that fails to import or load: its own message
                    raise ConfigError(f"{source}: sim.{e}") from None


def validate(raw: dict, source: str = "config", origins: dict | None = None, alone: bool = True) -> RunSpec:
    """``origins``: ``{dotted key: file}`` for keys an override file set, so that a refusal of
    one names that file rather than ``source`` (it named the base config). ``alone``: the
    config is a study of its own; a sweep's base config is not (``False``), and the sweep runs
    :func:`check_laws` and :func:`check_inert` itself, with its file and its axes in view."""
    from qjax.sim import stl

    _resolve_named(raw, source)
    try:
        try:
            spec = run_model().model_validate(raw)
        except ValidationError as e:
            raise ConfigError(format_validation_error(e)) from None
        check_range(spec.model_dump(), spec.sim.dtype, "")
        # the requirements' thresholds too (in float32, pos_err < 1e39 was compared against inf)
        check_range({f"requirement.{r.name}.formula": [a[3] for a in stl.atoms_of(r.tree())] for r in spec.requirement}, spec.sim.dtype, "")
    except ConfigError as e:
        raise ConfigError(f"{_origin(str(e).split(': ', 1)[0], origins or {}, source)}: {e}") from None
    if alone:
        check_inert(spec, source, origins=origins)
        check_laws(spec, source)
    return spec


# settings that act only beside a partner: key -> partner; OFF: each one's value while it is
# off (a rotor fault applies from its time, a wind step starts at its time)
PARTNER = {"actuator.effectiveness": "actuator.fault_time", "actuator.fault_time": "actuator.effectiveness",
           "wind.step_velocity": "wind.step_time", "wind.step_ramp": "wind.step_time", "wind.step_time": "wind.step_velocity"}  # fmt: skip
OFF = {"actuator.effectiveness": 1.0, "actuator.fault_time": math.inf, "wind.step_velocity": 0.0, "wind.step_ramp": 0.0, "wind.step_time": math.inf}


# the settings an event switches, keyed by its time: while that time acts on no control period
# (:func:`too_late`), they act on nothing (a payload's time is checked whatever its mass: its mode
# is never drawn)
EVENT_SETTINGS = {"wind.gust.onset": ("wind.gust.peak", "wind.gust.length", "wind.gust.direction"),
                  "actuator.fault_time": ("actuator.effectiveness",), "wind.step_time": ("wind.step_velocity", "wind.step_ramp")}  # fmt: skip


def acts(key: str, value) -> bool:
    """Is ``value`` of a :data:`PARTNER` key other than its off value (in any component)?"""
    return bool(np.any(np.asarray(value, float) != OFF[key]))


def partner_off(partner: str) -> str:
    """Why a setting has no effect: its partner is off."""
    return f"{partner} is {OFF[partner]:g}" + " for every rotor" * (partner == "actuator.effectiveness") + f": set {partner}"


# a swept path under one of these prefixes turns the air model on (study.sampling.FEATURE_OF)
AIR_PATHS = ("wind.air_velocity", "wind.drag_", "wind.step_", "wind.turbulence.", "wind.gust.")
AIR_OFF = 'the air model is off (wind.model = "force", or "auto" with no air_velocity, turbulence, gust or wind step): set wind.model = "air"'


def _inert(spec: RunSpec, swept) -> Iterator[tuple[str, str]]:
    """``(key, why)`` for each setting of ``spec`` that its switches leave without effect."""
    if "payload.mass" not in swept and (spec.payload.mass > 0) != (spec.payload.mode != "none"):
        yield (("payload.mass", 'payload.mode is "none": set payload.mode = "attach" or "release"') if spec.payload.mass > 0
               else ("payload.mode", "payload.mass is 0: set payload.mass > 0"))  # fmt: skip
    given = dict(_flat(spec.model_dump()))
    for keys, why in switched_off(spec, swept):  # a value other than the default: the config means it
        yield from ((k, why) for k in keys if k not in swept and given[k] != _defaults()[k])


# the [controller] key of each part of the vehicle estimate a law declares it needs (LawSpec.needs)
ESTIMATE_KEYS = {"mass": "controller.mass_estimate", "force": "controller.gamma_xy0", "com": "controller.com0",
                 "inertia": "controller.inertia_estimate", "max_tilt": "controller.max_tilt_deg"}  # fmt: skip
TURBULENCE_KEYS = tuple(f"wind.turbulence.{k}" for k in TurbulenceSpec.model_fields)


def switched_off(spec: RunSpec, swept=frozenset()) -> Iterator[tuple[tuple[str, ...], str]]:
    """``(keys, why)``: settings (run-config keys) that act only through a switch which ``spec``
    leaves off and that no swept params path turns on: a scenario's settings, a partner's, a
    vehicle estimate no listed law reads, a reference field its kind does not read. The one
    statement of the rule, for a run config (:func:`check_inert`: a key set other than its
    default) and for a sweep's axes (a swept key, through :func:`spec_key`)."""
    value = lambda key: functools.reduce(getattr, key.split("."), spec)  # noqa: E731
    for key, partner in PARTNER.items():
        if partner not in swept and not acts(partner, value(partner)):
            yield (key,), partner_off(partner)
    w, tb = spec.wind, spec.wind.turbulence
    if tb.intensity == 0 and "wind.turbulence.intensity" not in swept:
        yield tuple(k for k in TURBULENCE_KEYS if k != "wind.turbulence.intensity"), "wind.turbulence.intensity is 0: set it > 0"
    elif max(tb.resolved()[0]) == 0 and "wind.turbulence.sigma" not in swept:
        yield (tuple(k for k in TURBULENCE_KEYS if k not in ("wind.turbulence.level", "wind.turbulence.sigma")),
               'wind.turbulence is off (level = "none", no sigma): set wind.turbulence.level or sigma')  # fmt: skip
    if w.gust.peak == 0 and "wind.gust.peak" not in swept:
        yield ("wind.gust.onset", "wind.gust.length", "wind.gust.direction"), "wind.gust.peak is 0 (no gust): set wind.gust.peak"
    if (spec.payload.mode == "none" or spec.payload.mass == 0) and "payload.mass" not in swept:
        yield ("payload.position", "payload.time", "payload.velocity"), 'there is no payload (payload.mode = "none" or payload.mass = 0)'
    if not w.air and not any(p.startswith(AIR_PATHS) for p in swept):  # a drag of 0 claims nothing, whatever the default
        yield tuple(k for k in ("wind.drag_linear", "wind.drag_quadratic") if any(value(k))), AIR_OFF
    needed = {need for name in spec.sim.controllers for need in controllers.spec_of(name).needs}
    if spec.actuator.tau_m is not None or spec.actuator.delay_steps > 0 or {"actuator.tau_m", "actuator.delay_steps"} & set(swept):
        needed.add("mass")  # the lagged motors and the command delay line start at the mass estimate's hover (rollout.initial_carry)
    for need, key in ESTIMATE_KEYS.items():
        if need not in needed:
            yield (key,), f"none of the controllers ({', '.join(spec.sim.controllers)}) reads it (it is part of the vehicle estimate a law declares it needs)"
    yield from _events_too_late(spec, swept)
    kind = spec.reference.kind
    unread = [f for f in ReferenceSpec.model_fields if f not in ("kind", "yaw_deg", "yaw_mode") + REFERENCE_READS[kind]]
    yield tuple(f"reference.{f}" for f in unread), f'reference.kind = "{kind}" does not read it (it reads {", ".join(REFERENCE_READS[kind])} and yaw_deg)'


def _events_too_late(spec: RunSpec, swept) -> Iterator[tuple[tuple[str, ...], str]]:
    """The settings of an event whose time, not swept, acts on no control period: a sweep that
    draws a gust's peak, a rotor's effectiveness or a wind step (the base config has none, so its
    own check does not apply) would record an event that no rollout had. A drawn ramp counts as
    a ramp (its rows start from zero)."""
    sim = spec.sim
    ramp = 1.0 if "wind.step_ramp" in swept else spec.wind.step_ramp
    for time, keys in EVENT_SETTINGS.items():
        t, zero = functools.reduce(getattr, time.split("."), spec), starts_from_zero(time, ramp)
        if time not in swept and too_late(time, t, sim.horizon, sim.dt, sim.dtype, zero):
            yield keys, f"{time} is {t:g} s, but it {event_rule(time, sim.horizon, sim.dt, sim.dtype, bool(zero))}: set {time}"


def spec_key(path: str) -> str:
    """The run-config key of a params path: the same name, but for an angle (``reference.yaw``:
    ``reference.yaw_deg``) and the vehicle estimate (``controller.gamma_z0``: ``mass_estimate``)."""
    estimate = {NEEDS[need]: key for need, key in ESTIMATE_KEYS.items()}
    return estimate.get(path) or (path + "_deg" if path + "_deg" in _defaults() else path)


@functools.cache
def _defaults() -> dict:
    return dict(_flat(RunSpec().model_dump()))


def _flat(tree: dict, prefix: str = ""):
    """``(dotted key, value)`` of every leaf of a nested dict."""
    for k, v in tree.items():
        yield from _flat(v, f"{prefix}{k}.") if isinstance(v, dict) else [(f"{prefix}{k}", v)]


def check_inert(spec: RunSpec, source: str, swept=frozenset(), origins: dict | None = None) -> None:
    """Refuse a setting that its partner leaves without effect (a study would read it as
    simulated): a rotor's lost effectiveness without a fault time, a wind step without its time,
    a payload's mass without its mode, quadratic drag without the air model, and the reverse;
    a setting other than its default of a scenario that is off, or of a reference field that
    its kind does not read. ``swept``: the params paths a sweep draws (a drawn partner gives the setting its effect; a
    drawn setting is the sweep's to check). ``origins``: as for :func:`validate`."""
    for key, why in _inert(spec, swept):
        raise ConfigError(f"{_origin(key, origins or {}, source)}: {key}: has no effect: {why}")


_LAWS_CHECKED: set = set()  # (family, id of its LawSpec) of the plug-in laws this process has traced


def check_laws(spec: RunSpec, source: str) -> None:
    """Each plug-in law of ``spec.sim.controllers`` is traced once per process (one step,
    abstractly: :func:`qjax.rollout.check_law`) when a config first names it, so that one that
    breaks its contract is refused in one line, naming ``source``, before anything runs; so is
    one whose ``needs`` or gains tables are not what its step reads (:func:`declared_reads`).
    qjax's own laws are not (their tests hold them to it)."""
    for name in spec.sim.controllers:
        law = controllers.spec_of(name)
        key = (law.family, id(law))
        if controllers.is_builtin(law) or key in _LAWS_CHECKED or (spec.sim.dtype == "float64" and not jax.config.jax_enable_x64):
            continue  # (float64 without x64: the run is refused later, for its precision; the trace guard still holds)
        try:
            p, cfg = to_params(spec, name), dataclasses.replace(spec.sim_config(trace_every=0), controller=law.family)
            rollout.check_law(p, cfg)
            problem = declared_reads(law, rollout.check_law(p, SimConfig(controller=law.family)))
        except LawError as e:
            raise LawError(f"{source}: controllers: {name}: {e}") from None
        if problem:
            raise LawError(f"{source}: controllers: {name}: {problem}")
        _LAWS_CHECKED.add(key)


def declared_reads(law, unread: set[str]) -> str | None:
    """What is wrong with what ``law`` declares it reads, given the params paths its step
    leaves ``unread`` (:func:`qjax.rollout.check_law`, every scenario off, so that only the law
    reads the vehicle estimate): a need it does not read (a sweep of it would be accepted and
    change nothing), one it reads undeclared (the config key would be refused as having no
    effect), or a gain of its tables that nothing reads. None when all agree."""
    for need, path in NEEDS.items():
        key = ESTIMATE_KEYS[need]
        if need in law.needs and path in unread:
            return f"{law.family}'s needs declare {need}, but its step never reads {path} (so {key} would change nothing): drop {need!r} from its needs"
        if need not in law.needs and path not in unread:
            return (f"{law.family}'s step reads {path} ({need} of the vehicle estimate), which its needs do not declare "
                    f"(so {key} would be refused as having no effect): add {need!r} to its needs")
    for table, cls in law.tables.items():
        for gain in cls.model_fields:
            if f"{law.table_path(table)}.{gain}" in unread:
                return (f"{law.family}'s table [{table}] declares {gain}, but its step never reads it "
                        f"(a sweep of {table}.{gain} would change nothing): read it, or remove it from the table")
    return None


def _origin(key: str, origins: dict, default: str) -> str:
    """The file that set ``key`` or the table above it (the last one to set it), else ``default``."""
    parts = key.split(".")
    for n in range(len(parts), 0, -1):
        if ".".join(parts[:n]) in origins:
            return origins[".".join(parts[:n])]
    below = [f for k, f in origins.items() if k.startswith(f"{key}.")]  # a table the file added (an unknown one)
    return below[-1] if below else default


def _leaf_keys(tree: dict, prefix: str = "") -> list[str]:
    out = []
    for k, v in tree.items():
        out += _leaf_keys(v, f"{prefix}{k}.") if isinstance(v, dict) else [f"{prefix}{k}"]
    return out


def check_range(tree, dtype: str, source: str, key: str = "") -> None:
    """Refuse a finite number that ``dtype`` cannot hold: in float32, 1e39 would be simulated as
    inf, and 1e-300 as 0 (a positive mass of 0 kg). A value that is accepted must be the value
    simulated, up to its rounding, so a nonzero one under the smallest normal number (where
    the rounding is no longer relative: 1e-45 is 1.4e-45) is refused too."""
    info = np.finfo(dtype)
    top, tiny = float(info.max), float(info.tiny)
    if isinstance(tree, dict):
        for k, v in tree.items():
            check_range(v, dtype, source, f"{key}.{k}" if key else str(k))
    elif isinstance(tree, (list, tuple)):
        for v in tree:
            check_range(v, dtype, source, key)
    elif isinstance(tree, float) and math.isfinite(tree) and not (tree == 0 or tiny <= abs(tree) <= top):
        wider = '; use sim.dtype = "float64"' if dtype == "float32" and abs(tree) >= np.finfo("float64").tiny else ""
        raise ConfigError(f"{source}: " * bool(source) + f"{key}: {tree:g} is beyond {dtype}'s range (0 or {tiny:.4g} <= |x| <= {top:.4g}){wider}")


def merge(raw: dict, other: dict) -> dict:
    """Deep-merge ``other`` into ``raw`` (tables merge, values replace)."""
    for k, v in other.items():
        if isinstance(v, dict) and isinstance(raw.get(k), dict):
            merge(raw[k], v)
        else:
            raw[k] = v
    return raw


def load(path: str | Path, overrides: list[str] | tuple[str, ...] = (), files: list | tuple = (), requirements: list | tuple = (),
         alone: bool = True, named: dict | None = None, requirements_from: str | None = None) -> RunSpec:
    """Read, override and validate a run config (see :func:`read`)."""
    raw, origins = read(path, overrides, files, requirements, named, requirements_from)
    return validate(raw, str(path), origins, alone)


def read(path: str | Path, overrides=(), files=(), requirements=(), named: dict | None = None,
         requirements_from: str | None = None) -> tuple[dict, dict]:
    """A run config's table with its overrides, and where each overridden key came from
    (``origins`` for :func:`validate` and :func:`check_inert`): override ``files`` (TOML, e.g.
    the ``tuned_gains.toml`` of ``qjax tune``) are merged first, then ``KEY=VALUE`` overrides;
    ``requirements`` (tables) are added to the config's ``[[requirement]]`` list, from the file
    ``requirements_from``. ``named``: ``{override: what gave it}`` (``{"sim.horizon=5":
    "paper.toml --horizon 5"}``), so that a refusal of its key names that, not the config."""
    raw, origins = read_toml(path), {}
    for f in files:
        table = read_toml(f)
        origins.update(dict.fromkeys(_leaf_keys(table), str(f)))
        merge(raw, table)
    if requirements:
        raw["requirement"] = [*raw.get("requirement", []), *requirements]
        if requirements_from is not None:
            origins.update({f"requirement.{r.get('name')}": requirements_from for r in requirements if isinstance(r, dict)})
    for text in overrides:
        key, value = parse_override(text)
        origins.pop(".".join(key), None)  # after the files: the base config's line, or what gave it, names it
        if named and text in named:
            origins[".".join(key)] = named[text]
        set_path(raw, key, value)
    return raw, origins


# ----------------------------------------------------------------------------- to pytrees


def check_precision(dtype: str) -> None:
    """float64 needs JAX's x64 mode, a process-wide switch: refused (one line saying how to turn
    it on) rather than flipped here, so building params never changes the process's JAX."""
    if dtype == "float64" and not jax.config.jax_enable_x64:
        raise PrecisionError('sim.dtype: "float64" needs JAX\'s 64-bit mode, which is process-wide: call qjax.enable_x64() first '
                             "(qjax's CLI does when a config asks for float64)")


def _vector_fields(section) -> set[str]:
    """Fields whose spec allows a scalar or one value per axis: broadcast to 3 (from the annotations)."""
    out = set()
    for name, info in type(section).model_fields.items():
        args = [a for a in typing.get_args(info.annotation)]
        if any(typing.get_origin(a) is tuple for a in args) and any(a in (float, int) or typing.get_origin(a) is Annotated for a in args):
            out.add(name)
    return out


def _leaves(cls, section, cast, **explicit):
    """A params dataclass from the same-named fields of a spec section (scalars given per axis
    broadcast to 3); ``explicit`` holds the fields that are real conversions or derived."""
    vec = _vector_fields(section) if section is not None else set()
    values = {}
    for f in dataclasses.fields(cls):
        if f.name in explicit:
            x = explicit[f.name]
            values[f.name] = x if dataclasses.is_dataclass(x) or isinstance(x, Table) else cast(x)
            continue
        v = getattr(section, f.name)
        values[f.name] = cast(np.broadcast_to(np.asarray(v, float), (3,)) if f.name in vec else v)
    return cls(**values)


def _tables(spec: RunSpec, cast) -> tuple[dict, dict]:
    """The params of every gains table: built-in tables as their typed classes (fields of
    ``Controller``), the tables of plug-in laws listed in ``sim.controllers`` under ``plugins``."""
    typed, plugins = {}, {}
    listed = {controllers.family_of(c) for c in spec.sim.controllers}
    for table, (law, schema) in controllers.registry().tables().items():
        values = getattr(spec, table).leaves()
        vec = _vector_fields(getattr(spec, table))
        leaves = {k: cast(np.broadcast_to(np.asarray(v, float), (3,)) if k in vec else v) for k, v in values.items()}
        if table in law.params_classes:
            typed[table] = law.params_classes[table](**leaves)
        elif law.family in listed:
            plugins[table] = Table(leaves)
    return typed, plugins


def to_params(spec: RunSpec, controller: str = "adaptive") -> Params:
    """Params pytree of one rollout (dtype from ``spec.sim.dtype``). Fields map by name from
    their spec section; the explicit ones below are conversions (degrees, defaults taken from
    the vehicle) or derived values."""
    check_precision(spec.sim.dtype)
    dt = jnp.dtype(spec.sim.dtype)
    a = lambda x: jnp.asarray(np.asarray(x, dtype=np.float64), dtype=dt)  # noqa: E731
    v, w, c, r = spec.vehicle, spec.wind, spec.controller, spec.reference
    az, axy, acom = controllers.switches(controller)
    sig, length = w.turbulence.resolved()
    noise_std, bias, walk = spec.sensors.arrays()
    typed, plugins = _tables(spec, a)
    return Params(
        vehicle=_leaves(Vehicle, v, a, inertia=v.inertia_matrix(), arm_length=v.geometry()[0], rotor_dir=v.geometry()[1], rotor_spin=v.geometry()[2]),
        wind=_leaves(Wind, w, a, turbulence=_leaves(Turbulence, w.turbulence, a, sigma=sig, length=length), gust=_leaves(Gust, w.gust, a)),
        controller=_leaves(
            Controller, c, a, adapt_z=az, adapt_xy=axy, adapt_com=acom,
            gamma_z0=c.mass_estimate * GRAVITY, max_tilt=math.radians(c.max_tilt_deg),
            thrust_coeff=c.assumed_thrust_coeff or v.thrust_coeff, drag_coeff=c.assumed_drag_coeff or v.drag_coeff,
            arm_length=c.assumed_arm_length or v.arm_length, inertia=c.inertia_estimate or np.diag(v.inertia_matrix()),
            plugins=Table(plugins), **typed,
        ),
        reference=_leaves(Reference, r, a, yaw=math.radians(r.yaw_deg), start_yaw=math.radians(r.start_yaw_deg)),
        initial=_leaves(Initial, spec.initial, a, euler=np.radians(spec.initial.euler_deg)),
        payload=_leaves(Payload, spec.payload, a),
        sensors=_leaves(Sensors, spec.sensors, a, noise_std=noise_std, bias=bias, bias_walk=walk),
        actuator=_leaves(Actuator, spec.actuator, a, tau_m=spec.actuator.tau_m or 0.02),
        noise=Noise(seed=jnp.asarray(spec.sim.seed, jnp.uint32), sample=jnp.asarray(spec.sim.noise_sample, jnp.uint32)),
    )  # fmt: skip


def stack(params: list[Params]) -> Params:
    """Stack single-rollout params into a batch (leading axis)."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *params)


def unstack(params: Params, i: int) -> Params:
    return jax.tree.map(lambda x: x[i], params)
