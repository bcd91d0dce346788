"""Position/yaw control laws, one module each, behind one interface (:mod:`.interface`).

A *controller name* (what a sweep lists) is a law *family* (what compiles: the static
``SimConfig.controller``) plus data switches, so names of one family share one compiled
rollout and run side by side in one batch. The built-in laws register themselves here through
the same :class:`~qjax.controllers.interface.LawSpec` a user's law uses:

===================  ==============  ======================================================
name                 family          switches (adapt_z, adapt_xy, adapt_com)
===================  ==============  ======================================================
adaptive             adaptive        (1, 1, 1): the paper's reduced law (11)-(15)
non_adaptive         adaptive        (1, 0, 0): gamma_z still adapts (eq. 12), no wind, no CoM
adaptive_full        adaptive_full   (1, 1, 1): the full-regressor law of Sec. III
pid                  pid             (1, 1, 0): PID with feedforward, integrators on
geometric            geometric       (0, 0, 0): Lee et al. (2010) SE(3) tracking
geometric_integral   geometric       (1, 1, 0): the same with an integral of the position error
===================  ==============  ======================================================

``adapt_z``/``adapt_xy`` switch a law's constant-force estimate (adaptation or integral) per
channel; ``adapt_com`` switches CoM estimation.
"""

from __future__ import annotations

from qjax.controllers import adaptive, adaptive_full, contract, geometric, pid
from qjax.controllers.interface import LawSpec, Variant, register_controller, registry

_BUILTIN_LAWS = (adaptive.LAW, adaptive_full.LAW, pid.LAW, geometric.LAW)
for _spec in _BUILTIN_LAWS:
    register_controller(_spec)
BUILTIN = ("adaptive", "non_adaptive", "adaptive_full", "pid", "geometric", "geometric_integral")

__all__ = ["LawSpec", "Variant", "register_controller", "registry", "family", "is_builtin", "family_of", "spec_of", "switches", "names", "BUILTIN"]


def family(name: str) -> LawSpec:
    """The law of a family name (``SimConfig.controller``), as the rollout calls it: a law from
    outside qjax is held to its contract while it is traced (:mod:`.contract`)."""
    try:
        spec = registry().families[name]
    except KeyError:
        raise ValueError(f"sim.controller: unknown family {name!r}; allowed: {', '.join(registry().families)}") from None
    return spec if is_builtin(spec) else contract.checked(spec)


def is_builtin(spec: LawSpec) -> bool:
    """Is ``spec`` one of qjax's own laws?"""
    return any(spec is law for law in _BUILTIN_LAWS)


def spec_of(controller: str) -> LawSpec:
    return registry().lookup(controller)[0]


def family_of(controller: str) -> str:
    return spec_of(controller).family


def switches(controller: str) -> tuple[float, float, float]:
    return registry().lookup(controller)[1].switches


def names() -> tuple[str, ...]:
    """Every controller name known now (built-in, registered, installed)."""
    return registry().all_names()
