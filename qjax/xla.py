"""XLA options passed per program, never through the process's environment.

On CPU, qjax compiles every program with ``xla_cpu_copy_insertion_use_region_analysis``:
XLA's copy insertion then proves more loop-carried buffers dead before they are overwritten.
On the all-on scenario's loop it halved the copies (462 -> 247) and ran 1.19x faster
(interleaved in one process); it only moves data, so results are bit for bit the same (the
paper case's golden test holds). Passing it per program (``jax.jit(..., compiler_options=)``)
leaves ``XLA_FLAGS`` and every other program in the process alone; a backend that refuses the
option compiles without it.

On x86-64 every program is also compiled for at most AVX2 (``xla_cpu_max_isa``), so that a
result is the same bit for bit on machines with and without AVX-512: the paper case recorded on
an AVX-512 machine differed on an AVX2 one in the last bits (1 ulp of a float32 position, 3 ulps
of a float64 one), which broke the golden test and the bit-exact replay of a folder made on
another machine. (Whether AVX-512 would be faster is a ``qjax bench`` question; a faster width
that changes results would have to be chosen explicitly, for every machine alike.)
"""

from __future__ import annotations

import functools
import platform
import time

import jax
import numpy as np

CPU_OPTIONS = {"xla_cpu_copy_insertion_use_region_analysis": True}
if platform.machine().lower() in ("x86_64", "amd64"):
    CPU_OPTIONS["xla_cpu_max_isa"] = "AVX2"  # the same bits with and without AVX-512 (see above)


@functools.cache
def options() -> dict:
    """The options for the default backend (asked only when a program first runs or lowers,
    so that importing qjax does not start JAX's backend)."""
    return dict(CPU_OPTIONS) if jax.default_backend() == "cpu" else {}


class jit:
    """``jax.jit`` with :func:`options`, made at the first call or ``lower`` (see above); the
    same keyword arguments as ``jax.jit``. Use as ``jit(f, static_argnames=...)`` or as a
    decorator through ``functools.partial(jit, ...)``."""

    def __init__(self, fun, **kwargs):
        self.fun, self.kwargs, self._jitted = fun, kwargs, None
        functools.update_wrapper(self, fun)

    def _get(self):
        if self._jitted is None:
            try:
                self._jitted = jax.jit(self.fun, compiler_options=options(), **self.kwargs)
            except (TypeError, ValueError):  # a JAX without per-program options: plain jit
                self._jitted = jax.jit(self.fun, **self.kwargs)
        return self._jitted

    def __call__(self, *args, **kwargs):
        try:
            return self._get()(*args, **kwargs)
        except Exception as e:  # noqa: BLE001  (a backend that refuses the option: once, then without it)
            if not options() or "compiler_options" in self.kwargs or "xla_cpu" not in str(e):
                raise
            self._jitted = jax.jit(self.fun, **self.kwargs)
            return self._jitted(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self._get().lower(*args, **kwargs)

    def cache_size(self) -> int:
        """How many programs this function has compiled (0 before its first call)."""
        return 0 if self._jitted is None else self._jitted._cache_size()


def interleaved_times(calls: dict, rounds: int) -> dict:
    """Seconds of each of ``calls`` (name -> a function of nothing, whose result is waited
    for), over ``rounds`` rounds in rotated order, so that a drift of the machine or a place in
    the round hits every call alike: name -> the list of its times. Warm the calls first."""
    names = list(calls)
    times: dict = {name: [] for name in names}
    for r in range(rounds):
        for name in names[r % len(names):] + names[: r % len(names)]:
            t0 = time.perf_counter()
            jax.block_until_ready(calls[name]())
            times[name].append(time.perf_counter() - t0)
    return times


def cost_ratio(costly, base, rounds: int = 1) -> float:
    """``costly``'s time over ``base``'s (functions of nothing), both run once to warm, then
    timed in ``rounds`` interleaved rounds (medians)."""
    jax.block_until_ready((costly(), base()))
    times = interleaved_times({"costly": costly, "base": base}, rounds)
    return float(np.median(times["costly"]) / max(np.median(times["base"]), 1e-9))
