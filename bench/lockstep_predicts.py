"""Benchmark: does the lockstep run predict the realtime one? Max position error per joint, side by side.

Realtime runs of CT3 (their run directories, e.g. the ones bench/shortest_period.py keeps under
its --out) give, per joint, the max position tracking error |q_d − q| (summary.json:
max_pos_error) and the p50 of sample → applied. The same scheme on the same trajectory then runs
in lockstep (in process: the reference, which a lockstep run over the bus reproduces to 1e-9
rad, a test) with `compute_delay` = that p50 rounded to a physics substep (the plant takes τ(k)
that long after sample k, as the realtime amplifiers did). A joint is predicted when
lockstep/3 ≤ realtime ≤ 3 × lockstep, or both errors are within 2 encoder counts.

Usage: .venv/bin/python bench/lockstep_predicts.py RUN_DIR... (realtime CT3 runs of one
trajectory and period; their median is compared)
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import deploy  # noqa: E402, F401  (one BLAS thread per process, before numpy loads)
from bus.model.config import Scheme, SimConfig  # noqa: E402

RATIO = 3.0
COUNTS = 2  # encoder counts under which two errors are both "nothing"


class NotComparable(ValueError):
    """The run directories given are not realtime runs of one trajectory, scheme and configuration
    with at least one completed."""


def prediction(run_dirs: list[Path]) -> dict:
    """The lockstep prediction of the completed realtime runs among run_dirs (module docstring):
    {trajectory, scheme, period_ms, runs, p50_us, compute_delay_ms, joints: [{realtime, lockstep,
    ratio, small, predicted}] (max errors in rad), predicted: every joint}. Raises NotComparable."""
    from deploy.reference import run_scheme
    from supervisor.evaluation import tracking_accuracy
    from supervisor.trajectory import load_trajectory

    summaries = [json.loads((d / "summary.json").read_text()) for d in run_dirs]
    done = [(d, s) for d, s in zip(run_dirs, summaries, strict=True) if s.get("outcome") == "completed"]
    if not done:
        raise NotComparable("no completed run among those given")
    kinds = {(s["trajectory"], s["scheme"], s["clock"]) for _, s in done}
    if len(kinds) != 1 or next(iter(kinds))[2] != "realtime":
        raise NotComparable(f"expected realtime runs of one trajectory and scheme, got {sorted(kinds)}")
    trajectory_name, scheme_name, _ = next(iter(kinds))
    sims = {json.dumps(json.loads((d / "config.json").read_text())["sim"], sort_keys=True) for d, _ in done}
    if len(sims) != 1:
        raise NotComparable("expected runs of one configuration (period, model, noise …), got several")
    sim = SimConfig.from_dict(json.loads(next(iter(sims))))
    p50 = statistics.median(s["latency_us"]["sample_to_applied"]["p50"] for _, s in done) * 1e-6
    delay = min(round(p50 / sim.physics_substep), sim.substeps_per_tick - 1) * sim.physics_substep
    lockstep_sim = SimConfig.from_dict({**sim.to_dict(), "compute_delay": delay})
    run = run_scheme(load_trajectory(trajectory_name), Scheme.parse(scheme_name), lockstep_sim)
    lockstep = tracking_accuracy(run)["max_pos_error"]
    realtime = [statistics.median(s["max_pos_error"][j] for _, s in done) for j in range(6)]
    count = 2 * math.pi / 2**sim.encoder_bits if sim.encoder_bits else 0.0
    joints = []
    for r, s in zip(realtime, lockstep, strict=True):
        small = r <= COUNTS * count and s <= COUNTS * count
        ratio = r / s if s else math.inf
        joints.append(
            {
                "realtime": r,
                "lockstep": s,
                "ratio": ratio,
                "small": small,
                "predicted": small or 1 / RATIO <= ratio <= RATIO,
            }
        )
    return {
        "trajectory": trajectory_name,
        "scheme": scheme_name,
        "period_ms": sim.period * 1e3,
        "runs": len(done),
        "p50_us": p50 * 1e6,
        "compute_delay_ms": delay * 1e3,
        "joints": joints,
        "predicted": all(j["predicted"] for j in joints),
    }


def format_prediction(pred: dict) -> str:
    """`prediction` as the table this script prints."""
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        f"{pred['scheme']} on {pred['trajectory']}, T = {pred['period_ms']:g} ms; "
        f"{pred['runs']} realtime runs (median); realtime p50 sample → applied {pred['p50_us']:.0f} µs "
        f"→ lockstep compute_delay {pred['compute_delay_ms']:g} ms; {when}",
        "| joint | realtime max error (rad) | lockstep max error (rad) | realtime / lockstep | predicted |",
        "| ---: | ---: | ---: | ---: | --- |",
    ]
    for j, row in enumerate(pred["joints"], 1):
        verdict = "yes (both ≤ 2 counts)" if row["small"] else ("yes" if row["predicted"] else "no")
        lines.append(
            f"| {j} | {row['realtime']:.3e} | {row['lockstep']:.3e} | {row['ratio']:.2f} | {verdict} |"
        )
    lines.append(
        f"\nthe lockstep run predicts the realtime one on every joint: {'yes' if pred['predicted'] else 'no'}"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dirs", nargs="+", type=Path, help="realtime run directories (one scheme each)")
    args = p.parse_args(argv)
    try:
        pred = prediction(args.run_dirs)
    except NotComparable as e:
        print(e, file=sys.stderr)
        return 2
    print(format_prediction(pred))
    return 0


if __name__ == "__main__":
    sys.exit(main())
