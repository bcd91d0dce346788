"""The geometric SE(3) tracking controller of Lee, Leok & McClamroch (2010), in qjax's z-up
frame, with feedforward; ``geometric_integral`` adds an integral of the position error.

With ``e_x = p - p_d``, ``e_v = v - v_d`` (inertial):

* ``F = -k_x e_x - k_v e_v - I + m_hat (p''_d + g e_z)``, thrust ``f = F . R e_z``;
* ``R_d = [b1, b3 x b1, b3]`` with ``b3 = F / |F|`` and ``b1`` in the vertical plane of the
  heading psi_d (:func:`qjax.controllers.common.yaw_frame`, the default), or Lee's frame, the
  heading projected onto the plane normal to b3 (``geometric.desired_frame = "lee"``,
  :func:`qjax.controllers.common.lee_frame`);
* ``e_R = vee(R_d^T R - R^T R_d) / 2``, ``e_W = W - R^T R_d W_d``;
* ``M = -k_R e_R - k_W e_W + W x J W - J (hat(W) R^T R_d W_d - R^T R_d W_d')``.

The feedforward ``W_d, W_d'`` is taken along the reference at zero error: the frame of
``m_hat (p''_d(t) + g e_z) - I`` and ``psi_d(t)``, differentiated twice in time by
:func:`qjax.controllers.common.time_derivatives` (so it needs no snap formula). At zero error
``R_d`` is that frame and the law commands exactly the flat wrench ``f = m_hat |p''_d + g e_z|``,
``M = J W_d' + W_d x J W_d`` (tested). ``m_hat = gamma_z0 / g``; ``J`` is ``controller.inertia``.
The integral ``I = int k_i e_x dt`` (N) is clamped per axis to ``i_max`` and is on only where
``adapt_z``/``adapt_xy`` are (``geometric_integral``). No CoM estimate.

Gains are in force and moment units (N/m, N s/m, N m/rad, N m s/rad), as in Table II, rather
than Lee's per-unit-mass/inertia form.
"""

from __future__ import annotations

from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp

from qjax.controllers.common import (
    Command,
    Estimates,
    Measured,
    flat_rates,
    lee_frame,
    mat_tmul,
    reference_force,
    time_derivatives,  # fmt: skip
    vee_skew,
    yaw_frame,
)
from qjax.controllers.interface import LawSpec, Variant
from qjax.controllers.pid import clamped_integrate
from qjax.schema import GainTable, NonNegative, NonNegVec3, Positive, PosVec3, gain
from qjax.sim.params import GRAVITY, Controller, GeometricGains
from qjax.sim.reference import RefPoint
from qjax.sim.rotations import M3, V3, attitude


class Law(NamedTuple):
    k_x: V3
    k_v: V3
    k_i: V3
    i_max: V3
    k_r: V3
    k_w: V3
    inertia: V3
    mass: Any
    adapt_z: Any
    adapt_xy: Any
    b: Any
    d: Any
    l: Any  # noqa: E741
    lee: Any  # 1: Lee's desired frame, 0: the heading-plane frame


class State(NamedTuple):
    i_x: Any  # N, integral terms (of e_x = p - p_d)
    i_y: Any
    i_z: Any
    comp: tuple


def law(c: Controller) -> Law:
    g = c.geometric
    return Law(V3.of(g.k_x), V3.of(g.k_v), V3.of(g.k_i), V3.of(g.i_max), V3.of(g.k_r), V3.of(g.k_w), V3.of(c.inertia),
               c.gamma_z0 / GRAVITY, c.adapt_z, c.adapt_xy, c.thrust_coeff, c.drag_coeff, c.arm_length, g.lee_frame)  # fmt: skip


def initial_state(c: Controller) -> State:
    z = jnp.zeros_like(c.gamma_z0)
    return State(-c.gamma_xy0[0], -c.gamma_xy0[1], z, (z, z, z))


def estimates(st: State, lw: Law) -> Estimates:
    z = jnp.zeros_like(st.i_x)
    return Estimates(lw.mass * GRAVITY - st.i_z, -st.i_x, -st.i_y, z, z, lw.mass)


def desired_frame(f: V3, psi, lee) -> M3:
    """The heading-plane frame, or Lee's where ``lee`` is 1 (a data switch: one compile)."""
    return jax.tree.map(lambda a, b: jnp.where(lee > 0.5, a, b), lee_frame(f, psi), yaw_frame(f, psi))


