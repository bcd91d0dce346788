"""A NumPy twin of the closed loop: the baseline that ``qjax bench`` measures JAX against.

Written the way a careful NumPy user would: arrays of shape ``(N, 3)``, ``np.cross`` and
``einsum``, vectorised over the N vehicles with a Python loop over time. It implements the
same equations as the JAX code (plant about O_b with CoM offset, eq. (11)-(15) controller,
closed-form allocation, RK4) independently, so the tests also use it as a cross-check.
Step references only; ``trace_every`` is ignored.
"""

from __future__ import annotations

import numpy as np

from qjax.rollout import SimConfig
from qjax.sim.params import GRAVITY, Params


def _quat_to_rot(q):
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        1,
    )


def _euler_to_quat(e):
    c, s = np.cos(e / 2), np.sin(e / 2)
    return np.stack(
        [
            c[:, 0] * c[:, 1] * c[:, 2] + s[:, 0] * s[:, 1] * s[:, 2],
            s[:, 0] * c[:, 1] * c[:, 2] - c[:, 0] * s[:, 1] * s[:, 2],
            c[:, 0] * s[:, 1] * c[:, 2] + s[:, 0] * c[:, 1] * s[:, 2],
            c[:, 0] * c[:, 1] * s[:, 2] - s[:, 0] * s[:, 1] * c[:, 2],
        ],
        -1,
    )


