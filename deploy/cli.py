"""`ddarm`: the command line of the testbed.

    ddarm reference --trajectory T1 --scheme all     the paper's experiment, in one process

Run `ddarm COMMAND --help` for each command's options.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from typing import Any

from bus.config import ALL_SCHEMES, ConfigError, Scheme, SimConfig


def parse_duration(text: str) -> float:
    """'2ms', '500us', '0.002s' or '0.002' (seconds) → seconds."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(ms|us|µs|s)?\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"not a duration: {text!r} (e.g. 2ms, 500us, 0.002s)")
    scale = {"ms": 1e-3, "us": 1e-6, "µs": 1e-6, "s": 1.0, None: 1.0}[m.group(2)]
    return float(m.group(1)) * scale


def parse_schemes(text: str) -> list[Scheme]:
    names = ALL_SCHEMES if text.strip().lower() == "all" else [s for s in text.split(",") if s.strip()]
    return [Scheme.parse(s) for s in names]


def add_sim_arguments(p: argparse.ArgumentParser) -> None:
    """Options that fix the simulation's result, shared by every command that runs the arm."""
    p.add_argument(
        "--trajectory",
        default="T1",
        help="T1 (the paper's §5.1), T2 (all six joints), or a TOML file of [[waypoint]] tables",
    )
    p.add_argument(
        "--scheme",
        default="all",
        help=f"comma-separated schemes or 'all' ({', '.join(ALL_SCHEMES)}); default all",
    )
    p.add_argument("--config", help="TOML file of SimConfig fields (see bus/config.py); flags override it")
    p.add_argument("--period", type=parse_duration, help="control period, e.g. 2ms (default) or 1ms")
    p.add_argument(
        "--exact-model",
        action="store_true",
        help="the dynamics server uses the true parameters (no mismatch)",
    )
    p.add_argument("--mismatch", type=float, help="max relative per-link mass/inertia error (default 0.10)")
    p.add_argument("--mismatch-seed", type=int, help="seed of the model errors (default 0)")
    p.add_argument("--noise-seed", type=int, help="seed of the sensor-noise streams (default 0)")
    p.add_argument("--no-quantization", action="store_true", help="ideal encoders (no 16-bit quantization)")
    p.add_argument(
        "--velocity-sensor",
        action="store_true",
        help="add a noisy velocity sensor, fused in the Kalman filter",
    )
    p.add_argument(
        "--allow-saturation",
        action="store_true",
        help="run even if the trajectory needs more torque than the limits (warns)",
    )


def config_from_args(args: argparse.Namespace) -> SimConfig:
    """SimConfig from --config, then the flags on top."""
    data: dict[str, Any] = SimConfig.from_toml(args.config).to_dict() if args.config else {}
    if args.period is not None:
        data["period"] = args.period
        data.setdefault("physics_substep", min(0.0005, args.period))
    if args.mismatch is not None:
        data["mismatch"] = args.mismatch
    if args.exact_model:
        data["mismatch"] = 0.0
    if args.mismatch_seed is not None:
        data["mismatch_seed"] = args.mismatch_seed
    if args.noise_seed is not None:
        data["noise_seed"] = args.noise_seed
    if args.no_quantization:
        data["encoder_bits"] = 0
    if args.velocity_sensor:
        data["velocity_sensor"] = True
    return SimConfig.from_dict(data)


class Progress:
    """A one-line progress display on stderr (a line per scheme when stderr is not a terminal)."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self._last = -1

    def __call__(self, scheme: str, i: int, n_schemes: int, k: int, n: int) -> None:
        if not self.enabled:
            return
        pct = 100 * k // n
        if self.tty and pct != self._last:
            bar = "#" * (pct // 5) + "." * (20 - pct // 5)
            sys.stderr.write(f"\r  [{i + 1}/{n_schemes}] {scheme:5s} [{bar}] {pct:3d}%")
            if k == n:
                sys.stderr.write("\n")
            sys.stderr.flush()
        elif not self.tty and k == n:
            sys.stderr.write(f"  [{i + 1}/{n_schemes}] {scheme} done ({n} ticks)\n")
        self._last = pct if k < n else -1


def cmd_reference(args: argparse.Namespace) -> int:
    from deploy.experiment import SaturationError, run_reference_experiment
    from supervisor.report import format_table2
    from supervisor.trajectory import load_trajectory

    config = config_from_args(args)
    schemes = parse_schemes(args.scheme)
    trajectory = load_trajectory(args.trajectory)
    try:
        run_dir, summary = run_reference_experiment(
            trajectory,
            schemes,
            config,
            out_base=args.out,
            figures=not args.no_figures,
            allow_saturation=args.allow_saturation,
            progress=Progress(not args.quiet and not args.json),
        )
    except SaturationError as e:
        print(f"ddarm reference: {e}", file=sys.stderr)
        return 3
    for w in summary["saturation_warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        model = (
            "exact model"
            if config.mismatch == 0
            else (f"estimated model ±{config.mismatch:.0%} (seed {config.mismatch_seed})")
        )
        print(
            f"\nTrajectory {trajectory.name}, T = {config.period * 1e3:g} ms, {model}, "
            f"encoder {config.encoder_bits or 'ideal'} bits\n"
        )
        print(format_table2(summary["schemes"]))
        print(f"\nrun directory: {run_dir}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ddarm", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser(
        "reference",
        help="run the paper's experiment in one process (the oracle)",
        description="Simulate the arm, its joint controllers and the dynamics server in "
        "one process; print a Table-2-style comparison; write a run directory "
        "(summary.json, provenance.json, timeseries.mcap, figures/).",
    )
    add_sim_arguments(p)
    p.add_argument("--out", default="runs", help="base folder of run directories (default ./runs)")
    p.add_argument("--json", action="store_true", help="print summary.json to stdout instead of the table")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures (faster)")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.set_defaults(func=cmd_reference)
    return parser


def main(argv: list[str] | None = None) -> int:
    from supervisor.trajectory import TrajectoryError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (TrajectoryError, ConfigError) as e:
        print(f"ddarm {args.command}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ddarm {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
