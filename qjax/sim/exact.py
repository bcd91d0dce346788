"""Elementary functions from multiplies, adds, divides, roundings and exponent manipulation
(``frexp``, ``ldexp``) only.

Two reasons. Speed: XLA's CPU fusion counts ``sin`` and ``cos`` as cheap and copies each, with
its own full range reduction, into every consumer's loop; :func:`sincos` gives the pair from
one reduction, and :func:`sincos_turns` needs no rounding at all for Box-Muller's angle (with
them in Box-Muller, all-on ran 1.5x faster, interleaved in one process). Reproducibility: XLA's ``log`` took different code paths in
different loops, so a noise draw depended on the program around it; these functions leave
only XLA's choice of where to fuse a multiply and an add into an FMA, which differs between
its scalar code (a batch of one row per device) and its vector code, and which the sweep
removes by giving every device at least two rows (``qjax.study.sweep.MIN_ROWS_PER_DEVICE``).
Each function is tested against a long-double reference.

Constants such as ``pi / 2`` and ``log 2`` are split Cody-Waite style (:func:`split`) so that
the argument reduction ``x - n c`` is exact for moderate ``n``.
"""

from __future__ import annotations

import math
from fractions import Fraction

import jax
import jax.numpy as jnp

PI = Fraction("3.14159265358979323846264338327950288419716939937510582097494459")
LN2 = Fraction("0.693147180559945309417232121458176568075500134360255254120680009")


def split(c: Fraction, bits: int) -> tuple[float, float, float]:
    """``c`` as three floats of at most ``bits`` significant bits each (so ``n * part`` is exact
    for integers ``n`` of up to ``p - bits`` bits in a ``p``-bit format)."""
    parts = []
    for _ in range(3):
        e = math.frexp(float(c))[1]
        part = Fraction(math.floor(c * Fraction(2) ** (bits - e))) / Fraction(2) ** (bits - e)
        parts.append(float(part))
        c -= part
    return tuple(parts)


def _double(x) -> bool:
    return jnp.dtype(x.dtype).itemsize == 8


_HALF_PI = {False: split(PI / 2, 12), True: split(PI / 2, 26)}
_LN2 = {False: split(LN2, 12), True: split(LN2, 26)}


def _frexp_normal(x):
    """``(m, e)`` with ``x = m 2^e``, ``m`` in [1/2, 1), for positive *normal* ``x``, read off the
    bits (``jnp.frexp`` also handles zeros, subnormals and infinities, with selects that cost
    as much as the rest of :func:`log`)."""
    double = _double(x)
    ints, bits, bias = (jnp.int64, 52, 1022) if double else (jnp.int32, 23, 126)
    b = jax.lax.bitcast_convert_type(x, ints)
    frac = ints((1 << bits) - 1)
    m = jax.lax.bitcast_convert_type((b & frac) | ints(bias << bits), x.dtype)
    return m, (b >> bits) - bias


@jax.custom_jvp
def log(x):
    """``log x`` for positive normal ``x`` (no zeros, subnormals or infinities): the exponent
    and the mantissa ``m`` from the bits, ``m`` in [sqrt(1/2), sqrt(2)), by the series
    ``log m = 2 atanh(s)``, ``s = (m - 1) / (m + 1)``, ``|s| < 0.172`` (within 2 ulp, tested; a
    divide-free polynomial in ``m - 1`` measured no faster in the all-on step)."""
    m, e = _frexp_normal(x)
    low = m < math.sqrt(0.5)
    m, e = jnp.where(low, 2 * m, m), jnp.where(low, e - 1, e)
    t = (m - 1) / (m + 1)
    t2 = t * t
    series = jnp.zeros_like(t)
    for k in range(10 if _double(x) else 4, -1, -1):  # odd powers up to t^21 / t^9
        series = series * t2 + 1.0 / (2 * k + 1)
    return e.astype(x.dtype) * math.log(2.0) + 2 * t * series


@jax.custom_jvp
def exp(x):
    """``e^x``: ``x = n log 2 + r`` (``log 2`` in three parts), ``|r| <= log(2) / 2``, the Taylor
    polynomial of ``e^r`` (float32: to ``r^8``, float64: to ``r^15``; the first omitted terms
    are below 1e-10 and 1e-20), scaled by ``2^n`` (``ldexp``). ``x`` below the smallest normal's
    log gives 0 (no subnormals); above the largest float's, inf."""
    p1, p2, p3 = _LN2[_double(x)]
    lo, hi = (-708.0, 709.0) if _double(x) else (-87.0, 88.0)
    xc = jnp.clip(x, lo, hi)
    n = jnp.round(xc * (1 / math.log(2.0)))
    r = ((xc - n * p1) - n * p2) - n * p3
    poly = jnp.zeros_like(r)
    for k in range(15 if _double(x) else 8, -1, -1):
        poly = poly * r + 1.0 / math.factorial(k)
    y = jnp.ldexp(poly, n.astype(jnp.int32))
    return jnp.where(x < lo, 0.0, jnp.where(x > hi, jnp.inf, y))


