"""Closed-loop rollout: reference -> controller -> allocation -> rotor clip -> RK4 plant -> metrics.

One control step is :func:`step`; :func:`rollout` scans it over the horizon for one vehicle
with the metrics reduced in the carry (memory does not grow with the number of steps), and
decimated traces only when ``SimConfig.trace_every > 0``. :func:`rollout_batch` is the
``jit(vmap(rollout))`` entry point for a params pytree with a leading batch axis.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from qjax import allocation, plant, reference
from qjax._pytree import pytree
from qjax.controller import ControllerState, control, initial_state
from qjax.params import Params
from qjax.plant import PlantState
from qjax.rotations import euler_to_quat, matvec, quat_to_euler, quat_to_rot, wrap_angle

# status codes of a rollout (per-rollout data, never an exception inside a batch)
OK, NOT_SETTLED, DIVERGED, NON_FINITE = 0, 1, 2, 3
STATUS_NAMES = ("ok", "not_settled", "diverged", "non_finite")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static settings: changing one recompiles. Everything swept lives in :class:`Params`."""

    dt: float = 1e-3  # s, control period T (zero-order hold)
    n_steps: int = 60_000
    substeps: int = 1  # RK4 steps per control period
    plant: str = "physical"  # "physical" | "paper"
    allocation: str = "exact"  # "exact" | "paper"
    reference: str = "step"  # "step" | "min_jerk"
    trace_every: int = 0  # record a trace sample every k steps; 0: no traces
    settle_tol: float = 0.02  # m, position-error norm tolerance for settling
    diverge_position: float = 100.0  # m, position error that flags divergence
    checkpoint_every: int = 0  # >0: rematerialise the scan in chunks of this many steps (grad)

    @property
    def horizon(self) -> float:
        return self.n_steps * self.dt


@pytree
class Metrics:
    """Running reductions over the horizon (all scalars)."""

    ise_position: jnp.ndarray  # m^2 s, integral of |e_p|^2
    iae_position: jnp.ndarray  # m s
    ise_yaw: jnp.ndarray  # rad^2 s
    effort: jnp.ndarray  # integral of sum(u) dt (rad^2/s)
    max_position_error: jnp.ndarray  # m
    last_outside: jnp.ndarray  # s, last time |e_p| > settle_tol (0 if never)
    peak_tilt: jnp.ndarray  # rad, max angle between z_b and z
    peak_rotor: jnp.ndarray  # rad^2/s^2, max commanded w^2 (before clipping)
    clipped_steps: jnp.ndarray  # number of steps where some w^2 was clipped
    diverged: jnp.ndarray  # bool
    non_finite: jnp.ndarray  # bool


@pytree
class Carry:
    plant: PlantState
    ctrl: ControllerState
    metrics: Metrics
    k: jnp.ndarray  # int32 step index
    position_comp: jnp.ndarray  # (3,) Kahan compensation of the position (see plant.rk4_step)


class Trace(NamedTuple):
    """One decimated sample (a leading time axis is added by the scan)."""

    t: jnp.ndarray
    position: jnp.ndarray  # (3,)
    euler: jnp.ndarray  # (3,)
    euler_d: jnp.ndarray  # (3,)
    wrench: jnp.ndarray  # (4,) commanded Z, K, M, N
    rotor: jnp.ndarray  # (4,) applied w^2
    gamma_z: jnp.ndarray
    gamma_xy: jnp.ndarray  # (2,)
    com: jnp.ndarray  # (2,)
    position_error: jnp.ndarray  # () m
    yaw_error: jnp.ndarray  # () rad


class Result(NamedTuple):
    metrics: Metrics
    plant: PlantState  # final state
    ctrl: ControllerState  # final estimates
    final_position_error: jnp.ndarray  # () m
    final_yaw_error: jnp.ndarray  # () rad, signed
    status: jnp.ndarray  # () int32, see STATUS_NAMES
    trace: Trace | None


