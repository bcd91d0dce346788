"""The public interface of a position/yaw control law, and the registry qjax finds laws in.

A law is a :class:`LawSpec`: four pure functions and the gains tables it declares. The six
built-in controllers are registered through it exactly as a user's law is, in one of three ways:

* from Python: ``qjax.register_controller(SPEC)``;
* from an installed package: an entry point in the group ``qjax.controllers`` whose object is
  a ``LawSpec`` (``pip install`` of the package makes its controller names known to the CLI);
* in a config: ``controllers = ["package.module:NAME"]`` imports ``NAME`` from the module.

The functions (scalars on the hot path; every argument is a JAX value or a NamedTuple of them):

* ``law(c: qjax.sim.params.Controller) -> Law``: the per-rollout constants, built once before the
  scan. A law's own gains table is ``c.plugins.<table>`` (built-in tables are typed fields of
  ``c``); ``c`` also holds what the law knows of the vehicle: ``gamma_z0`` (its mass estimate
  times g), ``gamma_xy0``, ``com0``, ``inertia`` (diagonal), ``max_tilt``, and the switches
  ``adapt_z``, ``adapt_xy``, ``adapt_com`` of its variant;
* ``initial_state(c) -> State`` (a NamedTuple of scalars);
* ``control(state, law, ref, meas, dt, ref_at, t) -> (Command, next State)``: ``ref`` is the
  reference point at ``t`` (:class:`qjax.sim.reference.RefPoint`), ``ref_at(s)`` evaluates it at
  any time (for feedforward by differentiation), ``meas`` the measured state
  (:class:`qjax.controllers.common.Measured`). The command is the collective thrust and the
  moments about the CoM estimate (:class:`qjax.controllers.common.Command`); the rollout
  allocates it to rotors with the controller's assumed rotor constants;
* ``estimates(state, law) -> Estimates``: what the law believes of the constant force, the CoM
  (the allocation uses it) and the mass, for traces and the results table.

What a law reads of the vehicle estimate is declared in ``needs`` (``NEEDS`` lists the
choices), so that a swept estimate no listed law reads is refused as having no effect; a
plug-in's ``needs`` and gains are checked against what its step reads
(:func:`qjax.config.declared_reads`).
"""

from __future__ import annotations

import dataclasses
import importlib
from types import MappingProxyType
from typing import Callable, Mapping

from qjax.errors import ConfigError
from qjax.schema import GainTable

ENTRY_POINT_GROUP = "qjax.controllers"
# what a law may read of the controller's vehicle estimate: the params leaf behind each
NEEDS = {"mass": "controller.gamma_z0", "force": "controller.gamma_xy0", "com": "controller.com0", "inertia": "controller.inertia",
         "max_tilt": "controller.max_tilt"}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Variant:
    """One controller name of a law: its switches ``(adapt_z, adapt_xy, adapt_com)`` (data, so
    the variants of a law share one compile), the gains ``qjax tune`` changes by default
    (None: every tunable gain of the law's tables) and the gains of its tables that its
    switches leave without effect (``idle``: a sweep that draws one for this variant alone is
    refused, as for a gain no listed law reads)."""

    switches: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tunable: tuple[str, ...] | None = None
    idle: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class LawSpec:
    """A control law as qjax runs it.

    ``family`` names the compiled law (``SimConfig.controller``); ``tables`` the gains tables it
    declares (config table ``[name]``, params ``controller.<name>`` for a built-in table with a
    typed params class, ``controller.plugins.<name>`` otherwise); ``reads`` the other gains
    (params path prefixes) it reads; ``variants`` its controller names."""

    family: str
    law: Callable
    initial_state: Callable
    control: Callable
    estimates: Callable
    tables: Mapping[str, type[GainTable]]
    variants: Mapping[str, Variant]
    reads: tuple[str, ...] = ()
    needs: tuple[str, ...] = ()
    doc: str = ""
    params_classes: Mapping[str, type] = dataclasses.field(default_factory=dict)  # built-in tables only

    def __post_init__(self):
        unknown = [n for n in self.needs if n not in NEEDS]
        if unknown:
            raise ValueError(f"LawSpec {self.family}: needs: unknown {unknown[0]!r}; allowed: {', '.join(NEEDS)}")
        if not self.variants:
            raise ValueError(f"LawSpec {self.family}: needs at least one variant (a controller name)")
        for name, t in self.tables.items():
            if not (isinstance(t, type) and issubclass(t, GainTable)):
                raise ValueError(f"LawSpec {self.family}: tables.{name}: must be a qjax.schema.GainTable subclass")
        gains = {g for t in self.tables.values() for g in t.model_fields}
        for name, v in self.variants.items():
            if set(v.idle) - gains:
                raise ValueError(f"LawSpec {self.family}: variants.{name}.idle: {sorted(set(v.idle) - gains)[0]!r} is no gain of its tables")

    def table_path(self, table: str) -> str:
        """The params path of one of the law's tables."""
        return f"controller.{table}" if table in self.params_classes else f"controller.plugins.{table}"

    def idle_paths(self, v: Variant) -> tuple[str, ...]:
        """The params paths of the gains that variant ``v``'s switches leave without effect."""
        return tuple(f"{self.table_path(t)}.{g}" for t, cls in self.tables.items() for g in v.idle if g in cls.model_fields)

    def read_prefixes(self) -> tuple[str, ...]:
        """Every params prefix of a gain the law reads (its own tables and ``reads``)."""
        return tuple(self.table_path(t) + "." for t in self.tables) + self.reads

    def gain_sections(self) -> dict[str, str]:
        """``{gain: table}`` over every gain the law reads (its own tables first, then ``reads``:
        a prefix ending in "." is a whole table, otherwise one gain)."""
        out: dict[str, str] = {}
        for prefix in self.read_prefixes():
            parts = prefix.removeprefix("controller.").removeprefix("plugins.").split(".")
            table, gain = parts[0], (parts[1] if len(parts) > 1 else "")
            for g in ([gain] if gain else list(_REGISTRY.table_schema(table).model_fields)):
                out.setdefault(g, table)
        return out

    def tunable(self, v: Variant) -> tuple[str, ...]:
        """The gains ``qjax tune`` changes by default for one of the law's variants."""
        if v.tunable is not None:
            return v.tunable
        sections = self.gain_sections()
        return tuple(g for g, t in sections.items() if _is_tunable(_REGISTRY.table_schema(t), g))