# Each function's derivative is the exact function's, from its own value (``exp' = exp``,
# ``sin' = cos``), not the polynomial's through its reduction and quadrant selects: cheaper in
# a gradient (the transposed selects are what made float32 ``atan2``'s cost, see
# qjax.sim.rotations) and as accurate.
@log.defjvp
def _log_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return log(x), dx / x


@exp.defjvp
def _exp_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    y = exp(x)
    return y, y * dx


def _sincos_quadrant(n, r):
    """``(sin, cos)`` of ``n pi/2 + r`` for integer-valued ``n`` and ``|r| <= pi/4``: the Taylor
    polynomials at 0 (float32: to ``r^9`` and ``r^10``, whose first omitted terms are below
    2e-9 at ``pi/4``; float64: to ``r^17`` and ``r^18``, below 1e-19), then the quadrant
    ``n mod 4`` by swaps and signs."""
    r2 = r * r
    s, c = jnp.zeros_like(r), jnp.zeros_like(r)
    for k in range(8 if _double(r) else 4, -1, -1):
        s = s * r2 + (-1) ** k / math.factorial(2 * k + 1)
    for k in range(9 if _double(r) else 5, -1, -1):
        c = c * r2 + (-1) ** k / math.factorial(2 * k)
    s = s * r
    q = n.astype(jnp.int32) & 3  # n mod 4 (two's complement), cheaper than a float remainder
    odd = (q & 1) == 1
    s, c = jnp.where(odd, c, s), jnp.where(odd, s, c)
    return jnp.where(q >= 2, -s, s), jnp.where((q == 1) | (q == 2), -c, c)


@jax.custom_jvp
def sincos(x):
    """``(sin x, cos x)`` from one reduction ``x = n pi/2 + r`` (``pi/2`` in three parts; exact
    for ``|x|`` below about 6000 rad in float32), then :func:`_sincos_quadrant`.

    Besides the reproducible bits: XLA's CPU fusion counts ``sin`` and ``cos`` as cheap and
    copies each, with its own full range reduction, into every consumer's loop; the pair from
    one reduction measured several times cheaper per noisy attitude or Box-Muller pair."""
    p1, p2, p3 = _HALF_PI[_double(x)]
    n = jnp.round(x * (2 / math.pi))
    return _sincos_quadrant(n, ((x - n * p1) - n * p2) - n * p3)


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


@jax.custom_jvp
def sincos_turns(u):
    """``(sin, cos)`` of ``2 pi u`` (``u`` in turns). The reduction is exact: ``4u`` and
    ``4u - round(4u)`` are exact in floating point (so quarter turns give exactly 0 and +-1,
    and a "1 - cos" gust peaks at exactly its peak)."""
    t = 4 * u
    n = jnp.round(t)
    return _sincos_quadrant(n, (t - n) * (math.pi / 2))


@sincos_turns.defjvp
def _sincos_turns_jvp(primals, tangents):
    (u,), (du,) = primals, tangents
    s, c = sincos_turns(u)
    w = du * (2 * math.pi)
    return (s, c), (c * w, -s * w)


def together(a, b):
    """``(a, b)`` (two arrays of one 32- or 64-bit dtype) computed in one XLA loop, bit for bit.

    XLA's CPU backend does no multi-output fusion here: two outputs are two loops, and each
    recomputes everything they share (for the two words of one Threefry hash, all 20 rounds;
    for a Box-Muller pair, the log, the square root's input and the sincos). As the two
    operands of one ``lax.reduce`` (an OR of their bits with a stacked zero) they are fused
    into one kernel, which computes what they share once: all-on ran 1.16x faster with it on
    the words and the normals."""
    dtype = a.dtype
    ints = {4: jnp.uint32, 8: jnp.uint64}[jnp.dtype(dtype).itemsize]
    a, b = (jax.lax.bitcast_convert_type(x, ints) for x in (a, b))
    z = jnp.zeros_like(a)
    ra, rb = jax.lax.reduce((jnp.stack([a, z]), jnp.stack([b, z])), (ints(0), ints(0)), lambda x, y: (x[0] | y[0], x[1] | y[1]), (0,))
    return jax.lax.bitcast_convert_type(ra, dtype), jax.lax.bitcast_convert_type(rb, dtype)