def initial_carry(p: Params) -> Carry:
    ini = p.initial
    rot = quat_to_rot(euler_to_quat(ini.euler))
    ps = PlantState(
        position=ini.position,
        quat=euler_to_quat(ini.euler),
        velocity=jnp.sum(rot * ini.velocity[:, None], axis=0),  # R^T v
        omega=ini.omega,
    )
    z = jnp.zeros_like(ini.position[0])
    metrics = Metrics(z, z, z, z, z, z, z, z, z, jnp.array(False), jnp.array(False))
    return Carry(ps, initial_state(p.controller), metrics, jnp.array(0, jnp.int32), jnp.zeros_like(ps.position))


def _errors(cfg: SimConfig, p: Params, ps: PlantState, t):
    ref = reference.evaluate(cfg.reference, p.reference, t)
    e = jnp.sqrt(jnp.sum((ref.position - ps.position) ** 2))
    yaw = wrap_angle(ref.yaw - quat_to_euler(ps.quat)[2])
    return e, yaw


def step(cfg: SimConfig, p: Params, m_inv, carry: Carry):
    """One control period. Returns ``(next carry, trace sample)``."""
    ps, veh = carry.plant, p.vehicle
    t = (carry.k * cfg.dt).astype(veh.mass.dtype)
    ref = reference.evaluate(cfg.reference, p.reference, t)
    rot = quat_to_rot(ps.quat)
    euler = quat_to_euler(ps.quat)
    cmd, ctrl_next = control(
        carry.ctrl, p.controller, ref, ps.position, matvec(rot, ps.velocity), euler, ps.omega, cfg.dt
    )
    u_cmd = allocation.allocate(
        cfg.allocation, cmd.wrench, carry.ctrl.com, veh.thrust_coeff, veh.drag_coeff, veh.arm_length
    )
    u = jnp.clip(u_cmd, 0.0, veh.max_rotor_speed_sq)
    clipped = jnp.any(u != u_cmd)
    ps_next, comp = plant.rk4_step(ps, u, veh, p.wind, m_inv, cfg.plant, cfg.dt, cfg.substeps, carry.position_comp)

    t_next = t + cfg.dt
    e, yaw_err = _errors(cfg, p, ps_next, t_next)
    m = carry.metrics
    finite = jnp.isfinite(e) & jnp.all(jnp.isfinite(ps_next.quat)) & jnp.all(jnp.isfinite(ps_next.omega))
    bad = ~finite | (e > cfg.diverge_position)
    stopped = m.diverged | m.non_finite
    live = ~(stopped | bad)  # freeze everything once a rollout has gone bad
    tilt = jnp.arccos(jnp.clip(quat_to_rot(ps_next.quat)[2, 2], -1.0, 1.0))
    e_s = jnp.where(live, e, 0.0)
    y_s = jnp.where(live, yaw_err, 0.0)
    metrics = Metrics(
        ise_position=m.ise_position + cfg.dt * e_s**2,
        iae_position=m.iae_position + cfg.dt * e_s,
        ise_yaw=m.ise_yaw + cfg.dt * y_s**2,
        effort=m.effort + cfg.dt * jnp.where(live, jnp.sum(u), 0.0),
        max_position_error=jnp.maximum(m.max_position_error, e_s),
        last_outside=jnp.where(live & (e > cfg.settle_tol), t_next, m.last_outside),
        peak_tilt=jnp.maximum(m.peak_tilt, jnp.where(live, tilt, 0.0)),
        peak_rotor=jnp.maximum(m.peak_rotor, jnp.where(live, jnp.max(u_cmd), 0.0)),
        clipped_steps=m.clipped_steps + jnp.where(live & clipped, 1.0, 0.0),
        diverged=m.diverged | (~stopped & finite & (e > cfg.diverge_position)),
        non_finite=m.non_finite | (~stopped & ~finite),
    )
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(live, a, b), new, old)  # noqa: E731
    nxt = Carry(keep(ps_next, ps), keep(ctrl_next, carry.ctrl), metrics, carry.k + 1, keep(comp, carry.position_comp))
    sample = Trace(
        t=t_next,
        position=ps_next.position,
        euler=quat_to_euler(ps_next.quat),
        euler_d=cmd.euler_d,
        wrench=cmd.wrench,
        rotor=u,
        gamma_z=ctrl_next.gamma_z,
        gamma_xy=ctrl_next.gamma_xy,
        com=ctrl_next.com,
        position_error=e,
        yaw_error=yaw_err,
    )
    return nxt, sample


