"""``qjax reliability``: how likely is a failure, when it is rare?

The limit state is ``g(u)``, ``u`` standard normal (:mod:`qjax.study.standard` maps it to the
sweep's continuous axes): a requirement's exact robustness, or ``threshold - metric``; failure
is ``g <= 0``, and a diverged rollout is a failure (``g = -inf``). What is held:

* one controller (``--controller``, default the sweep's first);
* discrete axes (grid, list, choice) are refused: condition on a value (make the axis fixed);
* the scenario's noise keys (turbulence, sensor noise) are conditioned on: every rollout uses
  the key of sample ``noise_sample`` of the sweep, so the probability is over the continuous
  axes for that one realisation of the noise.

The estimators (:mod:`qjax.study.rare`): ``form`` (design points by improved HL-RF with the
exact ``jax`` gradient of the whole rollout, several starts), ``sorm`` (curvatures at each
design point), ``is`` (importance sampling at the design points), ``subset`` (subset
simulation), ``mc`` (plain Monte-Carlo). ``is`` needs ``form``'s design points and runs it first.
"""

from __future__ import annotations

import dataclasses
import math
import time
import zlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from qjax import config, xla
from qjax.controllers import family_of
from qjax.errors import ConfigError
from qjax.rollout import BAD_STATUSES, FLAT_WHY, STATUS_NAMES, draws_noise, flat_in, for_jvp, rollout, summarize
from qjax.schema import repeated
from qjax.study import batch as batching
from qjax.study import objectives, rare, sampling, standard, worst

METHODS = ("form", "sorm", "is", "subset", "nais", "mc")
CHUNK = 4096  # rollouts per call at most
SPLIT = 512  # rows per call of a batch between SPLIT and CHUNK (see _calls)
BAD = tuple(STATUS_NAMES.index(s) for s in BAD_STATUSES)
MAX_BUDGET = 10_000_000


@dataclasses.dataclass
class Problem:
    sw: sampling.Sweep
    controller: str
    metric: str
    threshold: float | None
    transform: standard.Transform
    noise_sample: int
    cfg: object
    template: object  # host params of one row

    def describe(self) -> str:
        if self.metric.startswith(objectives.REQUIREMENT):
            name = self.metric.removeprefix(objectives.REQUIREMENT)
            formula = next(r.formula for r in self.sw.run.requirement if r.name == name)
            return f"requirement {name} violated: robustness of {formula} <= 0"
        return f"{objectives.column_of(self.metric)} >= {self.threshold:g}"


def check_args(methods, target_cov, budget, threshold, metric) -> tuple[str, ...]:
    methods = tuple(methods)
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise ConfigError(f"--method: unknown {', '.join(bad) or '(none)'}; allowed: {', '.join(METHODS)} (comma-separated)")
    if not (isinstance(target_cov, float) and math.isfinite(target_cov) and 0 < target_cov < 1):
        raise ConfigError(f"--target-cov: must be in (0, 1), got {target_cov}")
    if not isinstance(budget, int) or not 16 <= budget <= MAX_BUDGET:
        raise ConfigError(f"--budget: must be a whole number of rollouts in [16, {MAX_BUDGET}] per method, got {budget}")
    twice = repeated(methods)
    if twice:
        raise ConfigError(f"--method: {', '.join(twice)} listed twice (each method runs once)")
    if not metric.startswith(objectives.REQUIREMENT) and (threshold is None or not math.isfinite(threshold)):
        raise ConfigError(f"--threshold: --metric {metric} needs a finite threshold (failure: the metric >= it), got {threshold}")
    if not metric.startswith(objectives.REQUIREMENT) and threshold <= 0:  # every metric is >= 0: P = 1, no rare event to estimate
        raise ConfigError(f"--threshold: must be > 0 ({metric} is >= 0, so a threshold of {threshold:g} fails every rollout), got {threshold:g}")
    return methods


# each estimator option: the methods that use it, and its default (the one statement of both:
# the command line leaves an option it was not given None)
OPTIONS = {"starts": (("form", "sorm", "is"), 4), "level_size": (("subset",), 1000), "kernel": (("subset",), "mma"),
           "target_cov": (("is", "subset", "nais", "mc"), 0.1), "budget": (("is", "subset", "nais", "mc"), 100_000)}  # fmt: skip
