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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dirs", nargs="+", type=Path, help="realtime run directories (one scheme each)")
    args = p.parse_args(argv)
    from deploy.reference import run_scheme
    from supervisor.evaluation import tracking_accuracy
    from supervisor.trajectory import load_trajectory

    summaries = [json.loads((d / "summary.json").read_text()) for d in args.run_dirs]
    summaries = [s for s in summaries if s.get("outcome") == "completed"]
    if not summaries:
        print("no completed run among those given", file=sys.stderr)
        return 2
    kinds = {(s["trajectory"], s["scheme"], s["clock"]) for s in summaries}
    if len(kinds) != 1 or next(iter(kinds))[2] != "realtime":
        print(f"expected realtime runs of one trajectory and scheme, got {sorted(kinds)}", file=sys.stderr)
        return 2
    trajectory_name, scheme_name, _ = next(iter(kinds))
    sims = {
        json.dumps(json.loads((d / "config.json").read_text())["sim"], sort_keys=True) for d in args.run_dirs
    }
    if len(sims) != 1:
        print("expected runs of one configuration (period, model, noise …), got several", file=sys.stderr)
        return 2
    sim = SimConfig.from_dict(json.loads(next(iter(sims))))
    p50 = statistics.median(s["latency_us"]["sample_to_applied"]["p50"] for s in summaries) * 1e-6
    delay = min(round(p50 / sim.physics_substep), sim.substeps_per_tick - 1) * sim.physics_substep
    lockstep_sim = SimConfig.from_dict({**sim.to_dict(), "compute_delay": delay})
    source = summaries[0]["trajectory"]
    run = run_scheme(load_trajectory(source), Scheme.parse(scheme_name), lockstep_sim)
    lockstep = tracking_accuracy(run)["max_pos_error"]
    realtime = [statistics.median(s["max_pos_error"][j] for s in summaries) for j in range(6)]
    count = 2 * math.pi / 2**sim.encoder_bits if sim.encoder_bits else 0.0
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(
        f"{scheme_name} on {trajectory_name}, T = {sim.period * 1e3:g} ms; {len(summaries)} realtime runs "
        f"(median); realtime p50 sample → applied {p50 * 1e6:.0f} µs → lockstep compute_delay "
        f"{delay * 1e3:g} ms; {when}"
    )
    print("| joint | realtime max error (rad) | lockstep max error (rad) | realtime / lockstep | predicted |")
    print("| ---: | ---: | ---: | ---: | --- |")
    all_ok = True
    for j in range(6):
        r, s = realtime[j], lockstep[j]
        small = r <= COUNTS * count and s <= COUNTS * count
        ok = small or (s / RATIO <= r <= RATIO * s)
        all_ok &= ok
        verdict = "yes (both ≤ 2 counts)" if small else ("yes" if ok else "no")
        print(f"| {j + 1} | {r:.3e} | {s:.3e} | {r / s if s else math.inf:.2f} | {verdict} |")
    print(f"\nthe lockstep run predicts the realtime one on every joint: {'yes' if all_ok else 'no'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