def _is_tunable(schema: type[GainTable], gain: str) -> bool:
    extra = schema.model_fields[gain].json_schema_extra or {}
    return bool(extra.get("tunable", False))


class Registry:
    """Law families and controller names. Entry points are read once, on the first lookup of a
    name that is not registered (or when all names are listed)."""

    def __init__(self):
        self.families: dict[str, LawSpec] = {}
        self.names: dict[str, tuple[str, Variant]] = {}
        self.generation = 0  # bumped on every change (config tables are rebuilt from it)
        self._entry_points_read = False

    def register(self, spec: LawSpec, aliases: Mapping[str, str] = MappingProxyType({})) -> LawSpec:
        if not isinstance(spec, LawSpec):
            raise ConfigError(f"register_controller: expected a qjax.LawSpec, got {type(spec).__name__}")
        old = self.families.get(spec.family)
        if old is spec:
            self._alias(spec, aliases)
            return spec
        if old is not None:
            raise ConfigError(f"register_controller: a law family {spec.family!r} is registered already")
        clash = [n for n in spec.variants if n in self.names] + [t for t in spec.tables if t in self.tables()]
        if clash:
            raise ConfigError(f"register_controller: {spec.family}: the name {clash[0]!r} is taken by another law")
        self.families[spec.family] = spec
        for name, variant in spec.variants.items():
            self.names[name] = (spec.family, variant)
        self._alias(spec, aliases)
        self.generation += 1
        return spec

    def _alias(self, spec: LawSpec, aliases: Mapping[str, str]) -> None:
        for alias, target in aliases.items():
            if alias not in self.names:
                self.names[alias] = (spec.family, spec.variants[target])
                self.generation += 1

    def tables(self) -> dict[str, tuple[LawSpec, type[GainTable]]]:
        return {t: (spec, schema) for spec in self.families.values() for t, schema in spec.tables.items()}

    def table_schema(self, table: str) -> type[GainTable]:
        return self.tables()[table][1]

    def lookup(self, name: str) -> tuple[LawSpec, Variant]:
        if name not in self.names and ":" in name:
            self._import_reference(name)
        if name not in self.names:
            self.read_entry_points()
        try:
            family, variant = self.names[name]
        except KeyError:
            raise ConfigError(f"controllers: unknown {name!r}; allowed: {', '.join(self.all_names())} or \"package.module:NAME\"") from None
        return self.families[family], variant

    def _import_reference(self, ref: str) -> None:
        module, _, attr = ref.partition(":")
        try:
            obj = getattr(importlib.import_module(module), attr)
        except Exception as e:  # the module's own code may raise anything: it names itself, it does not take qjax down
            raise ConfigError(f"controllers: {ref!r} cannot be imported ({type(e).__name__}: {e})") from None
        if not isinstance(obj, LawSpec):
            raise ConfigError(f"controllers: {ref!r} is a {type(obj).__name__}, not a qjax.LawSpec")
        self.register(obj, {ref: next(iter(obj.variants))})

    def read_entry_points(self) -> None:
        if self._entry_points_read:
            return
        self._entry_points_read = True
        from importlib.metadata import entry_points

        for ep in entry_points(group=ENTRY_POINT_GROUP):
            try:
                obj = ep.load()
            except Exception as e:  # a broken plug-in names itself, it does not take qjax down
                raise ConfigError(f"entry point {ep.name} = {ep.value!r} ({ENTRY_POINT_GROUP}) cannot be loaded ({type(e).__name__}: {e})") from None
            if obj is not self.families.get(getattr(obj, "family", None)):
                self.register(obj)

    def all_names(self) -> tuple[str, ...]:
        self.read_entry_points()
        return tuple(n for n in self.names if ":" not in n)


_REGISTRY = Registry()


def registry() -> Registry:
    return _REGISTRY


def register_controller(spec: LawSpec) -> LawSpec:
    """Make a law's controller names known to every qjax command of this process (a study in
    other processes, ``--num-processes`` or ``qjax replay`` later, needs the entry point or the
    ``"package.module:NAME"`` form)."""
    return _REGISTRY.register(spec)