def _scan_steps(body, carry, n: int, chunk: int):
    """``n`` steps of ``body`` (carry -> carry); with ``chunk > 0`` the steps are grouped into
    checkpointed chunks, so reverse-mode memory is O(n / chunk + chunk) instead of O(n)."""
    one = lambda c, _: (body(c), None)  # noqa: E731
    if chunk <= 0 or chunk >= n:
        return jax.lax.scan(one, carry, length=n)[0]
    n_chunks, rem = divmod(n, chunk)

    @jax.checkpoint
    def run_chunk(c, _):
        return jax.lax.scan(one, c, length=chunk)[0], None

    carry = jax.lax.scan(run_chunk, carry, length=n_chunks)[0]
    return jax.lax.scan(one, carry, length=rem)[0] if rem else carry


def rollout(p: Params, cfg: SimConfig) -> Result:
    """Simulate one vehicle over ``cfg.n_steps`` control periods."""
    m_inv = jnp.linalg.inv(plant.mass_matrix(p.vehicle))
    carry0 = initial_carry(p)
    body = lambda c: step(cfg, p, m_inv, c)[0]  # noqa: E731
    trace = None
    if cfg.trace_every > 0:
        n_blocks, rem = divmod(cfg.n_steps, cfg.trace_every)

        def block(c, _):
            c = _scan_steps(body, c, cfg.trace_every - 1, 0)
            return step(cfg, p, m_inv, c)

        carry, trace = jax.lax.scan(block, carry0, length=n_blocks)
        carry = _scan_steps(body, carry, rem, 0)
    else:
        carry = _scan_steps(body, carry0, cfg.n_steps, cfg.checkpoint_every)
    e, yaw = _errors(cfg, p, carry.plant, (carry.k * cfg.dt).astype(p.vehicle.mass.dtype))
    m = carry.metrics
    status = jnp.where(
        m.non_finite,
        NON_FINITE,
        jnp.where(m.diverged, DIVERGED, jnp.where(e > cfg.settle_tol, NOT_SETTLED, OK)),
    ).astype(jnp.int32)
    return Result(m, carry.plant, carry.ctrl, e, yaw, status, trace)


@functools.partial(jax.jit, static_argnames="cfg")
def rollout_batch(params: Params, cfg: SimConfig) -> Result:
    """``jit(vmap(rollout))``: every leaf of ``params`` has a leading batch axis."""
    return jax.vmap(rollout, in_axes=(0, None))(params, cfg)


rollout_jit = jax.jit(rollout, static_argnames="cfg")


def summarize(res: Result, cfg: SimConfig) -> dict:
    """Per-rollout scalar summary (arrays; batched results give arrays with a leading axis).

    ``settling_time_s`` is the last time the position-error norm exceeded ``settle_tol``
    (0 if it never did); it is NaN when the final error is still outside the tolerance.
    """
    m = res.metrics
    settled = res.status == OK
    horizon = cfg.horizon
    return {
        "status": res.status,
        "final_position_error_m": res.final_position_error,
        "final_yaw_error_deg": jnp.degrees(jnp.abs(res.final_yaw_error)),
        "settling_time_s": jnp.where(settled, m.last_outside, jnp.nan),
        "gamma_z_hat": res.ctrl.gamma_z,
        "gamma_xy_hat": res.ctrl.gamma_xy,
        "com_hat_m": res.ctrl.com,
        "peak_tilt_deg": jnp.degrees(m.peak_tilt),
        "max_rotor_speed_sq": m.peak_rotor,
        "clipped_fraction": m.clipped_steps / cfg.n_steps,
        "ise_position": m.ise_position,
        "iae_position": m.iae_position,
        "rms_position_error_m": jnp.sqrt(m.ise_position / horizon),
        "ise_yaw": m.ise_yaw,
        "max_position_error_m": m.max_position_error,
        "effort": m.effort,
    }


def n_steps_for(horizon: float, dt: float) -> int:
    """Number of control periods in ``horizon`` (must be a whole multiple of ``dt``)."""
    n = horizon / dt
    if not math.isclose(n, round(n), rel_tol=0, abs_tol=1e-6) or round(n) < 1:
        raise ValueError(f"sim.horizon: must be a positive multiple of sim.dt={dt}, got {horizon}")
    return int(round(n))