DEFAULTS = {key: default for key, (_, default) in OPTIONS.items()}


def check_used(methods, given: dict, metric: str, threshold) -> None:
    """Refuse an option given (``given``: name -> value, None where not given) that none of
    ``methods`` uses, and a threshold beside a requirement (its robustness is the limit state)."""
    for key, value in given.items():
        users, flag = OPTIONS[key][0], "--" + key.replace("_", "-")
        if value is not None and not set(users) & set(methods):
            raise ConfigError(f"{flag}: has no effect: it is used by {', '.join(users[:-1])} or {users[-1]}, and --method is {','.join(methods)}"
                              if len(users) > 1 else f"{flag}: has no effect: it is used by {users[0]} alone, and --method is {','.join(methods)}")
    if metric.startswith(objectives.REQUIREMENT) and threshold is not None:
        raise ConfigError("--threshold: has no effect with --requirement (failure: its robustness <= 0); it goes with --metric")


def problem(sw: sampling.Sweep, metric: str, threshold: float | None, controller: str | None = None, noise_sample: int = 0,
            checkpoint_every: int = 25) -> Problem:  # fmt: skip
    objectives.check_metric(metric, [r.name for r in sw.run.requirement])
    if sw.spec.on_invalid != "error" or sw.spec.sampling != "random":
        raise ConfigError(f"{sw.source}: reliability needs on_invalid = \"error\" and sampling = \"random\" (a rejection or a design changes the distribution)")
    if not isinstance(noise_sample, int) or not 0 <= noise_sample < sw.n_samples:
        raise ConfigError(f"--noise-sample: must be a sample of the sweep in [0, {sw.n_samples - 1}], got {noise_sample}")
    if threshold is not None:  # in float32, 1e39 was compared as inf: nothing ever failed, and subset simulation ran to its budget
        config.check_range({"--threshold": threshold}, sw.run.sim.dtype, "")
    sw, controller = batching.one_controller(sw, controller)
    bases = {p: sampling.get_path(sw.base_params, p) for p in sw.axes}
    transform = standard.Transform(sw.axes, bases, sw.source)
    cfg = dataclasses.replace(sw.sim_config(), controller=family_of(controller), checkpoint_every=checkpoint_every,
                              soft_tilt=objectives.SOFT_TILT_BETA if metric == "peak_tilt" else 0.0)  # fmt: skip
    _, template, _ = batching.draw_batch_at(sw, np.array([noise_sample]))
    return Problem(sw, controller, metric, threshold, transform, noise_sample, cfg, template)


def check_gradient(pb: Problem, methods) -> None:
    """Refuse FORM, SORM and importance sampling (which start from FORM's design points) where
    the flight's derivative in a coordinate is zero by construction: HL-RF would put its
    design point at that coordinate's median, whatever its effect."""
    needing = [m for m in methods if m in ("form", "sorm", "is")]
    if needing:
        flat = [p for p in pb.sw.axes if p in flat_in(jax.tree.map(lambda x: x[0], pb.template), pb.cfg)]
        if flat:
            raise ConfigError(f"--method {','.join(needing)}: they need the gradient, and {', '.join(flat)}: {FLAT_WHY}; "
                              "use --method subset, nais or mc (sampling, no gradient)")


def _g(pb: Problem, summary: dict):
    value = objectives.true_value(pb.metric, summary)  # higher is worse
    g = -value if pb.metric.startswith(objectives.REQUIREMENT) else pb.threshold - value
    return jnp.where(jnp.isin(summary["status"], jnp.asarray(BAD)), -jnp.inf, g)