class Twin:
    """Closed loop for a batch of params (every leaf with a leading axis N), as NumPy arrays."""

    def __init__(self, p: Params, cfg: SimConfig):
        if cfg.reference != "step":
            raise ValueError("numpy twin: only the step reference")
        a = lambda x: np.asarray(x, np.float64)  # noqa: E731
        v, g, c = p.vehicle, p.controller.gains, p.controller
        self.cfg = cfg
        self.m, self.b, self.d, self.l = a(v.mass), a(v.thrust_coeff), a(v.drag_coeff), a(v.arm_length)
        self.r, self.i_o, self.u_max = a(v.com), a(v.inertia), a(v.max_rotor_speed_sq)
        rr = np.einsum("ni,ni->n", self.r, self.r)
        i_c = self.i_o - self.m[:, None, None] * (rr[:, None, None] * np.eye(3) - np.einsum("ni,nj->nij", self.r, self.r))
        self.i_c_inv = np.linalg.inv(i_c)
        self.wf, self.wm = a(p.wind.force), a(p.wind.moment)
        self.gains = {k: a(getattr(g, k)) for k in ("lambda_z", "k_pz", "k_gamma_z", "lambda_xy", "k_pxy", "k_gamma_xy", "k_p_att", "k_v_att", "k_rc")}
        self.flags = a(c.adapt_z), a(c.adapt_xy), a(c.adapt_com)
        self.max_tilt = a(c.max_tilt)
        self.target, self.yaw_d = a(p.reference.position), a(p.reference.yaw)
        self.pos = a(p.initial.position).copy()
        self.q = _euler_to_quat(a(p.initial.euler))
        self.vel = np.einsum("nji,nj->ni", _quat_to_rot(self.q), a(p.initial.velocity))
        self.omega = a(p.initial.omega).copy()
        self.gz, self.gxy, self.com_hat = a(c.gamma_z0).copy(), a(c.gamma_xy0).copy(), a(c.com0).copy()

    # --- plant
    def _derivative(self, pos, q, vel, omega, u):
        rot = _quat_to_rot(q)
        m, r = self.m[:, None], self.r
        zero = np.zeros_like(self.m)
        gravity = -self.m[:, None] * GRAVITY * rot[:, 2, :]
        thrust = np.stack([zero, zero, self.b * u.sum(1)], -1)
        force = thrust + gravity - np.einsum("nji,nj->ni", rot, self.wf)
        yaw = self.d * (u[:, 1] + u[:, 3] - u[:, 0] - u[:, 2])
        if self.cfg.plant == "physical":
            bl = self.b * self.l
            moment = np.stack([bl * (u[:, 1] - u[:, 3]), bl * (u[:, 2] - u[:, 0]), yaw], -1) + np.cross(r, gravity)
        else:
            rx, ry, l = r[:, 0], r[:, 1], self.l
            moment = np.stack([self.b * ((l - ry) * u[:, 1] - (l + ry) * u[:, 3]), self.b * ((l + rx) * u[:, 2] - (l - rx) * u[:, 0]), yaw], -1)
        moment = moment - np.einsum("nji,nj->ni", rot, self.wm)
        f = force - m * (np.cross(omega, vel) + np.cross(omega, np.cross(omega, r)))
        mo = moment - np.cross(omega, np.einsum("nij,nj->ni", self.i_o, omega)) - m * np.cross(r, np.cross(omega, vel))
        dw = np.einsum("nij,nj->ni", self.i_c_inv, mo - np.cross(r, f))
        dv = f / m + np.cross(r, dw)
        w = omega
        dq = 0.5 * np.stack(
            [
                -(q[:, 1] * w[:, 0] + q[:, 2] * w[:, 1] + q[:, 3] * w[:, 2]),
                q[:, 0] * w[:, 0] + q[:, 2] * w[:, 2] - q[:, 3] * w[:, 1],
                q[:, 0] * w[:, 1] - q[:, 1] * w[:, 2] + q[:, 3] * w[:, 0],
                q[:, 0] * w[:, 2] + q[:, 1] * w[:, 1] - q[:, 2] * w[:, 0],
            ],
            -1,
        )
        return np.einsum("nij,nj->ni", rot, vel), dq, dv, dw

    def _rk4(self, u, h):
        y0 = (self.pos, self.q, self.vel, self.omega)
        k1 = self._derivative(*y0, u)
        k2 = self._derivative(*(y + 0.5 * h * k for y, k in zip(y0, k1)), u)
        k3 = self._derivative(*(y + 0.5 * h * k for y, k in zip(y0, k2)), u)
        k4 = self._derivative(*(y + h * k for y, k in zip(y0, k3)), u)
        new = [y + h / 6 * (a + 2 * b + 2 * c + d) for y, a, b, c, d in zip(y0, k1, k2, k3, k4)]
        new[1] /= np.linalg.norm(new[1], axis=1, keepdims=True)
        self.pos, self.q, self.vel, self.omega = new

    # --- controller and allocation
    def _control(self):
        g, dt = self.gains, self.cfg.dt
        rot = _quat_to_rot(self.q)
        phi = np.arctan2(rot[:, 2, 1], rot[:, 2, 2])
        theta = -np.arcsin(np.clip(rot[:, 2, 0], -1, 1))
        psi = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
        e = self.target - self.pos
        de = -np.einsum("nij,nj->ni", rot, self.vel)
        s_z = de[:, 2] + g["lambda_z"] * e[:, 2]
        z_c = (self.gz + g["k_pz"] * s_z) / np.maximum(np.cos(phi) * np.cos(theta), np.cos(self.max_tilt))
        s_xy = de[:, :2] + g["lambda_xy"][:, None] * e[:, :2]
        a = self.gxy + g["k_pxy"][:, None] * s_xy
        c, s = np.cos(psi), np.sin(psi)
        smax = np.sin(self.max_tilt)
        v1 = (c * a[:, 0] + s * a[:, 1]) / z_c
        v2 = np.clip((-s * a[:, 0] + c * a[:, 1]) / z_c, -smax, smax)
        phi_d = -np.arcsin(v2)
        theta_d = np.arcsin(np.clip(v1 / np.cos(phi_d), -smax, smax))
        yaw_err = (self.yaw_d - psi + np.pi) % (2 * np.pi) - np.pi
        err = np.stack([phi_d - phi, theta_d - theta, yaw_err], -1)
        sp, cp, tt, ct = np.sin(phi), np.cos(phi), np.tan(theta), np.cos(theta)
        w = self.omega
        rates = np.stack([w[:, 0] + sp * tt * w[:, 1] + cp * tt * w[:, 2], cp * w[:, 1] - sp * w[:, 2], (sp * w[:, 1] + cp * w[:, 2]) / ct], -1)
        moments = g["k_p_att"] * err - g["k_v_att"] * rates
        u = self._allocate(z_c, moments)
        fz, fxy, fcom = self.flags
        self.gz = self.gz + dt * fz * s_z / g["k_gamma_z"]
        self.gxy = self.gxy + dt * fxy[:, None] * s_xy / g["k_gamma_xy"][:, None]
        self.com_hat = self.com_hat + dt * fcom[:, None] * g["k_rc"][:, None] * np.stack([-err[:, 1], err[:, 0]], -1)
        return u, np.linalg.norm(e, axis=1), yaw_err, rot[:, 2, 2]

    def _allocate(self, z, mom):
        kc, mc, nc = mom[:, 0], mom[:, 1], mom[:, 2]
        rx, ry, b, d, l = self.com_hat[:, 0], self.com_hat[:, 1], self.b, self.d, self.l
        if self.cfg.allocation == "exact":
            base, dn = z / (4 * b), nc / (4 * d)
            dk, dm = (kc + ry * z) / (2 * b * l), (mc - rx * z) / (2 * b * l)
            return np.stack([base - dm - dn, base + dk + dn, base + dm - dn, base - dk + dn], -1)
        s24, s13 = 0.5 * (z / b + nc / d), 0.5 * (z / b - nc / d)
        d24, d31 = (kc / b + ry * s24) / l, (mc / b - rx * s13) / l
        return 0.5 * np.stack([s13 - d31, s24 + d24, s13 + d31, s24 - d24], -1)

    def run(self) -> dict:
        """Roll out ``cfg.n_steps`` control periods; the same metrics as the JAX rollout."""
        cfg = self.cfg
        n = self.m.shape[0]
        ise = np.zeros(n)
        last_outside = np.zeros(n)
        min_cos = np.ones(n)
        clipped = np.zeros(n)
        for k in range(cfg.n_steps):
            u_cmd, e, yaw_err, cos_tilt = self._control()
            ise += cfg.dt * e * e
            last_outside = np.where(e > cfg.settle_tol, k * cfg.dt, last_outside)
            min_cos = np.minimum(min_cos, cos_tilt)
            u = np.clip(u_cmd, 0.0, self.u_max[:, None])
            clipped += np.any(u != u_cmd, axis=1)
            for _ in range(cfg.substeps):
                self._rk4(u, cfg.dt / cfg.substeps)
        final = np.linalg.norm(self.target - self.pos, axis=1)
        return {
            "final_position_error_m": final,
            "ise_position": ise,
            "last_outside": last_outside,
            "peak_tilt_deg": np.degrees(np.arccos(np.clip(min_cos, -1, 1))),
            "clipped_fraction": clipped / cfg.n_steps,
            "gamma_z_hat": self.gz,
            "gamma_xy_hat": self.gxy,
            "com_hat_m": self.com_hat,
        }