def _mul(a: V3, b: V3) -> V3:
    return V3(a.x * b.x, a.y * b.y, a.z * b.z)


def control(st: State, lw: Law, ref: RefPoint, meas: Measured, dt, ref_at, t):
    e_x = meas.position - ref.position
    e_v = meas.velocity - ref.velocity
    integral = V3(st.i_x, st.i_y, st.i_z)
    ff = reference_force(ref, lw.mass, lw.mass, -integral)
    f = ff - _mul(lw.k_x, e_x) - _mul(lw.k_v, e_v)
    rot = meas.rot
    thrust = f.dot(V3(rot.r0.z, rot.r1.z, rot.r2.z))
    r_d = desired_frame(f, ref.yaw, lw.lee)

    def frame_at(s):
        r = ref_at(s)
        return desired_frame(reference_force(r, lw.mass, lw.mass, -integral), r.yaw, lw.lee)

    rf, drf, ddrf = time_derivatives(frame_at, t)
    w_d, dw_d = flat_rates(rf, drf, ddrf)
    rtrd = mat_tmul(rot, r_d)
    e_r = vee_skew(rtrd) * -1.0  # vee(R_d^T R - R^T R_d) / 2 = -vee(skew(R^T R_d))
    w_ref = rtrd @ w_d
    w = meas.omega
    e_w = w - w_ref
    jw = _mul(lw.inertia, w)
    # -J (hat(W) R^T R_d W_d - R^T R_d W_d') = -J (W x w_ref - R^T R_d W_d')
    ffm = w.cross(jw) - _mul(lw.inertia, w.cross(w_ref) - rtrd @ dw_d)
    m = ffm - _mul(lw.k_r, e_r) - _mul(lw.k_w, e_w)
    inc = (dt * lw.adapt_xy * lw.k_i.x * e_x.x, dt * lw.adapt_xy * lw.k_i.y * e_x.y, dt * lw.adapt_z * lw.k_i.z * e_x.z)
    values, comps = clamped_integrate((st.i_x, st.i_y, st.i_z), st.comp, inc, (lw.i_max.x, lw.i_max.y, lw.i_max.z))
    att_d = attitude(r_d)
    return Command(thrust, m.x, m.y, m.z, att_d.phi, att_d.theta, att_d.psi), State(*values, comps)


FRAMES = ("heading_plane", "lee")  # desired_frame, in the order of the params leaf lee_frame (0, 1)


class GeometricTable(GainTable):
    """Defaults: the PID's position gains and Table II's attitude gains (in moment units)."""

    k_x: Positive | PosVec3 = gain((4.0, 4.0, 3.3 + 1 / 0.3), "N/m")
    k_v: Positive | PosVec3 = gain((2.0, 2.0, 3.0), "N s/m")
    k_i: NonNegative | NonNegVec3 = gain((2.0, 2.0, 1.1 / 0.3), "N/(m s)", doc="geometric_integral only")
    i_max: Positive | PosVec3 = gain(5.0, "N", tunable=False, doc="clamp of the integral term")
    k_r: Positive | PosVec3 = gain(40.0, "N m/rad")
    k_w: Positive | PosVec3 = gain(10.0, "N m s/rad")
    # b1 of the desired frame: "heading_plane" keeps it in the vertical plane of the heading, so
    # the ZYX yaw is exactly psi_d as for every other law (the default: yaw references compare);
    # "lee" projects the heading onto the plane normal to b3, as Lee et al. (2010) and RotorPy
    desired_frame: Literal[FRAMES] = gain("heading_plane", "", tunable=False)

    def leaves(self) -> dict:
        out = {k: v for k, v in super().leaves().items() if k != "desired_frame"}
        return {**out, "lee_frame": float(FRAMES.index(self.desired_frame))}


_POSE = ("k_x", "k_v", "k_r", "k_w")
LAW = LawSpec(
    "geometric", law, initial_state, control, estimates, tables={"geometric": GeometricTable}, params_classes={"geometric": GeometricGains},
    variants={"geometric": Variant((0.0, 0.0, 0.0), _POSE, idle=("k_i", "i_max")), "geometric_integral": Variant((1.0, 1.0, 0.0), ("k_x", "k_v", "k_i", "k_r", "k_w"))},
    needs=("mass", "force", "inertia"), doc="Lee et al. (2010) SE(3) tracking; geometric_integral: with an integral of the position error",
)  # fmt: skip
