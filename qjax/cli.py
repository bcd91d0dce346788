"""Command line: thin wrappers over library functions (a notebook can call each of them)."""

from __future__ import annotations

import argparse
import sys

from qjax.config import ConfigError


def _run(args) -> int:
    from qjax import config, simulate

    overrides = list(args.set or [])
    if args.horizon is not None:
        overrides.append(f"sim.horizon={args.horizon}")
    spec = config.load(args.config, overrides)
    run = simulate.simulate(spec)
    paths = simulate.write(run, args.out, figures=not args.no_figures)
    for name, row in run.summary["controllers"].items():
        st = row["settling_time_s"]
        print(
            f"{name:>13}: status={row['status']}, final |e_p| = {row['final_position_error_m']:.3g} m, "
            f"yaw = {row['final_yaw_error_deg']:.3g} deg, settling = "
            f"{'never' if st is None else f'{st:.2f} s'}, r_C_hat = {row['com_hat_m']}"
        )
    print(f"wrote {len(paths)} files to {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="qjax", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="simulate one config with every controller, write figures and summary.json")
    r.add_argument("config", help="run config (TOML), e.g. configs/paper.toml")
    r.add_argument("--out", default="reports/run", help="output folder (default: reports/run)")
    r.add_argument("--horizon", type=float, help="override sim.horizon (s)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value (TOML syntax)")
    r.add_argument("--no-figures", action="store_true", help="skip the PNGs")
    r.set_defaults(func=_run)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"qjax: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("qjax: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