def _calls(n: int) -> list[tuple[int, int]]:
    """``n`` rows as calls of ``(rows, padded size)``: full CHUNKs, then the rest padded to a
    power of two (at least 8) up to SPLIT rows, and above that in calls of SPLIT rows where that
    pads less than one more CHUNK. So the sizes compiled are powers of two from 8 to SPLIT, and
    CHUNK: 1024 or 3000 rows, which compiled programs of 1024 and 4096 rows (the latter running
    1096 padding rows), now run as two and six calls of 512."""
    calls, rest = [(CHUNK, CHUNK)] * (n // CHUNK), n % CHUNK
    if rest > SPLIT and -(-rest // SPLIT) * SPLIT < CHUNK:
        k, r = divmod(rest, SPLIT)
        return calls + [(SPLIT, SPLIT)] * k + ([(r, SPLIT)] if r else [])
    return calls + ([(rest, CHUNK if rest > SPLIT else max(8, 1 << (rest - 1).bit_length()))] if rest else [])


def limit_state(pb: Problem, gradient_mode: str | None = None) -> rare.LimitState:
    """The batched limit state and its gradient (programs compiled once per padded batch size).
    ``gradient_mode``: ``"forward"`` (along the transform's Jacobian columns,
    :func:`qjax.study.objectives.forward_mode`) or ``"reverse"``; None: forward where it is the
    cheaper one for the call (:func:`qjax.study.objectives.forward_cheaper`)."""
    dtype = np.dtype(pb.sw.run.sim.dtype)
    fwd, grad = {}, {}

    def batch(xs: dict, n: int):
        rows = jax.tree.map(lambda a: np.repeat(a[:1], n, axis=0), pb.template)
        pad = {p: np.concatenate([v, np.repeat(v[-1:], n - len(v), 0)]).astype(dtype) for p, v in xs.items()}
        return jax.tree.map(jnp.asarray, rows), {p: jnp.asarray(v) for p, v in pad.items()}

    def run(b, xs, cfg=pb.cfg):
        res = jax.vmap(rollout, in_axes=(0, None))(batching.insert(b, xs), cfg)
        return _g(pb, summarize(res, cfg))

    def value_fn(u):
        out, s = [], 0
        for rows, m in _calls(len(u)):
            part, s = u[s : s + rows], s + rows
            if m not in fwd:  # one program per padded size (setdefault would build a new jit each call)
                fwd[m] = xla.jit(run)
            out.append(np.asarray(fwd[m](*batch(pb.transform.forward(part)[0], m)), float)[:rows])
        return np.concatenate(out) if out else np.zeros(0)

    def rows_of(x, b, cfg=pb.cfg):  # each row's limit state, 0 where not finite, and as it is
        g = run(b, x, cfg)
        return jnp.where(jnp.isfinite(g), g, 0.0), g

    def objective(x, b):
        finite, g = rows_of(x, b)
        return jnp.sum(finite), g

    along = objectives.forward_mode(lambda x, b: rows_of(x, b, for_jvp(pb.cfg)))  # the same values and derivative, with jax.jvp's rules

    def grad_fn(u):
        calls = _calls(len(u))
        if len(calls) > 1:
            ends = np.cumsum([rows for rows, _ in calls])
            parts = [grad_fn(u[e - rows : e]) for (rows, _), e in zip(calls, ends)]
            return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
        m = calls[0][1]
        xs, jacs = pb.transform.forward(u)
        forward = objectives.forward_cheaper(m, pb.transform.dim) if gradient_mode is None else gradient_mode == "forward"
        if (m, forward) not in grad:  # a new program per call would miss jit's cache and compile again
            grad[m, forward] = xla.jit(along if forward else jax.value_and_grad(objective, has_aux=True))
        rows, x = batch(xs, m)
        if forward:  # d g / d u directly, along the transform's Jacobian columns
            (_, g), dgdu = grad[m, forward](x, rows, pb.transform.directions(jacs, m, dtype))
            g, dg = np.asarray(g, float)[: len(u)], np.asarray(dgdu, float).T[: len(u)]
        else:
            (_, g), dx = grad[m, forward](x, rows)
            g = np.asarray(g, float)[: len(u)]
            dg = pb.transform.pullback(jacs, {p: np.asarray(v, float)[: len(u)] for p, v in dx.items()})
        return g, np.where(np.isfinite(g)[:, None], dg, np.nan)

    return rare.LimitState(value_fn, pb.transform.dim, grad_fn)


def gradient_cost(ls: rare.LimitState, u: np.ndarray) -> float:
    """A gradient row's time over a forward row's, both compiled first, on the same rows (>= 1)."""
    return max(1.0, xla.cost_ratio(lambda: ls.grad_fn(u), lambda: ls.value_fn(u)))


def form_starts(ls: rare.LimitState, rng, k: int, n: int) -> np.ndarray:
    """``k`` FORM starts: of ``n`` standard-normal draws, the lowest ``g`` in distinct directions."""
    u = rng.standard_normal((n, ls.dim))
    g = ls.value(u)
    order = np.argsort(np.where(np.isfinite(g), g, -np.inf), kind="stable")
    picked = []
    for i in order:
        d = u[i] / max(np.linalg.norm(u[i]), 1e-12)
        if all(d @ (u[j] / max(np.linalg.norm(u[j]), 1e-12)) < 0.9 for j in picked):
            picked.append(i)
        if len(picked) == k:
            break
    return u[picked]


def nais(ls: rare.LimitState, seed: int, target_cov: float, budget: int, levels: int = 10) -> dict:
    """OpenTURNS's NAIS (Morio 2011; Papaioannou et al. 2019) with qjax's limit state as a
    vectorised function: one call of ``budget / levels`` rollouts per adaptation level (its
    own overhead per call is negligible next to the batch, ``examples/openturns_overhead.py``)."""
    try:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import openturns as ot
    except ImportError:
        raise ConfigError("--method nais: needs OpenTURNS (pip install 'qjax[reliability]')") from None
    ot.Log.Show(ot.Log.NONE)
    t0, spent0 = time.perf_counter(), ls.mark()
    f = ot.PythonFunction(ls.dim, 1, func_sample=lambda u: ls.value(np.asarray(u, float))[:, None])
    event = ot.ThresholdEvent(ot.CompositeRandomVector(f, ot.RandomVector(ot.Normal(ls.dim))), ot.LessOrEqual(), 0.0)
    ot.RandomGenerator.SetSeed(int(seed))
    algo = ot.NAIS(event, 0.1)
    algo.setMaximumOuterSampling(1)
    algo.setBlockSize(max(64, budget // levels))
    algo.setMaximumCoefficientOfVariation(target_cov)
    algo.run()
    r = algo.getResult()
    p, cov = r.getProbabilityEstimate(), r.getCoefficientOfVariation()
    half = r.getConfidenceLength(0.95) / 2
    return rare.estimate_record("nais", p, max(p - half, 0.0), p + half, cov, ls, spent0, t0, block=max(64, budget // levels), openturns=ot.__version__)


def _rng(seed: int, method: str):
    return np.random.default_rng([seed, zlib.crc32(method.encode())])


def design_point_record(pb: Problem, point: dict) -> dict:
    """A design point in physical units, its coordinates' importance and a replay command."""
    xs, _ = pb.transform.forward(np.asarray(point["u"], float)[None])
    values = {p: np.asarray(v[0], float).tolist() for p, v in xs.items()}
    alpha = np.asarray(point["alpha"], float)
    importance = dict(sorted(zip(pb.transform.names, (alpha * alpha).tolist()), key=lambda kv: -kv[1]))
    return {**point, "params": values, "importance": importance, "replay": worst.replay_command(pb.sw, pb.controller, values, pb.noise_sample)}


def _no_design_point(ls: rare.LimitState, starts: int) -> str:
    """Why FORM has no design point, with the one rollout at the origin that tells the common case
    (SORM and importance sampling, which start from one, were left out without a word)."""
    why = f"FORM found no converged design point from {starts} starts"
    if ls.value(np.zeros((1, ls.dim)))[0] <= 0:
        why += "; the origin (every coordinate at its median) fails already: beta <= 0, no rare event, and Monte-Carlo answers it"
    return why


def estimate(pb: Problem, methods=METHODS, target_cov: float = DEFAULTS["target_cov"], budget: int = DEFAULTS["budget"], seed: int = 0,
             starts: int = DEFAULTS["starts"], level_size: int = DEFAULTS["level_size"], kernel: str = DEFAULTS["kernel"],
             log=print) -> tuple[dict, tuple]:  # fmt: skip
    """Every requested estimator on one limit state; the FORM design points first where needed."""
    ls = limit_state(pb)
    ls.record = 20_000
    out = {"failure": pb.describe(), "controller": pb.controller, "coordinates": pb.transform.names, "noise_sample": pb.noise_sample,
           "conditioned_on": f"the noise key of sample {pb.noise_sample} (turbulence, sensor noise: one realisation for every rollout)"
                             if draws_noise(pb.cfg) else "no noise (the sweep draws neither turbulence nor sensor noise)",
           "target_cov": target_cov, "budget_per_method": budget, "seed": seed, "estimates": {}}  # fmt: skip
    if any(m in methods for m in ("form", "sorm", "is")):
        log(f"reliability: FORM from {starts} starts ({pb.transform.dim} standard-normal coordinates; compiling the gradient)")
        spent0 = ls.mark()
        u0 = form_starts(ls, _rng(seed, "starts"), starts, max(64, 16 * starts))
        ls.grad_cost = gradient_cost(ls, u0)
        ls.runs, ls.grad_rows = ls.runs + 2 * len(u0), ls.grad_rows + 2 * len(u0)  # the timing runs
        fr = rare.form(ls, u0)
        fr["rollouts"] = ls.since(spent0)  # with the starts' draws and the timing
        fr["design_points"] = [design_point_record(pb, p) for p in fr["design_points"]]
        fr["gradient_cost_rollouts"] = ls.grad_cost
        out["estimates"]["form"] = fr
        if not fr["design_points"]:
            fr["note"] = _no_design_point(ls, starts)
            fr["rollouts"] = ls.since(spent0)
            out["skipped"] = {m: "it starts from a design point, and FORM found none" for m in ("sorm", "is") if m in methods}
            log(f"reliability: {fr['note']}")
    if "sorm" in methods and out["estimates"]["form"]["design_points"]:
        log("reliability: SORM (Hessians by central differences of the gradient)")
        out["estimates"]["sorm"] = rare.sorm_all(ls, out["estimates"]["form"])
    if "is" in methods and out["estimates"]["form"]["design_points"]:
        log(f"reliability: importance sampling at {len(out['estimates']['form']['design_points'])} design point(s)")
        out["estimates"]["is"] = rare.importance(ls, out["estimates"]["form"]["design_points"], _rng(seed, "is"), target_cov, budget)
    if "subset" in methods:
        log(f"reliability: subset simulation ({level_size} per level, {kernel} kernel)")
        out["estimates"]["subset"] = rare.subset(ls, _rng(seed, "subset"), level_size, 0.1, target_cov, budget, kernel)
    if "nais" in methods:
        log("reliability: OpenTURNS's NAIS (non-parametric adaptive importance sampling) on the batched limit state")
        out["estimates"]["nais"] = nais(ls, seed, target_cov, budget)
    if "mc" in methods:
        log(f"reliability: plain Monte-Carlo (up to {budget} rollouts)")
        out["estimates"]["mc"] = rare.monte_carlo(ls, _rng(seed, "mc"), target_cov, budget)
    return out, ls.seen()


def figure(result: dict, seen: tuple, path: Path) -> str | None:
    """The failure domain in the two most important coordinates of the first design point: the
    points evaluated (failed or not), the design points, FORM's hyperplane and the beta circle."""
    form = result["estimates"].get("form", {})
    points = form.get("design_points") or []
    u, g = seen
    keep = np.all(np.isfinite(u), axis=1)  # a point at inf (once FORM's, on a flat limit state) has no place on the axes
    u, g = u[keep], g[keep]
    if not len(u):
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qjax.study.figures import save

    names = result["coordinates"]
    order = [names.index(k) for k in points[0]["importance"]][:2] if points else list(range(min(2, len(names))))
    i, j = (order + [None])[:2]
    fig, ax = plt.subplots(figsize=(6.5, 5))
    fail = g <= 0
    y = u[:, j] if j is not None else np.zeros(len(u))
    ax.scatter(u[~fail, i], y[~fail], s=3, color="#0072B2", alpha=0.35, lw=0, label="evaluated, safe")
    ax.scatter(u[fail, i], y[fail], s=4, color="#D55E00", alpha=0.6, lw=0, label="evaluated, failed")
    span = 1.2 * max([float(np.percentile(np.abs(u[:, [i] + ([j] if j is not None else [])]), 99.5))] + [abs(pt["beta"]) for pt in points])
    for k, pt in enumerate(points):
        ux, a = np.asarray(pt["u"]), np.asarray(pt["alpha"])
        ax.plot(ux[i], ux[j] if j is not None else 0, "k*", ms=12, label="design points" if k == 0 else None)
        if j is not None and np.hypot(a[i], a[j]) > 1e-9:  # alpha . u = beta through u*, in the plane of i and j
            v = np.array([-a[j], a[i]]) / np.hypot(a[i], a[j])
            t = np.linspace(-2 * span, 2 * span, 2)
            ax.plot(ux[i] + t * v[0], ux[j] + t * v[1], "k--", lw=0.8, label="FORM hyperplane" if k == 0 else None)
    if points:
        t = np.linspace(0, 2 * np.pi, 200)
        ax.plot(points[0]["beta"] * np.cos(t), points[0]["beta"] * np.sin(t), color="gray", lw=0.8, label=f"|u| = beta = {points[0]['beta']:.3f}")
    ax.set_xlim(-span, span)
    if j is not None:
        ax.set_ylim(-span, span)
    ax.set(xlabel=f"u: {names[i]}", ylabel=f"u: {names[j]}" if j is not None else "", aspect="equal" if j is not None else "auto",
           title=f"Failure domain of {result['controller']} (standard-normal space)")  # fmt: skip
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return save(fig, path).name


def run(sweep_path: str, out_dir: str, metric: str, threshold: float | None = None, methods=METHODS, target_cov: float | None = None,
        budget: int | None = None, controller: str | None = None, seed: int | None = None, starts: int | None = None,
        level_size: int | None = None, kernel: str | None = None, noise_sample: int | None = None, log=print) -> dict:  # fmt: skip
    """Validate, estimate, write ``reliability.json`` and ``reliability.png`` in ``out_dir``. An
    estimator option left None takes its default (:data:`DEFAULTS`); one given that none of
    ``methods`` uses is refused."""
    from qjax.study import storage

    given = {"starts": starts, "level_size": level_size, "kernel": kernel, "target_cov": target_cov, "budget": budget}
    starts, level_size, kernel, target_cov, budget = (DEFAULTS[k] if v is None else v for k, v in given.items())
    methods = check_args(methods, target_cov, budget, threshold, metric)
    check_used(methods, given, metric, threshold)
    if kernel not in ("mma", "acs"):
        raise ConfigError(f"--kernel: must be mma (modified Metropolis) or acs (adaptive conditional sampling), got {kernel!r}")
    # a seed is one 32-bit word, as a sweep's is (OpenTURNS' generator overflowed past 64 bits)
    ranges = (("--starts", starts, 1, 64), ("--level-size", level_size, 100, 1_000_000), ("--seed", 0 if seed is None else seed, 0, 2**32 - 1))
    for key, value, low, high in ranges:
        if not isinstance(value, int) or not low <= value <= high:
            raise ConfigError(f"{key}: must be a whole number in [{low}, {high}], got {value}")
    sw = sampling.load(sweep_path)
    if noise_sample is not None and not draws_noise(sw.sim_config()):  # every sample's key gave the same rollouts
        raise ConfigError("--noise-sample: has no effect: the sweep draws no noise (neither turbulence nor sensor noise)")
    noise_sample = 0 if noise_sample is None else noise_sample
    with storage.nothing_left_on_refusal(out_dir):
        out = storage.check_writable(out_dir)
        pb = problem(sw, metric, threshold, controller, noise_sample)
        check_gradient(pb, methods)
        result, seen = estimate(pb, methods, target_cov, budget, sw.spec.seed if seed is None else seed, starts, level_size, kernel, log)
    result.update(sweep_file=str(sweep_path), metric=metric, threshold=threshold, methods=list(methods), figure=None)
    storage.write_json(_plain(result), out / "reliability.json")  # the estimates first: a figure is no reason to lose them
    result["figure"] = figure(result, seen, out / "reliability.png")
    storage.write_json(_plain(result), out / "reliability.json")
    return result


def _plain(obj):
    """JSON-ready: NumPy scalars and arrays as Python numbers and lists."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj

