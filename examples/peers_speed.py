"""Throughput side by side, in one interleaved run: qjax, crazyflow, a plain-JAX simple
quadrotor (the ceiling of a step that does almost nothing), and qjax's NumPy twin.

    python3 examples/peers_speed.py --crazyflow-python VENV/bin/python

Each peer runs in a process of its own (crazyflow 0.4 refuses the JAX that qjax pins, so it
lives in its own virtual environment: ``python3 -m venv VENV && VENV/bin/pip install
crazyflow==0.4.0 "jax<0.10.2"``); the rounds rotate the order, so that a drift of this shared
machine hits every peer alike, and each peer's median round counts. Every JAX peer gets N
vehicles float32 sharded over one CPU device per core. What an env-step is differs by peer and
is printed: qjax's is one vehicle through one 1 ms control period (reference, the adaptive
law, allocation, RK4 plant with the CoM offset, metrics); crazyflow's is one drone through one
step of its default pipeline (500 Hz, Euler, its state controller at 100 Hz); the ceiling's is
one 1 ms step of a PD-controlled rigid body with Euler integration and nothing else.
Each peer's FLOPs per env-step are XLA's cost analysis of its compiled step, and the fraction
of peak is against the FMA peak that ``qjax bench`` measures (in the qjax process).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.abspath(__file__)


def _devices_env(cores: int) -> dict:
    return {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={cores}", "JAX_PLATFORMS": "cpu"}


def _timed(fn, state, repeats: int = 3) -> float:
    import jax

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(state))
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def _flops(lowered, rows: float) -> float:
    cost = lowered.compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost.get("flops", float("nan"))) / rows


def run_qjax(n: int, seconds: float) -> dict:
    from qjax import bench

    out = bench.scenarios(("all-off",), n=n, horizon=seconds, rounds=3, log=lambda *_: None)
    r, peak = out["all-off"], out["machine_peak"]
    return {"env_steps_per_s": r["env_steps_per_s"], "flops_per_env_step": r["flops_per_env_step"], "peak_flops_per_s": peak["flops_per_s"],
            "env_step": "1 ms control period: reference, adaptive law, allocation, RK4 plant with CoM offset, metrics"}  # fmt: skip


def run_numpy(n: int, seconds: float) -> dict:
    import jax

    from qjax import bench

    jax.config.update("jax_enable_x64", True)  # the twin's check against JAX is in float64
    r = bench.measure_numpy(bench.main_sweep("float64", seconds), n, min(seconds, 0.25))
    return {"env_steps_per_s": r["env_steps_per_s"], "env_step": "qjax's env-step in NumPy, float64, one core"}


def _ceiling_step(s, dt=1e-3):
    """PD position and attitude loops on a rigid body (unit inertia, mass 1), Euler integration."""
    import jax.numpy as jnp

    x, y, z, vx, vy, vz, phi, th, psi, p, q, r = s
    ax, ay, az = -4.0 * x - 3.0 * vx, -4.0 * y - 3.0 * vy, -4.0 * (z - 1.0) - 3.0 * vz
    thrust = az + 9.81
    phi_d, th_d = -ay / 9.81, ax / 9.81
    mp, mq, mr = 100.0 * (phi_d - phi) - 20.0 * p, 100.0 * (th_d - th) - 20.0 * q, -20.0 * psi - 5.0 * r
    cphi, sphi, cth, sth = jnp.cos(phi), jnp.sin(phi), jnp.cos(th), jnp.sin(th)
    fx, fy, fz = thrust * sth, -thrust * sphi * cth, thrust * cphi * cth - 9.81
    return (x + dt * vx, y + dt * vy, z + dt * vz, vx + dt * fx, vy + dt * fy, vz + dt * fz, phi + dt * p, th + dt * q, psi + dt * r,
            p + dt * mp, q + dt * mq, r + dt * mr)  # fmt: skip


def run_ceiling(n: int, seconds: float) -> dict:
    import jax
    import jax.numpy as jnp
    from jax.sharding import NamedSharding, PartitionSpec

    mesh = jax.make_mesh((len(jax.devices()),), ("rows",))
    steps = int(round(seconds / 1e-3))
    key = jax.random.split(jax.random.key(0), 12)
    s = tuple(jax.device_put(0.1 * jax.random.normal(k, (n,), jnp.float32), NamedSharding(mesh, PartitionSpec("rows"))) for k in key)
    run = jax.jit(lambda s: jax.lax.scan(lambda c, _: (_ceiling_step(c), None), s, length=steps)[0])
    jax.block_until_ready(run(s))
    t = _timed(run, s)
    return {"env_steps_per_s": n * steps / t, "flops_per_env_step": _flops(jax.jit(_ceiling_step).lower(s), n / len(jax.devices())),
            "env_step": "1 ms of a PD-controlled rigid body, Euler, no CoM, no metrics"}  # fmt: skip


def run_crazyflow(n: int, seconds: float) -> dict:
    import crazyflow  # noqa: F401  (sets SciPy's array-API flag before SciPy loads)
    import jax
    import jax.numpy as jnp
    from crazyflow.sim import Sim
    from crazyflow.sim.sharding import world_mesh

    sim = Sim(n_worlds=n, control="state", mesh=world_mesh(jax.devices()))
    cmd = jnp.zeros((n, 1, 16), jnp.float32).at[..., 2].set(1.0).at[..., 12].set(1.0)  # hover at 1 m, level
    sim.state_control(cmd)
    steps = int(round(seconds * sim.freq))
    step = jax.jit(lambda d: sim._step(d, steps))  # noqa: SLF001  (its compiled pipeline, as Sim.step runs it)
    jax.block_until_ready(step(sim.data))
    t = _timed(step, sim.data)
    one = jax.jit(lambda d: sim._step(d, 1)).lower(sim.data)  # noqa: SLF001
    return {"env_steps_per_s": n * steps / t, "flops_per_env_step": _flops(one, n / len(jax.devices())),
            "env_step": f"one {1000 / sim.freq:g} ms step of crazyflow {crazyflow.__version__}'s default pipeline, state control"}  # fmt: skip


PEERS = {"qjax": run_qjax, "crazyflow": run_crazyflow, "ceiling": run_ceiling, "numpy_twin": run_numpy}


def _child(peer: str, python: str, args) -> dict:
    cmd = [python, HERE, "--one", peer, "--n", str(args.n), "--seconds", str(args.seconds)]
    with tempfile.TemporaryDirectory() as cwd:  # crazyflow's MuJoCo writes a log file where it runs
        proc = subprocess.run(cmd, env=_devices_env(args.cores), cwd=cwd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        sys.exit(f"{peer}: {proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else 'failed'}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=4096)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--cores", type=int, default=len(os.sched_getaffinity(0)))
    ap.add_argument("--crazyflow-python", default=None, help="a Python with crazyflow installed (left out: no crazyflow row)")
    ap.add_argument("--one", choices=sorted(PEERS), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(PEERS[args.one](args.n, args.seconds)))
        return
    pythons = {"qjax": sys.executable, "ceiling": sys.executable, "numpy_twin": sys.executable}
    if args.crazyflow_python:
        pythons["crazyflow"] = args.crazyflow_python
    names, runs = list(pythons), {p: [] for p in pythons}
    for r in range(args.rounds):
        for peer in names[r % len(names):] + names[: r % len(names)]:
            runs[peer].append(_child(peer, pythons[peer], args))
    _table(runs, args)


def _table(runs: dict, args) -> None:
    med = {p: sorted(rs, key=lambda x: x["env_steps_per_s"])[len(rs) // 2] for p, rs in runs.items()}
    peak = med["qjax"]["peak_flops_per_s"]
    base = med["qjax"]["env_steps_per_s"]
    print(f"N = {args.n} float32 (the twin: float64, one core), {args.cores} cores, {args.seconds:g} s simulated, median of {args.rounds} "
          f"interleaved rounds, {time.strftime('%Y-%m-%d')}; FMA peak {peak / 1e9:.1f} GFLOP/s\n")  # fmt: skip
    print("| peer | M env-steps/s (each round) | vs qjax | FLOPs / env-step | of FMA peak | env-step |\n| --- | --- | --- | --- | --- | --- |")
    for p, m in med.items():
        rate = m["env_steps_per_s"]
        each = ", ".join(f"{x['env_steps_per_s'] / 1e6:.2f}" for x in runs[p])
        fl = m.get("flops_per_env_step")
        frac = f"{100 * rate * fl / peak:.1f} %" if fl else "-"
        print(f"| {p} | {rate / 1e6:.2f} ({each}) | {rate / base:.2f}x | {f'{fl:.0f}' if fl else '-'} | {frac} | {m['env_step']} |")


if __name__ == "__main__":
    main()
