"""The same-host transport's other bounds, measured in bench/shortest_period.py's invocation beside
its runs, so that every figure the issue asks comes from one benchmark run:

* the dynamics server's budget: missed on ≤ 0.1 % of the ticks it computed, per group of runs
  (summary.json: counters.dynamics.budget_misses over computed, summed over the group);
* the dynamics server's tick in process (bench/dynamics_tick.py `measure`: six recorded states
  in, τ out, through its own code): the median of 3 rounds' p99 ≤ 10 µs;
* the lockstep run predicts the realtime one (bench/lockstep_predicts.py `prediction`, on each
  group's completed runs): lockstep/3 ≤ realtime ≤ 3 × lockstep max position error on every
  joint, or both within 2 encoder counts;
* lockstep over the same-host transport ≥ 2× faster than real time: CT3 on T1 (the first
  trajectory), every tick link on this host's queues, ≤ 1 ms of wall time a tick (its active
  phase's wall time over its ticks).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from bench import dynamics_tick, lockstep_predicts
from bus.model.config import RuntimeConfig, Scheme, SimConfig
from deploy.launch import LaunchFailed, run_distributed

BUDGET_SHARE = 0.001  # ≤ 0.1 % of ticks
DYNAMICS_P99_US = 10.0
LOCKSTEP_MS_A_TICK = 1.0


def budget(counters: list[dict[str, int]]) -> dict[str, Any]:
    """The dynamics server's budget over a group's runs (each run's dynamics counters): {misses,
    computed, share, met}."""
    misses = sum(c.get("budget_misses", 0) for c in counters)
    computed = sum(c.get("computed", 0) for c in counters)
    share = misses / computed if computed else float("nan")
    return {"misses": misses, "computed": computed, "share": share, "met": share <= BUDGET_SHARE}


def predicts(run_dirs: list[str]) -> dict[str, Any]:
    """lockstep_predicts.prediction of a group's runs, or {predicted: False, error} if none is
    comparable (no run completed)."""
    try:
        return lockstep_predicts.prediction([Path(d) for d in run_dirs])
    except lockstep_predicts.NotComparable as e:
        return {"predicted": False, "error": str(e)}


def ct3_run(trajectory: str, sim: SimConfig, runtime: RuntimeConfig, out: Path) -> tuple[Path, dict]:
    """One of the benchmarks' runs: CT3 on `trajectory` as nine processes, its run directory under
    `out`, quiet, no figures, its roles forked (--prefork: the time goes to ticks, not imports);
    (run directory, summary). Raises deploy.launch.LaunchFailed (shortest_period's runs too)."""
    return run_distributed(
        trajectory, [Scheme.parse("CT3")], sim, runtime, out_base=out, quiet=True, figures=False, prefork=True
    )


def lockstep_speed(trajectory: str, out: Path) -> dict[str, Any]:
    """CT3 on `trajectory` in lockstep, both tick links on this host's queues (forked roles, as
    the realtime runs): {ms_a_tick, ticks, outcome, met}; ms_a_tick NaN if it did not run."""
    runtime = RuntimeConfig(clock="lockstep", links={"fieldbus": "mq", "wiring": "mq"})
    try:
        _, summary = ct3_run(trajectory, SimConfig(), runtime, out)
    except LaunchFailed as e:
        return {"ms_a_tick": float("nan"), "outcome": f"failed: {e}", "met": False}
    ticks = int(summary["ticks"])
    ms = 1e3 * float(summary.get("active_wall_s") or float("nan")) / ticks
    return {"ms_a_tick": ms, "ticks": ticks, "outcome": summary["outcome"], "met": ms <= LOCKSTEP_MS_A_TICK}


def measure(results: list[dict], trajectory: str, out: Path) -> dict[str, Any]:
    """The bounds above for shortest_period's `results` (each group's `ours` with its run_dirs
    and dynamics counters): per group its budget and prediction (added to the group's result), and
    once the dynamics server's tick in process and lockstep's speed on `trajectory`."""
    for r in results:
        o = r["ours"]
        print(
            f"  {r['trajectory']}, {r['link']}, {r['period_ms']:g} ms: lockstep's prediction …",
            file=sys.stderr,
        )
        r["dynamics_budget"] = budget(o.get("dynamics_counters", []))
        r["lockstep_predicts"] = predicts(o.get("run_dirs", []))
    print("  the dynamics server's tick in process …", file=sys.stderr, flush=True)
    tick = dynamics_tick.measure()
    tick["met"] = tick["median_p99_us"] <= DYNAMICS_P99_US
    print(f"  lockstep over the queues, CT3 on {trajectory} …", file=sys.stderr, flush=True)
    return {
        "dynamics_tick": tick,
        "lockstep_speed": {"trajectory": trajectory, **lockstep_speed(trajectory, out)},
    }


def _ratios(pred: dict[str, Any]) -> str:
    if "joints" not in pred:
        return pred.get("error", "—")
    ratios = [j["ratio"] for j in pred["joints"]]
    return f"{min(ratios):.2f}–{max(ratios):.2f} ({pred['runs']} runs)"


def _met(ok: bool) -> str:
    return "met" if ok else "**not met**"


def format_bounds(results: list[dict], once: dict[str, Any]) -> str:
    """The bounds as a table: per group its dynamics budget and lockstep prediction, then the
    dynamics server's tick in process and lockstep's speed."""
    lines = [
        "| link | trajectory | T (ms) | dynamics budget missed (≤ 0.1 %) | lockstep predicts realtime: "
        "realtime / lockstep per joint (1/3–3, or both ≤ 2 counts) |",
        "| --- | --- | ---: | ---: | ---: |",
    ]
    for r in results:
        b, p = r["dynamics_budget"], r["lockstep_predicts"]
        lines.append(
            f"| {r['link']} | {r['trajectory']} | {r['period_ms']:g} | {b['misses']} of {b['computed']} "
            f"({100 * b['share']:.3f} %) {_met(b['met'])} | {_ratios(p)} {_met(p['predicted'])} |"
        )
    tick, speed = once["dynamics_tick"], once["lockstep_speed"]
    lines.append(
        f"\nthe dynamics server's tick in process (six recorded states in, τ out, {tick['calls']} calls "
        f"a round): median of {len(tick['rounds'])} p99s {tick['median_p99_us']:.1f} µs (≤ 10: "
        f"{_met(tick['met'])}), p50 {tick['rounds'][0][0]:.1f} µs; the same work bare p99 "
        f"{tick['bare_p99_us']:.1f} µs, a spin of the p50 alone {tick['floor_p99_us']:.1f} µs"
    )
    lines.append(
        f"lockstep over the queues, CT3 on {speed['trajectory']}: {speed['ms_a_tick']:.3f} ms of wall "
        f"time a tick (≤ 1 ms, 2× faster than real time at 2 ms: {_met(speed['met'])}; {speed['outcome']})"
    )
    return "\n".join(lines)
