"""Differentiable gain tuning: ``jax.value_and_grad`` through whole closed-loop rollouts.

The loss of one rollout is a weighted sum of metrics reduced inside the scan:

    L = w_position * P + w_yaw * ISE_yaw + w_effort * mean(sum u) + w_tilt * TiltExcess

with ``P`` the time-integrated position error (squared or absolute, optionally time-weighted:
ISE, IAE, ITSE, ITAE) and ``TiltExcess = int max(0, cos(bound) - cos(tilt))^2 dt``. Over a batch
of perturbations drawn with the sweep sampler it is aggregated as the mean or as CVaR_alpha
(the mean of the worst ``1 - alpha`` fraction: tail risk). Gains are optimised in log space
(they stay positive) with optax (Adam, global-norm clipping); training stops early when the
loss on a validation batch drawn with another seed has not improved for ``patience``
evaluations, and the best validation gains are kept. Rotor and tilt clips are straight-through
(:func:`qjax.rotations.clip_st`) by default, so a saturated step does not silently zero the
gradient; ``[grad] clip = "exact"`` gives the rotor clip its true derivative instead (tune.json
says which was used). A rollout that diverges or goes non-finite scores ``loss.diverged_penalty``
and adds nothing to the gradient (:func:`qjax.rollout.no_derivative_once_stopped`). A step
with a non-finite loss or gradient (counted as skipped), or an
evaluation whose validation batch has a bad rollout or a loss 1.5x the best, sends the
optimiser back to the best validated gains with a fresh state and half the learning rate
(``restarts``, marked on the loss curve): a descent that walks into the region where rollouts
diverge or cross the tilt bound, whose penalty then dominates, would otherwise stay there.
Gains whose validation batch has any diverged, non-finite or over-tilted rollout are never
kept. Long horizons are checkpointed
(``jax.checkpoint`` over chunks of ``checkpoint_every`` steps): reverse-mode memory grows as
``n / chunk + chunk`` steps instead of ``n``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Annotated, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from pydantic import Field, ValidationError, model_validator

from qjax import config, controllers, xla
from qjax import rollout as rolling
from qjax.config import NonNegative, Positive, Word32, format_validation_error
from qjax.controllers import family_of
from qjax.errors import ConfigError, HorizonTooShort
from qjax.rollout import SimConfig, rollout
from qjax.schema import Section, refuse_unused
from qjax.sim.params import Params
from qjax.study import batch as batching
from qjax.study import constraints, sampling, storage, sweep


def tunable(controller: str) -> tuple[str, ...]:
    """The gains ``qjax tune`` changes by default for a controller (declared by its law)."""
    law, variant = controllers.registry().lookup(controller)
    return law.tunable(variant)


GAINS = tunable("adaptive")  # the Table II gains
Count = Annotated[int, Field(strict=True, gt=0)]
Rows = Annotated[int, Field(strict=True, gt=0, le=65536)]  # a batch run (and differentiated) at once: its size bounds the memory


class LossSpec(Section):
    position: NonNegative = 1.0
    yaw: NonNegative = 0.1
    effort: NonNegative = 0.0
    tilt: NonNegative = 10000.0
    error: Literal["squared", "absolute"] = "squared"
    time_weighted: bool = False
    aggregate: Literal["mean", "cvar"] = "mean"
    alpha: Annotated[float, Field(strict=True, gt=0, lt=1)] = 0.9
    diverged_penalty: Positive = 1e6  # loss of a rollout that diverged or went non-finite
    # a [[requirement]] of the sweep: requirement_weight * max(0, requirement_margin - its smooth robustness) per rollout
    requirement: str | None = None
    requirement_margin: Annotated[float, Field(strict=True, allow_inf_nan=False)] = 0.0
    requirement_weight: NonNegative = 1.0

    @model_validator(mode="after")
    def _partners(self):  # a setting its partner leaves without effect (accepted, it would not be what was tuned)
        refuse_unused(self, {"alpha": (self.aggregate == "mean", 'aggregate is "mean": set aggregate = "cvar"'),
                             "requirement_margin": (self.requirement is None, "no requirement is named: set loss.requirement"),
                             "requirement_weight": (self.requirement is None, "no requirement is named: set loss.requirement")})  # fmt: skip
        return self


RESTART_RISE = 1.5  # a validation loss this many times the best sends the optimiser back to the best gains


class GradSpec(Section):
    # the rotor clip's derivative: "straight_through" (identity: a saturated step still passes a
    # gradient, the descent direction of an unclipped law) or "exact" (the true derivative of the
    # simulated loss, 0 while a rotor is clipped); the controller's tilt clips stay straight-through
    clip: Literal["straight_through", "exact"] = "straight_through"


class TuneSpec(Section):
    sweep: str = "../sweeps/wind_com.toml"  # perturbations (base config and axes), relative to this file
    controller: config.ControllerName = "adaptive"
    gains: Annotated[tuple[str, ...], Field(min_length=1)] | None = None  # default: the controller's tunable gains (tunable())
    horizon: Positive = 10.0  # s, training horizon
    n_train: Rows = 64
    n_val: Rows = 128
    seed_train: Word32 = 100
    seed_val: Word32 = 200
    steps: Count = 60
    learning_rate: Positive = 0.05
    clip_norm: Positive = 1.0
    eval_every: Count = 5
    patience: Count = 4
    checkpoint_every: Annotated[int, Field(strict=True, ge=0)] = 25
    tilt_bound_deg: Annotated[float, Field(strict=True, gt=0, lt=90)] = 30.0
    # gains whose validation rollouts tilt past tilt_bound_deg - tilt_margin_deg are not kept; a held-out peak tilt closer
    # to the bound than the margin is warned in the summary and tune.json
    tilt_margin_deg: Annotated[float, Field(strict=True, ge=0, lt=90)] = 5.0
    grad: GradSpec = GradSpec()
    loss: LossSpec = LossSpec()
    holdout_n: Annotated[int, Field(strict=True, ge=0)] = 512  # before/after comparison draws
    holdout_seed: Word32 = 300
    holdout_horizon: Positive | None = None  # s, default: the sweep's

    @model_validator(mode="after")
    def _pairs(self):
        if self.tilt_margin_deg >= self.tilt_bound_deg:  # every validation rollout was "within the margin": no gains were ever kept
            raise ValueError(f"tilt_margin_deg: must be below tilt_bound_deg ({self.tilt_bound_deg:g}), got {self.tilt_margin_deg:g}")
        if self.eval_every > self.steps:  # no validation ran, so no step's gains could be kept
            raise ValueError(f"eval_every: must be at most steps ({self.steps}), got {self.eval_every}")
        refuse_unused(self, dict.fromkeys(("holdout_seed", "holdout_horizon"), (self.holdout_n == 0, "holdout_n is 0 (no held-out comparison): set holdout_n")))
        seeds = {"seed_train": self.seed_train, "seed_val": self.seed_val} | ({"holdout_seed": self.holdout_seed} if self.holdout_n else {})
        for i, (key, seed) in enumerate(seeds.items()):  # a seed draws the same perturbations: the batches would repeat each other
            if (first := next((k for k in list(seeds)[:i] if seeds[k] == seed), None)) is not None:
                raise ValueError(f"{key}: must differ from {first} ({seed}): the same seed draws the same perturbations, so that batch "
                                 "would repeat the other's first draws")
        return self


# ----------------------------------------------------------------------------- the loss


def sample_loss(metrics, loss: LossSpec, horizon: float, robustness=None):
    """Per-rollout loss from the scan's metrics (works on batched metrics too), plus the hinge
    on ``robustness`` (the smooth robustness of ``loss.requirement``) below its margin. A rollout
    that diverged or went non-finite scores ``loss.diverged_penalty``: its frozen partial metrics
    would otherwise make blowing up look cheap."""
    if loss.error == "squared":
        pos = metrics.itse_position if loss.time_weighted else metrics.ise_position
    else:
        pos = metrics.itae_position if loss.time_weighted else metrics.iae_position
    value = loss.position * pos + loss.yaw * metrics.ise_yaw + loss.effort * metrics.effort / horizon + loss.tilt * metrics.tilt_excess
    if robustness is not None:
        value = value + loss.requirement_weight * jnp.maximum(loss.requirement_margin - robustness, 0.0)
    bad = metrics.diverged | metrics.non_finite | ~jnp.isfinite(value)
    return jnp.where(bad, jnp.asarray(loss.diverged_penalty, value.dtype), value)


def aggregate(per_sample, loss: LossSpec):
    if loss.aggregate == "mean":
        return jnp.mean(per_sample)
    k = max(1, math.ceil((1 - loss.alpha) * per_sample.shape[0]))
    return jnp.mean(jnp.sort(per_sample)[-k:])  # CVaR_alpha: mean of the worst k


def section_of(name: str, family: str = "adaptive") -> str:
    """The gains table that holds gain ``name`` for a law family (``gains``, ``pid``, a plug-in's)."""
    return controllers.family(family).gain_sections()[name]


def _typed(section: str) -> bool:
    """Is a gains table a typed field of ``Controller`` (a built-in table) or under ``plugins``?"""
    owner = controllers.registry().tables()[section][0]
    return section in owner.params_classes


def _table(c, section: str):
    return getattr(c, section) if _typed(section) else c.plugins[section]


def with_gains(batch: Params, theta: dict, family: str = "adaptive") -> Params:
    """Replace the tuned gains of a batch by ``exp(theta)`` (broadcast over the batch)."""
    c = batch.controller
    n = c.gamma_z0.shape[0]
    sections: dict = {}
    for k, v in theta.items():
        sec = section_of(k, family)
        old = getattr(_table(c, sec), k)
        sections.setdefault(sec, {})[k] = jnp.broadcast_to(jnp.exp(v), (n,) + jnp.shape(v)).astype(old.dtype)
    typed = {sec: dataclasses.replace(getattr(c, sec), **vals) for sec, vals in sections.items() if _typed(sec)}
    plugins = {sec: c.plugins[sec].replace(**vals) for sec, vals in sections.items() if sec not in typed}
    return dataclasses.replace(batch, controller=dataclasses.replace(c, **typed, plugins=c.plugins.replace(**plugins)))


def batch_loss(theta: dict, batch: Params, cfg: SimConfig, loss: LossSpec):
    return aggregate(sample_losses(theta, batch, cfg, loss), loss)


def sample_losses(theta: dict, batch: Params, cfg: SimConfig, loss: LossSpec):
    """The loss of each rollout of ``batch`` under the gains ``theta``."""
    res = jax.vmap(rollout, in_axes=(0, None))(with_gains(batch, theta, cfg.controller), cfg)
    return sample_loss(res.metrics, loss, cfg.horizon, smooth_robustness(res, cfg, loss))


def grad_blocks(n: int, loss: LossSpec) -> tuple[int, int] | None:
    """``(devices, rows per block)`` where the training gradient runs in blocks, else None.

    Under XLA's multi-output fusion (``qjax.xla``, opt in) the mean loss's gradient runs each
    device's rows in blocks that fit its L2 cache (``batching.rows_per_device``), each block's
    value_and_grad whole (forward, checkpointed recompute and transpose while its rows are in the
    cache), the blocks' sums then added. N = 4096 over 10 s on 2 cores
    (``examples/gradient_layouts.py --devices [--fusion]``; the performance page): 1.07x faster
    than one batch with the fusion (1.24x while qjax still passed the region analysis, see
    ``qjax.xla``), 0.95x without it, so XLA's default keeps one batch. CVaR
    sorts the whole batch, so it keeps one batch, as does a batch that the devices and blocks do
    not divide."""
    n_dev, per = len(jax.devices()), batching.rows_per_device()
    if loss.aggregate != "mean" or per is None or n % n_dev or n // n_dev <= per or (n // n_dev) % per or not xla.multi_output_fusion():
        return None
    return n_dev, per


def blocked_value_and_grad(theta: dict, batch: Params, cfg: SimConfig, loss: LossSpec, layout: tuple[int, int]):
    """:func:`batch_loss` and its gradient in the blocks of ``layout`` (:func:`grad_blocks`):
    the batch split over the devices (``shard_map``), each device's rows mapped over in blocks."""
    from jax.sharding import PartitionSpec

    n_dev, per = layout
    n = jax.tree.leaves(batch)[0].shape[0]
    one = jax.value_and_grad(lambda th, rows: jnp.sum(sample_losses(th, rows, cfg, loss)))

    def local(th, rows):
        split = jax.tree.map(lambda a: a.reshape((a.shape[0] // per, per) + a.shape[1:]), rows)
        vals, grads = jax.lax.map(lambda r: one(th, r), split)
        total = lambda x: jax.lax.psum(jnp.sum(x, 0), "batch") / n  # noqa: E731  (the mean: a sum over rows)
        return total(vals), jax.tree.map(total, grads)

    mesh = batching.sharding(n_dev).mesh
    spec = (PartitionSpec(), PartitionSpec("batch"))
    return jax.shard_map(local, mesh=mesh, in_specs=spec, out_specs=(PartitionSpec(), PartitionSpec()), check_vma=False)(theta, batch)


def train_value_and_grad(n: int, loss: LossSpec):
    """The jitted ``(theta, batch, cfg, loss) -> (loss, gradient)`` that tune trains with: in
    blocks where :func:`grad_blocks` says so, else ``jax.value_and_grad`` of :func:`batch_loss`."""
    layout = grad_blocks(n, loss)
    if layout is None:
        return xla.jit(jax.value_and_grad(batch_loss), static_argnums=(2, 3))
    return xla.jit(lambda th, b, cfg, ls: blocked_value_and_grad(th, b, cfg, ls, layout), static_argnums=(2, 3))


def smooth_robustness(res, cfg: SimConfig, loss: LossSpec):
    """The smooth robustness of ``loss.requirement`` per rollout (None without one)."""
    if loss.requirement is None:
        return None
    names = [name for name, _, _ in cfg.requirements]
    return res.requirements[names.index(loss.requirement)][1]


def initial_theta(p: Params, names=GAINS, family: str = "adaptive") -> dict:
    """Log-gains of a (single, unbatched) params pytree."""
    return {k: jnp.log(getattr(_table(p.controller, section_of(k, family)), k)) for k in names}


# ----------------------------------------------------------------------------- setup


@dataclasses.dataclass
class Problem:
    spec: TuneSpec
    sweep: sampling.Sweep
    cfg: SimConfig
    train: Params
    val: Params
    theta0: dict


def _draw_batch(sw: sampling.Sweep, n: int, seed: int) -> Params:
    """A batch drawn with the sweep sampler; sharded over the devices when they divide it (the
    loss's batch mean then becomes one all-reduce), else on one device."""
    s = sampling.Sweep(sw.spec.model_copy(update={"n": n, "seed": seed}), sw.run, sw.source, sw.text)
    idx = np.arange(s.n_samples)
    values, _ = sampling.draw(s, idx)
    host = batching.params_for(s, values, idx, rejected=constraints.invalid(s, values, idx.size)[0])
    n_dev = len(jax.devices())
    if n_dev > 1 and n % n_dev == 0:
        return jax.device_put(host, batching.sharding(n_dev))
    return jax.tree.map(jnp.asarray, host)


def load(path: str | Path) -> TuneSpec:
    path = Path(path)
    raw = config.read_toml(path)
    try:
        spec = TuneSpec.model_validate(raw)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, str(path))) from None
    sweep_path = sampling.resolve(spec.sweep, path)  # relative to the tune file, never the cwd
    allowed = tunable(spec.controller)
    gains = spec.gains if spec.gains is not None else allowed
    if len(set(gains)) != len(gains):
        raise ConfigError(f"{path}: gains: a gain is listed twice")
    for g in gains:
        if g not in allowed:
            raise ConfigError(f"{path}: gains: {g!r} is not a tunable gain of {spec.controller}; allowed: {', '.join(allowed)}")
    return spec.model_copy(update={"sweep": str(sweep_path), "gains": gains})


def sweep_at(spec: TuneSpec, horizon: float, key: str, source: str | None = None) -> sampling.Sweep:
    """The tune file's sweep for its controller over ``horizon`` (without traces: tune records
    none). With ``source``, a horizon the sweep's control period refuses names the tune file's
    ``key`` (it named the sweep and its base config), and so does one too short for what the
    sweep sets."""
    over = {"controllers": [spec.controller], "keep_traces": 0}
    if source is not None:
        try:
            config.steps_of(horizon, sampling.load(spec.sweep, over).run.sim.dt, key)
        except ValueError as e:
            raise ConfigError(f"{source}: {e}") from None
    try:
        return sampling.load(spec.sweep, {**over, "horizon": horizon})
    except HorizonTooShort as e:
        if source is None:
            raise
        raise ConfigError(f"{source}: {key}: must be at least {e.least:g} s for its sweep {spec.sweep}, got {horizon:g} (at {horizon:g} s: {e.reason})") from None


def _check_random(sw: sampling.Sweep, source) -> None:
    """Refuse a sweep that draws nothing at random (grid or fixed axes, no noise): its training,
    validation and held-out batches are the same rollouts whatever their seeds."""
    if not sw.draws_at_random():
        raise ConfigError(f"{source}: sweep: {sw.source} draws nothing at random (its axes are grids or fixed values, and nothing is "
                          "noisy), so every batch tune draws from it (training, validation, held-out) would be the same rollouts; give it a random axis")


def problem(spec: TuneSpec, dtype: str | None = None, source: str | None = None) -> Problem:
    """``source``: the tune file, which a refusal of its own keys names (default: the sweep)."""
    sw = sweep_at(spec, spec.horizon, "horizon", source)
    if spec.holdout_horizon is not None:  # checked now: the comparison runs after the tuning
        sweep_at(spec, spec.holdout_horizon, "holdout_horizon", source)
    _check_random(sw, source or spec.sweep)
    steps = sw.sim_config().n_steps
    if source is not None and spec.checkpoint_every > steps:  # a tune file's chunk longer than the rollout: no checkpoints, and
        raise ConfigError(f"{source}: checkpoint_every: must be at most the horizon's {steps} steps (0: no checkpoints), "  # none of
                          f"got {spec.checkpoint_every}")  # fmt: skip  (the memory they save)
    names = [r.name for r in sw.run.requirement]
    if spec.loss.requirement is not None and spec.loss.requirement not in names:
        raise ConfigError(f"{source or spec.sweep}: loss.requirement: {spec.loss.requirement!r} is not a [[requirement]] of the sweep "
                          f"{spec.sweep}; its requirements: {', '.join(names) or '(none)'}")  # fmt: skip
    if dtype is not None:
        sw = sw.with_sim(dtype=dtype)
    cfg = dataclasses.replace(
        sw.sim_config(), controller=family_of(spec.controller), trace_every=0, checkpoint_every=spec.checkpoint_every, tilt_bound=math.radians(spec.tilt_bound_deg),
        clip_grad=spec.grad.clip,
    )
    train = _draw_batch(sw, spec.n_train, spec.seed_train)
    val = _draw_batch(sw, spec.n_val, spec.seed_val)
    if spec.gains is None:  # a spec built in Python, not by load(): the law's tunable gains
        spec = spec.model_copy(update={"gains": tunable(spec.controller)})
    theta0 = initial_theta(config.unstack(train, 0), spec.gains, cfg.controller)
    return Problem(spec, sw, cfg, train, val, theta0)


# ----------------------------------------------------------------------------- optimisation


def evaluate(theta: dict, batch: Params, cfg: SimConfig, loss: LossSpec, accept_tilt=None):
    """Aggregate loss and the number of unacceptable rollouts (diverged, non-finite, or tilted
    beyond ``accept_tilt``, rad; default ``cfg.tilt_bound``): gains with any are never selected
    as the best. The optimiser accepts at the bound less ``tilt_margin_deg``, so the gains it
    keeps stay that far inside the bound on the validation draws."""
    res = jax.vmap(rollout, in_axes=(0, None))(with_gains(batch, theta, cfg.controller), cfg)
    m = res.metrics
    accept = cfg.tilt_bound if accept_tilt is None else accept_tilt
    bad = m.diverged | m.non_finite | (m.min_cos_tilt < jnp.cos(accept)) | ~jnp.isfinite(res.final_position_error)
    return aggregate(sample_loss(m, loss, cfg.horizon, smooth_robustness(res, cfg, loss)), loss), jnp.sum(bad)


def optimize(pb: Problem, log=print) -> dict:
    """Adam on log-gains with global-norm clipping, restarted from the best validated gains with
    half the learning rate when a step is not finite or the validation gets worse (module doc)."""
    import optax

    spec = pb.spec
    opt = optax.chain(optax.clip_by_global_norm(spec.clip_norm), optax.inject_hyperparams(optax.adam)(learning_rate=spec.learning_rate))
    value_and_grad = train_value_and_grad(spec.n_train, spec.loss)
    val_eval = xla.jit(evaluate, static_argnums=(2, 3))

    theta, state = pb.theta0, opt.init(pb.theta0)
    t0 = time.perf_counter()
    log(f"tune: compiling and running the validation loss ({spec.n_val} rollouts of {spec.horizon:g} s), then value_and_grad "
        f"({spec.n_train} rollouts; its compile is the longest wait)")  # fmt: skip
    accept = jnp.asarray(math.radians(max(spec.tilt_bound_deg - spec.tilt_margin_deg, 1e-3)))
    v0, bad0 = (float(x) for x in val_eval(theta, pb.val, pb.cfg, spec.loss, accept))
    best = {"val": v0 if bad0 == 0 else math.inf, "theta": theta, "step": 0}
    history, restarts, bad_evals, train0 = [], [], 0, None

    def restart(step: int, why: str):
        """Back to the best validated gains with a fresh optimiser and half the learning rate."""
        lr = float(state[1].hyperparams["learning_rate"]) * 0.5
        fresh = opt.init(best["theta"])
        fresh[1].hyperparams["learning_rate"] = jnp.asarray(lr, fresh[1].hyperparams["learning_rate"].dtype)
        restarts.append({"step": step, "why": why, "learning_rate": lr})
        log(f"step {step:>4}: {why}: back to the best gains (step {best['step']}), learning rate halved to {lr:.3g}")
        return best["theta"], fresh

    for step in range(1, spec.steps + 1):
        value, grad = value_and_grad(theta, pb.train, pb.cfg, spec.loss)
        flat = jnp.concatenate([jnp.ravel(g) for g in jax.tree.leaves(grad)])
        finite = bool(jnp.all(jnp.isfinite(flat))) and math.isfinite(float(value))
        train0 = float(value) if train0 is None else train0
        entry = {"step": step, "train": float(value), "grad_norm": float(jnp.linalg.norm(flat)), "skipped": not finite}
        if not finite and step == 1:
            raise ConfigError("tune: the loss or its gradient is not finite at the initial gains; shorten the horizon or soften the perturbations")
        if finite:
            updates, state = opt.update(grad, state, theta)
            theta = optax.apply_updates(theta, updates)
        else:
            theta, state = restart(step, "the training loss or its gradient is not finite")
        if step % spec.eval_every == 0 or step == spec.steps:
            v, n_bad = (float(x) for x in val_eval(theta, pb.val, pb.cfg, spec.loss, accept))
            entry["val"], entry["val_bad"] = v, int(n_bad)
            if n_bad == 0 and math.isfinite(v) and v < best["val"]:
                best, bad_evals = {"val": v, "theta": theta, "step": step}, 0
            else:
                bad_evals += 1
            log(f"step {step:>4}: train {entry['train']:.4g}, val {v:.4g} ({int(n_bad)} bad; best {best['val']:.4g} at {best['step']})")
            if n_bad > 0 or not math.isfinite(v) or v > RESTART_RISE * best["val"]:
                # the descent left the region where the loss is a good guide (rollouts diverge or cross the tilt bound,
                # whose penalty then dominates): without a way back it would stay there
                why = (f"{int(n_bad)} validation rollouts diverged or came within tilt_margin_deg of the tilt bound" if n_bad > 0
                       else f"validation loss rose to {v:.4g}")  # fmt: skip
                theta, state = restart(step, why)
            if bad_evals >= spec.patience:
                history.append(entry)
                log(f"early stop: no validation improvement in {spec.patience} evaluations")
                break
        history.append(entry)
    if not math.isfinite(best["val"]):
        best["val"] = v0
    final_train = float(val_eval(best["theta"], pb.train, pb.cfg, spec.loss, accept)[0])
    return {
        "initial": {"train": train0, "val": v0},
        "final": {"train": final_train, "val": best["val"]},
        "best_step": best["step"],
        "steps_run": len(history),
        "skipped_steps": sum(e["skipped"] for e in history),
        "restarts": restarts,
        "wall_s": time.perf_counter() - t0,
        "gains_before": gains_dict(pb.theta0),
        "gains_after": gains_dict(best["theta"]),
        "history": history,
        "theta": best["theta"],
    }


def gains_dict(theta: dict) -> dict:
    out = {}
    for k, v in theta.items():
        g = np.exp(np.asarray(v, float))
        out[k] = float(g) if g.ndim == 0 else [float(x) for x in g]
    return out


def gains_tables(gains: dict, family: str = "adaptive") -> dict:
    """``{section: {gain: value}}`` of the run config (``[gains]``, ``[pid]``, ...)."""
    out: dict = {}
    for k, v in gains.items():
        out.setdefault(section_of(k, family), {})[k] = v
    return out


def write_gains_toml(gains: dict, path: Path, family: str = "adaptive") -> None:
    """The tuned gains as run-config tables, usable as ``--override FILE`` for ``qjax run``
    and ``qjax sweep``."""
    lines = ["# gains tuned by qjax tune; use with: qjax run CONFIG --override THIS_FILE"]
    for section, table in gains_tables(gains, family).items():
        lines.append(f"[{section}]")
        for k, v in table.items():
            val = f"[{', '.join(repr(x) for x in v)}]" if isinstance(v, list) else repr(v)
            lines.append(f"{k} = {val}")
    path.write_text("\n".join(lines) + "\n")


def loss_of_gains(pb: Problem, gains: dict, batch: Params) -> float:
    theta = {k: jnp.log(jnp.asarray(v, batch.controller.gamma_z0.dtype)) for k, v in gains.items()}
    return float(xla.jit(batch_loss, static_argnums=(2, 3))(theta, batch, pb.cfg, pb.spec.loss))


# ----------------------------------------------------------------------------- CLI job


def loss_curve(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = result["history"]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot([e["step"] for e in h], [e["train"] for e in h], label="train batch")
    ev = [e for e in h if "val" in e]
    ax.plot([0] + [e["step"] for e in ev], [result["initial"]["val"]] + [e["val"] for e in ev], "o-", label="validation batch")
    bad = [e for e in ev if e.get("val_bad")]
    if bad:
        ax.plot([e["step"] for e in bad], [e["val"] for e in bad], "x", color="#D55E00", ms=9, label="validation with bad rollouts (not kept)")
    ax.axvline(result["best_step"], color="gray", ls=":", label=f"best validation (step {result['best_step']})")
    for i, r in enumerate(result.get("restarts", [])):  # where the optimiser went back to the best gains
        ax.axvline(r["step"], color="#D55E00", lw=0.8, ls="--", label="back to the best gains, learning rate halved" if i == 0 else None)
    ax.set_yscale("log")
    ax.set(xlabel="optimiser step", ylabel="loss", title="Gain tuning: loss per step (log scale)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def holdout_overrides(spec: TuneSpec) -> dict:
    """The held-out comparison's overrides of the tune file's sweep."""
    over = {"controllers": [spec.controller], "n": spec.holdout_n, "seed": spec.holdout_seed, "keep_traces": 8}
    return over if spec.holdout_horizon is None else {**over, "horizon": spec.holdout_horizon}


def check_holdout(spec: TuneSpec, out: Path, source: str) -> None:
    """The held-out comparison's sweep and the room for its two folders, checked before the
    tuning: it runs after it (4294967296 draws were refused only then, minutes later)."""
    if spec.holdout_n == 0:
        return
    try:
        hold = sampling.load(spec.sweep, holdout_overrides(spec))
    except ConfigError as e:
        raise ConfigError(f"{source}: holdout_n, holdout_seed or holdout_horizon: {e}") from None
    needed, what = sweep.space_needed(hold, 1)
    storage.check_space(out, 2 * needed, f"the held-out comparison, tuned and initial gains on {what}")


def compare(pb: Problem, gains_after: dict, out: Path) -> dict:
    """Held-out before/after sweep (same draws), written as a sweep folder with its report."""
    import pandas as pd

    from qjax.study import report

    spec, over = pb.spec, holdout_overrides(pb.spec)
    import shutil

    if out.exists():
        shutil.rmtree(out)  # derived from this tuning run: rebuilt every time
    tables, manifest = [], None
    for name, gains in (("tuned", gains_after), ("initial", None)):
        sw = sampling.load(spec.sweep, over)
        if gains is not None:
            raw = sw.run.model_dump(mode="json")
            for section, table in gains_tables(gains, family_of(spec.controller)).items():
                raw[section] = {**raw[section], **table}
            sw = sampling.Sweep(sw.spec, config.validate(raw, sw.source, alone=False), sw.source, sw.text)
        res = sweep.run(sw, out / name, quiet=True)
        tables.append(res.table.assign(controller=name))
        manifest = manifest or res.manifest
    out.mkdir(parents=True, exist_ok=True)
    table = pd.concat(tables, ignore_index=True)
    table.to_parquet(out / "results.parquet", index=False)
    traces = [pd.read_parquet(out / n / "traces.parquet").assign(controller=n) for n in ("tuned", "initial") if (out / n / "traces.parquet").is_file()]
    if traces:
        pd.concat(traces, ignore_index=True).to_parquet(out / "traces.parquet", index=False)
    manifest = {**manifest, "controllers": ["tuned", "initial"], "sweep_file": f"{manifest['sweep_file']} (held out: tuned vs initial {spec.controller} gains)",
                "results_sha256": storage.file_sha256(out / "results.parquet"), "chunk_sha256": None,
                "sweep": {**manifest["sweep"], "sensitivity_draws": 0}}  # fmt: skip  (no gradient sensitivity of the comparison)
    storage.write_json(manifest, out / "manifest.json")
    report.build(out)
    g = table.groupby("controller")
    return {
        "mean_ise": g.ise_position.mean().to_dict(),
        "diverged": g.status.apply(lambda s: int((s == "diverged").sum() + (s == "non_finite").sum())).to_dict(),
        "max_peak_tilt_deg": g.peak_tilt_deg.max().to_dict(),
        "convergence_rate": g.converged.apply(lambda c: float(c.astype(bool).mean())).to_dict(),  # by the sweep's criterion, as the report
        "criterion": str(manifest["sweep"].get("criterion", "settled")),
    }


def run(path: str | Path, out_dir: str | Path, log=print) -> dict:
    from qjax.study import storage

    spec = load(path)
    with storage.nothing_left_on_refusal(out_dir):
        out = storage.check_writable(out_dir)
        pb = problem(spec, source=str(path))  # draws only: the numbers are checked against the sweep's dtype before anything compiles
        config.check_range(spec.model_dump(exclude={"sweep", "gains"}), pb.sweep.run.sim.dtype, str(path))
        check_holdout(spec, out, str(path))
        result = optimize(pb, log=log)
    write_gains_toml(result["gains_after"], out / "tuned_gains.toml", family_of(spec.controller))
    loss_curve(result, out / "loss_curve.png")
    summary = {k: v for k, v in result.items() if k != "theta"}
    if spec.holdout_n > 0:
        log(f"tune: held-out comparison, initial and tuned gains on {spec.holdout_n} draws each")
        summary["holdout"] = compare(pb, result["gains_after"], out / "compare")
        ise = summary["holdout"]["mean_ise"]
        summary["holdout"]["ise_reduction"] = ise["initial"] / ise["tuned"]
        summary["bounds"] = bound_margins(spec, summary["holdout"])
    summary["gradient"] = {"clip": spec.grad.clip}
    storage.write_json(summary, out / "tune.json")
    return summary


def bound_margins(spec: TuneSpec, holdout: dict) -> dict:
    """The held-out peak tilt's margin to the tilt bound, and a warning inside ``tilt_margin_deg``."""
    peak = float(holdout["max_peak_tilt_deg"]["tuned"])
    margin = spec.tilt_bound_deg - peak
    out = {"tilt_bound_deg": spec.tilt_bound_deg, "held_out_peak_tilt_deg": peak, "margin_deg": margin, "tilt_margin_deg": spec.tilt_margin_deg}
    if margin < spec.tilt_margin_deg:
        out["warning"] = (f"the tuned gains reach {peak:.1f} deg of peak tilt on the held-out draws, {margin:.1f} deg from the "
                          f"{spec.tilt_bound_deg:g} deg bound (margin asked: {spec.tilt_margin_deg:g} deg): they sit at the bound")  # fmt: skip
    return out


# ----------------------------------------------------------------------------- bench --grad


VJP_STEPS = 200  # steps that time one step's vjp: 25 understated it (a fixed cost per call), see step_vjp_ratio


class GradGoal(NamedTuple):
    """The gradient's speed goal: value_and_grad of tune's loss for ``n`` rows over ``horizon``
    seconds at most ``at_most`` times its forward pass (``qjax bench --grad`` times this case)."""

    n: int
    horizon: float
    at_most: float


GRAD_GOAL = GradGoal(n=4096, horizon=10.0, at_most=3.0)


def bench_grad(n: int = 256, horizon: float = 20.0, checkpoint_every: int = 25, rounds: int = 1, vjp_steps: int = VJP_STEPS,
               log=print) -> dict:
    """value_and_grad time over forward time (medians of ``rounds`` interleaved rounds), and
    XLA's memory estimate, for N rollouts; one step's vjp timed over ``vjp_steps`` steps."""
    spec = TuneSpec(sweep=config.MAIN_SWEEP, horizon=horizon, n_train=n, n_val=1, checkpoint_every=checkpoint_every)
    pb = problem(spec, dtype="float32")
    args = (pb.theta0, pb.train)
    fwd = xla.jit(batch_loss, static_argnums=(2, 3)).lower(*args, pb.cfg, spec.loss).compile()
    vg = train_value_and_grad(n, spec.loss).lower(*args, pb.cfg, spec.loss).compile()  # what tune trains with
    out = {"n": n, "horizon_s": horizon, "checkpoint_every": checkpoint_every, "blocks": grad_blocks(n, spec.loss)}
    progs = {"forward": fwd, "value_and_grad": vg}
    jax.block_until_ready([f(*args) for f in progs.values()])
    for name, times in xla.interleaved_times({k: (lambda f=f: f(*args)) for k, f in progs.items()}, rounds).items():
        out[f"{name}_s"] = float(np.median(times))
        mem = progs[name].memory_analysis()
        out[f"{name}_temp_mb"] = getattr(mem, "temp_size_in_bytes", 0) / 2**20 if mem is not None else None
    out["grad_over_forward"] = out["value_and_grad_s"] / out["forward_s"]
    # the same gradient without checkpointing: compiled (not run) for XLA's memory estimate
    plain_cfg = dataclasses.replace(pb.cfg, checkpoint_every=0)
    plain = xla.jit(jax.value_and_grad(batch_loss), static_argnums=(2, 3)).lower(*args, plain_cfg, spec.loss).compile()
    mem = plain.memory_analysis()
    out["value_and_grad_unchecked_temp_mb"] = getattr(mem, "temp_size_in_bytes", 0) / 2**20 if mem is not None else None
    out["step_vjp_over_step"] = step_vjp_ratio(pb, steps=vjp_steps)
    # value_and_grad = the checkpointed forward + per chunk its recomputed forward, which keeps
    # each step's residuals + per step its transpose: the scheme cannot cost less than 1 + that ratio
    out["grad_over_forward_bound"] = 1.0 + out["step_vjp_over_step"]
    n_dev = len(jax.tree.leaves(pb.train)[0].sharding.device_set)
    out["devices"] = n_dev
    layout = (f"blocks of {out['blocks'][1]} rows on each of {out['blocks'][0]} devices" if out["blocks"] is not None
              else "one batch" if n_dev == 1 else f"one batch split over {n_dev} devices")  # fmt: skip
    log(f"grad N={n}, {horizon:g} s: forward {out['forward_s']:.2f} s, value_and_grad {out['value_and_grad_s']:.2f} s in {layout} "
        f"({out['grad_over_forward']:.2f}x); XLA temporaries{' per device' if n_dev > 1 else ''}: forward {out['forward_temp_mb']:.2f} MB, value_and_grad "
        f"{out['value_and_grad_temp_mb']:.1f} MB checkpointed every {checkpoint_every} steps, "
        f"{out['value_and_grad_unchecked_temp_mb']:.0f} MB without; one step's vjp (its forward, keeping the residuals, and its transpose into the carry and the gains) costs "
        f"{out['step_vjp_over_step']:.2f}x the step, so this scheme's floor is {out['grad_over_forward_bound']:.2f}x (both measured, so within the machine's noise)")  # fmt: skip
    if (n, horizon) == (GRAD_GOAL.n, GRAD_GOAL.horizon):
        out["goal_met"] = out["grad_over_forward"] <= GRAD_GOAL.at_most
        log(f"the goal for this case, at most {GRAD_GOAL.at_most:g}x: {'met' if out['goal_met'] else 'not met'}")
    return out


def profile_grad(n: int = 4096, horizon: float = 0.25, controller: str = "adaptive", log=print, anchor: str = "step",
                 programs: tuple[str, ...] = ("forward", "value_and_grad")) -> dict:  # fmt: skip
    """Where tune's forward pass and its value_and_grad (of ``controller``'s tunable gains) spend
    their time, by line of the step and direction (:mod:`qjax.profiling`), for N rollouts of the
    main sweep in float32, one profiled call each beside one unprofiled (the tracer's own cost
    per kernel is the difference). ``anchor``: the function whose lines the kernels are charged
    to, ``rollout.step`` by default; a nested one by its qualified name, such as the RK4 stage
    ``"rk4.<locals>.stage"``. ``programs``: which of the two to profile."""
    from qjax import profiling

    spec = TuneSpec(sweep=config.MAIN_SWEEP, horizon=horizon, n_train=n, n_val=1, controller=controller)
    pb = problem(spec, dtype="float32")
    args, out = (pb.theta0, pb.train), {"n": n, "horizon_s": horizon, "controller": controller}
    both = (("forward", batch_loss), ("value_and_grad", jax.value_and_grad(batch_loss)))
    for name, fn in (pair for pair in both if pair[0] in programs):
        lowered = xla.jit(fn, static_argnums=(2, 3)).lower(*args, pb.cfg, spec.loss)
        out[name] = res = profiling.profile(lowered, args, calls=1, anchor=anchor)
        log(f"{controller}, {name}, N={n} over {horizon:g} s: {res['run_s']:.3f} s a call; the profiled call's kernels, "
            f"summed over threads: {res['kernel_s']:.3f} s")
        for line in profiling.table(res):
            log("  " + line)
    return out


def step_vjp_ratio(pb: Problem, steps: int = VJP_STEPS, rounds: int = 6) -> float:
    """The time of ``steps`` steps, each through its vjp, over the same steps forward, for ``pb``'s
    training batch at its initial gains; both compiled and timed interleaved (median of
    ``rounds``). Each vjp is what a checkpointed chunk's backward pass runs per step: the step's
    forward keeping its residuals, and its transpose into the carry's cotangent and the law's
    (summed over the steps and pulled back to the log-gains once, as value_and_grad does).
    Until 2026-12-21 the gains' cotangents were left out: 2.74x where they give 3.17x (tune's
    loss, N = 4096 over 200 steps, both programs in one interleaved run of 8 rounds). Each call
    also pays a fixed cost (the model, the carry in and out), so too few steps understate the
    ratio: at N = 4096, 25 steps gave 2.55x where 400 gave 3.2x (2026-12-20)."""
    cfg = pb.cfg
    carry = jax.vmap(lambda p: rolling.start(p, cfg))(with_gains(pb.train, pb.theta0, cfg.controller))
    args = (pb.theta0, pb.train, carry)
    progs = [xla.jit(lambda th, b, c, v=v: vjp_steps(cfg, th, b, c, steps, v)).lower(*args).compile() for v in (False, True)]
    return xla.cost_ratio(lambda: progs[1](*args), lambda: progs[0](*args), rounds)


def vjp_steps(cfg: SimConfig, theta: dict, batch: Params, carry, steps: int, through_vjp: bool):
    """``steps`` steps of every row from ``carry``, each plain or through its vjp (see
    :func:`step_vjp_ratio`), with the output cotangents all ones: ``(carry, the log-gains'
    cotangent summed over steps and rows)``. The carry's cotangents are kept live (added in at
    zero weight), not chained from step to step."""
    is_float = lambda a: jnp.issubdtype(a.dtype, jnp.floating)  # noqa: E731
    seed = lambda a: jnp.ones_like(a) if is_float(a) else np.zeros(a.shape, jax.dtypes.float0)  # noqa: E731

    def laws_of(th):  # the law's constants of every row, and (not differentiated) the rows themselves
        rows = with_gains(batch, th, cfg.controller)
        return jax.vmap(lambda p: rolling.model(p, cfg).law)(rows), rows

    laws, pull_gains, rows = jax.vjp(laws_of, theta, has_aux=True)

    def row(p, law, c):
        md = rolling.model(p, cfg)._replace(law=law)

        def body(state, i):
            c, acc = state
            one = lambda c, law: rolling.step(cfg, p, md._replace(law=law), c, rolling.gate_of(cfg, i >= 0))[0]  # noqa: E731
            if not through_vjp:
                return (one(c, md.law), acc), None
            out, pull = jax.vjp(one, c, md.law)
            ct, ct_law = pull(jax.tree.map(seed, out))
            return (jax.tree.map(lambda a, b: a + 0 * b if is_float(a) else a, out, ct), jax.tree.map(lambda a, b: a + b if is_float(a) else a, acc, ct_law)), None

        return jax.lax.scan(body, (c, jax.tree.map(jnp.zeros_like, md.law)), jnp.arange(steps, dtype=jnp.int32))[0]

    c, acc = jax.vmap(row)(rows, laws, carry)
    return c, pull_gains(acc)[0]
