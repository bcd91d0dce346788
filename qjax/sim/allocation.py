"""Thrust allocation: eq. (6) ``[Z, K, M, N] = B_v(r_C) u`` with ``u = w^2`` and its inverse (7).

Geometry (the frame of :mod:`qjax.plant`): body z up along the thrust, rotor 1 on +x_b, rotors
numbered counter-clockwise seen from above (2 on +y_b, 3 on -x_b, 4 on -y_b), arm ``l``.
A thrust ``f e_z`` at ``p`` has moment ``p x f e_z = (p_y f, -p_x f, 0)``, so about O_b

    K = b l (u2 - u4),   M = b l (u3 - u1),   N = d (-u1 + u2 - u3 + u4).

(The paper prints ``M = l (f1 - f3)``, which holds for a z-down body; with z up the sign flips.)
Rotors 1 and 3 spin so that their drag moment is along -z_b, rotors 2 and 4 along +z_b.

Moments about a centre of mass at ``r = (r_x, r_y, .)`` (z does not matter, as the paper notes):

* ``exact``: every rotor's arm about the CoM, ``(p_i - r) x f_i e_z``:
  ``K = K_O - r_y Z``, ``M = M_O + r_x Z`` (the offset moves all four arms);
* ``paper``: the shortcut of eq. (6): only the two rotors on the offset's axis change arm,
  ``K = b[(l - r_y) u2 - (l + r_y) u4]``, ``M = b[(l + r_x) u3 - (l - r_x) u1]``.
  The printed signs of eq. (6) (``+r`` in both rows) cannot both hold in a right-handed frame
  (``r x F`` gives ``-r_y`` and ``+r_x``); we keep the paper's structure with geometric signs.

The inverses are closed forms, verified by ``B(r) @ allocate(I) == I`` in the tests (the
inverse printed in the paper is not the inverse of its eq. (6)).
"""

from __future__ import annotations

import jax.numpy as jnp

KINDS = ("exact", "paper")


def _check(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"sim.allocation: unknown kind {kind!r}; allowed: {', '.join(KINDS)}")


def matrix(kind: str, rx, ry, b, d, l):  # noqa: E741
    """B_v(r) as a (4, 4) array: rows Z, K, M, N (moments about the CoM); columns u1..u4."""
    _check(kind)
    zero = jnp.zeros_like(rx)
    if kind == "exact":
        k_row = [-ry, l - ry, -ry, -(l + ry)]
        m_row = [-(l - rx), rx, l + rx, rx]
    else:
        k_row = [zero, l - ry, zero, -(l + ry)]
        m_row = [-(l - rx), zero, l + rx, zero]
    rows = [[b, b, b, b], [b * x for x in k_row], [b * x for x in m_row], [-d, d, -d, d]]
    return jnp.stack([jnp.stack(jnp.broadcast_arrays(*r)) for r in rows])


def allocate(kind: str, zc, kc, mc, nc, rx, ry, b, d, l):  # noqa: E741
    """u = B_v(r)^-1 [Z, K, M, N] (eq. 7), closed form. Returns ``(u1, u2, u3, u4)`` (w^2)."""
    _check(kind)
    if kind == "exact":
        # moments about O_b that give (kc, mc) about the CoM: K_O = K + r_y Z, M_O = M - r_x Z
        base = zc / (4 * b)
        dk = (kc + ry * zc) / (2 * b * l)
        dm = (mc - rx * zc) / (2 * b * l)
        dn = nc / (4 * d)
        return (base - dm - dn, base + dk + dn, base + dm - dn, base - dk + dn)
    s24 = 0.5 * (zc / b + nc / d)  # u2 + u4
    s13 = 0.5 * (zc / b - nc / d)  # u1 + u3
    d24 = (kc / b + ry * s24) / l  # u2 - u4
    d31 = (mc / b - rx * s13) / l  # u3 - u1
    return (0.5 * (s13 - d31), 0.5 * (s24 + d24), 0.5 * (s13 + d31), 0.5 * (s24 - d24))


def mixer_inverse(rotor_dir, rotor_spin, b, d, l):  # noqa: E741
    """``B_0^-1`` (4, 4) of four rotors at ``l * rotor_dir`` (body x-y, from O_b) with drag-moment
    signs ``rotor_spin``: ``B_0`` has rows ``Z = b sum u``, ``K = b sum y_i u_i``,
    ``M = -b sum x_i u_i``, ``N = d sum spin_i u_i`` (moments about O_b). Built once per rollout."""
    x, y = rotor_dir[:, 0] * l, rotor_dir[:, 1] * l
    ones = jnp.ones_like(x)
    b0 = jnp.stack([b * ones, b * y, -b * x, d * rotor_spin])
    return jnp.linalg.inv(b0)


def allocate_general(mixer: tuple, zc, kc, mc, nc, rx, ry):
    """u = B(r)^-1 [Z, K, M, N] for the general geometry: moments about a CoM at ``r`` are those
    about O_b less ``r x Z e_z``, so ``B(r) = T(r) B_0`` with ``T(r)^-1 [Z, K, M, N] =
    [Z, K + r_y Z, M - r_x Z, N]`` (the ``exact`` rule of the "+" closed form, for any layout).
    ``mixer``: the 16 entries of :func:`mixer_inverse`, row-major."""
    v = (zc, kc + ry * zc, mc - rx * zc, nc)
    return tuple(sum(mixer[4 * i + j] * v[j] for j in range(4)) for i in range(4))
