"""Command line: thin wrappers over library functions (a notebook can call each of them)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import qjax


def _run(args) -> int:
    from qjax import config, simulate

    overrides = list(args.set or [])
    if args.horizon is not None:
        overrides.append(f"sim.horizon={args.horizon}")
    spec = config.load(args.config, overrides)
    run = simulate.simulate(spec)
    paths = simulate.write(run, args.out, figures=not args.no_figures)
    _print_run(run)
    print(f"wrote {len(paths)} files to {args.out}")
    return 0


def _print_run(run) -> None:
    for name, row in run.summary["controllers"].items():
        st = row["settling_time_s"]
        print(
            f"{name:>13}: status={row['status']}, final |e_p| = {row['final_position_error_m']:.3g} m, "
            f"yaw = {row['final_yaw_error_deg']:.3g} deg, settling = "
            f"{'never' if st is None else f'{st:.2f} s'}, r_C_hat = {row['com_hat_m']}"
        )


def _sweep(args) -> int:
    if args.devices != 1:
        qjax.use_cpu_devices(args.devices or None)
    from qjax import sampling, sweep

    sw = sampling.load(args.sweep, {"n": args.n, "seed": args.seed})
    out = Path(args.out)
    res = sweep.run(sw, out, resume=args.resume, quiet=args.quiet)
    m = res.manifest
    counts = res.table.groupby(["controller", "status"]).size().to_dict() if len(res.table) else {}
    rate = m.get("rollouts_per_s")
    print(
        f"{m['n_samples']} draws x {len(m['controllers'])} controllers on {len(m['devices'])} device(s): "
        f"compile {m['compile_s']:.1f} s, run {m['run_s']:.1f} s"
        + (f", {rate:,.0f} rollouts/s ({m['env_steps_per_s'] / 1e6:.1f} M env-steps/s)" if rate else "")
    )
    for (ctrl, status), k in sorted(counts.items()):
        print(f"  {ctrl:>13} {status:>12}: {k}")
    if not m["complete"]:
        print(f"incomplete: run again with --resume to finish {out}", file=sys.stderr)
        return 1
    if not args.no_report:
        from qjax import report

        page = report.build(out)
        print(f"report: {page}")
    print(f"results: {out / 'results.parquet'}")
    return 0


def _replay(args) -> int:
    from qjax import simulate, sweep

    sw, man = sweep.from_manifest(args.dir)
    controllers = list(sw.spec.controllers)
    host = sweep.replay_params(sw, args.sample)
    if args.controller:
        if args.controller not in controllers:
            raise qjax.ConfigError(f"--controller: {args.controller!r} is not in this sweep; allowed: {', '.join(controllers)}")
        i = controllers.index(args.controller)
        import jax

        host = jax.tree.map(lambda x: x[i : i + 1], host)
        controllers = [args.controller]
    cfg = sw.sim_config(trace_every=sw.run.sim.trace_every or 10)
    dump = {"run_config": man["run_config"], "sweep_file": man["sweep_file"], "sample": args.sample}
    run = simulate.simulate_params(host, controllers, cfg, dump)
    out = Path(args.out) if args.out else Path(args.dir) / f"replay-{args.sample}"
    paths = simulate.write(run, out)
    _print_run(run)
    print(f"wrote {len(paths)} files to {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="qjax", description="Robustness studies of adaptive quadrotor controllers in JAX.")
    sub = ap.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="simulate one config with every controller, write figures and summary.json")
    r.add_argument("config", help="run config (TOML), e.g. configs/paper.toml")
    r.add_argument("--out", default="reports/run", help="output folder (default: reports/run)")
    r.add_argument("--horizon", type=float, help="override sim.horizon (s)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value (TOML syntax)")
    r.add_argument("--no-figures", action="store_true", help="skip the PNGs")
    r.set_defaults(func=_run)

    s = sub.add_parser("sweep", help="Monte-Carlo / grid sweep: results.parquet, manifest.json and the report")
    s.add_argument("sweep", help="sweep file (TOML), e.g. sweeps/wind_com.toml")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--n", type=int, help="override the number of draws")
    s.add_argument("--seed", type=int, help="override the seed")
    s.add_argument("--resume", action="store_true", help="finish an interrupted sweep in --out")
    s.add_argument("--devices", type=int, default=0, help="CPU devices to shard over (default: all cores; 1: one)")
    s.add_argument("--no-report", action="store_true", help="skip the HTML report")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.set_defaults(func=_sweep)

    p = sub.add_parser("replay", help="re-run one rollout of a sweep with full traces and figures")
    p.add_argument("dir", help="sweep output folder")
    p.add_argument("--sample", type=int, required=True, help="draw index (the 'sample' column)")
    p.add_argument("--controller", help="only this controller (default: all of the sweep's)")
    p.add_argument("--out", help="output folder (default: DIR/replay-SAMPLE)")
    p.set_defaults(func=_replay)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except qjax.ConfigError as e:
        print(f"qjax: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("qjax: interrupted; finished chunks are kept (use --resume)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
