"""Position/yaw control laws, one module each, behind one interface (:mod:`.common`).

A *controller name* (what a sweep lists) is a law *family* (what compiles: the static
``SimConfig.controller``) plus data switches, so names of one family share one compiled
rollout and run side by side in one batch:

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

from types import ModuleType

from qjax.controllers import adaptive, adaptive_full, geometric, pid

FAMILIES: dict[str, ModuleType] = {"adaptive": adaptive, "adaptive_full": adaptive_full, "pid": pid, "geometric": geometric}

CONTROLLERS: dict[str, tuple[str, tuple[float, float, float]]] = {
    "adaptive": ("adaptive", (1.0, 1.0, 1.0)),
    "non_adaptive": ("adaptive", (1.0, 0.0, 0.0)),
    "adaptive_full": ("adaptive_full", (1.0, 1.0, 1.0)),
    "pid": ("pid", (1.0, 1.0, 0.0)),
    "geometric": ("geometric", (0.0, 0.0, 0.0)),
    "geometric_integral": ("geometric", (1.0, 1.0, 0.0)),
}

def family(name: str) -> ModuleType:
    try:
        return FAMILIES[name]
    except KeyError:
        raise ValueError(f"sim.controller: unknown family {name!r}; allowed: {', '.join(FAMILIES)}") from None


def family_of(controller: str) -> str:
    try:
        return CONTROLLERS[controller][0]
    except KeyError:
        raise ValueError(f"controllers: unknown {controller!r}; allowed: {', '.join(CONTROLLERS)}") from None
