"""A distributed run's supervision: the schemes in turn on a SupervisorNode, then the run directory.

`SupervisorSession(node, ...).run()` waits for every node, writes roles.json (each role's own
pid and host: what `ddarm deploy down` stops), runs each scheme (`SupervisorNode.run_scheme`),
and on a scheme's safe stop records it and decides whether the schemes after it may still start
from rest (`ends_the_run`). Each scheme that ran is assembled from its telemetry and scored
(supervisor.telemetry, supervisor.evaluation); at the end it tells every node to SHUT DOWN and
writes the run directory (summary.json, latency_histograms.json, the time series, figures/
unless figures=False). The outcome is "completed", "safe_stop" (at least one scheme was stopped
safely: summary.json says why) or "run_failed" (a RunFailed before any results: nothing is
written but what the schemes already left). The process shell (deploy.roles) maps it to the exit
code and owns the transport, the signals and the progress lines.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import sys
from pathlib import Path
from typing import Any, Literal

import numpy as np

from bus.model.config import RuntimeConfig, Scheme, SimConfig
from supervisor.evaluation import SchemeRun, tracking_accuracy
from supervisor.node import RunFailed, SafetyStop, SupervisorNode
from supervisor.rundir import provenance, write_json, write_run_directory
from supervisor.telemetry import assemble, histogram, percentiles_us
from supervisor.trajectory import Trajectory

#: how a session ended: every scheme done, at least one stopped safely, or the run failed
Outcome = Literal["completed", "safe_stop", "run_failed"]


def _say(line: str) -> None:
    """One line of the supervisor's log (its stderr, which the launcher relays)."""
    print(line, file=sys.stderr, flush=True)


@dataclasses.dataclass
class SchemeRecords:
    """What the schemes left, in their order: the scored runs and their summary entries, the
    hop-latency histograms (per scheme) and samples (per hop, ns, for the run-wide percentiles),
    each safe stop, the schemes a stop left out and why, and why the rest are left out (None:
    the next scheme may start)."""

    runs: list[SchemeRun] = dataclasses.field(default_factory=list)
    entries: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    histograms: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    hops: dict[str, list[np.ndarray]] = dataclasses.field(default_factory=dict)
    stops: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    not_run: list[dict[str, str]] = dataclasses.field(default_factory=list)
    left_out: str | None = None


class SupervisorSession:
    """Runs `schemes` on `trajectory` through `node` and writes `run_dir` (see the module).

    placement: node → host name (clock offsets correct the hop latencies only between nodes on
    different hosts); transport_name: the summary's "transport". The node is shut down and
    closed on every way out but an unexpected exception (which propagates)."""

    def __init__(
        self,
        node: SupervisorNode,
        sim: SimConfig,
        runtime: RuntimeConfig,
        run_dir: Path,
        trajectory: Trajectory,
        schemes: list[Scheme],
        placement: dict[str, str] | None = None,
        figures: bool = True,
        transport_name: str = "",
    ) -> None:
        self.node = node
        self.sim = sim
        self.runtime = runtime
        self.run_dir = run_dir
        self.trajectory = trajectory
        self.schemes = schemes
        self.placement = placement or {}
        self.figures = figures
        self.transport_name = transport_name
        self.records = SchemeRecords()
        self.offsets: dict[str, int] = {}  # node → clock offset applied to its hops, ns

    def run(self) -> Outcome:
        """Every scheme in turn, then the run directory; the outcome (see the module)."""
        node = self.node
        try:
            self._begin()
            for i, scheme in enumerate(self.schemes):
                self._run_scheme(i, scheme)
        except RunFailed as e:
            _say(f"ddarm run failed: {e}")
            node.shutdown()
            node.close()
            return "run_failed"
        node.shutdown()
        self._write_results()
        node.close()
        return "safe_stop" if self.records.stops else "completed"

    def _report_steps(self) -> None:
        """Where the time went since the last report (slow hosts: the emulated vcan VM)."""
        steps = ", ".join(f"{what} {s:.1f} s" for what, s in self.node.step_seconds.items())
        _say(f"  steps so far: {steps}")
        self.node.step_seconds.clear()

    def _begin(self) -> None:
        """Wait for every node, write roles.json, choose the clock offsets to apply."""
        node = self.node
        node.wait_ready()
        self._report_steps()
        # each role's own pid and host, as it reports them (over ssh the launcher knows only its
        # ssh client's pid): what `ddarm deploy down` stops
        write_json(
            self.run_dir / "roles.json",
            {
                "supervisor": {"pid": os.getpid(), "host": socket.gethostname()},
                **{n: {"pid": st.pid, "host": st.host} for n, st in sorted(node.status.items())},
            },
        )
        # Clock offsets correct the hop latencies only between nodes on different hosts: on one
        # host CLOCK_MONOTONIC is shared, and an estimate (± half a round trip) would add noise.
        here = self.placement.get("supervisor")
        self.offsets = {
            n: off for n, (off, _) in node.clock_offsets.items() if self.placement.get(n, here) != here
        }

    def _run_scheme(self, i: int, scheme: Scheme) -> None:
        """Scheme i: run it (or say why it is not run), record a safe stop, score what it left."""
        records = self.records
        if records.left_out is not None:  # a stop that ends the run: the rest are not run, and say why
            records.not_run.append({"scheme": scheme.name, "reason": records.left_out})
            _say(f"  {scheme.name}: not run ({records.left_out})")
            return
        stop_record = None
        try:
            label = self.node.run_scheme(self.trajectory, scheme, i)
        except SafetyStop:
            stop_record = self._stopped(scheme)
            if self._unscored(scheme, stop_record):
                return
            label = stop_record["label"]
        self._score(scheme, label, stop_record)
        self._report_steps()
        if stop_record is not None:
            _say(f"safe stop: {stop_record['reason']}")
            records.left_out = ends_the_run(stop_record, self.node.lost)
            if records.left_out is None and i + 1 < len(self.schemes):
                _say("  the next scheme starts from rest")

    def _stopped(self, scheme: Scheme) -> dict[str, Any]:
        """The node's record of the safe stop that ended `scheme`, taken from it and kept."""
        stop_record = self.node.stop_record
        assert stop_record is not None
        stop_record["scheme"] = scheme.name
        self.records.stops.append(stop_record)
        self.node.stop_record = None
        return stop_record

    def _unscored(self, scheme: Scheme, stop: dict[str, Any]) -> bool:
        """A stop that left nothing to score (the plant lost, or an e-stop before the arm moved):
        its entry, its lines, and the rest of the run left out. False: the scheme is scored."""
        records = self.records
        if stop.get("plant_lost"):  # no record of the arm: nothing to score
            records.entries.append(
                {
                    "scheme": scheme.name,
                    "ticks": 0,
                    "deadline_misses": {"total": 0},
                    "outcome": "safe_stop",
                    "safe_stop": stop,
                    "not_scored": stop["plant"]["note"],
                }
            )
            _say(f"  {scheme.name}: SAFE STOP: {stop['reason']}")
            _say(f"safe stop: {stop['plant']['note']}")
            records.left_out = f"the plant is gone: {stop['reason']}"
            return True
        if "phase" in stop:  # e-stopped before the arm moved: nothing to score
            records.entries.append(
                {"scheme": scheme.name, "ticks": 0, "deadline_misses": {"total": 0}, "outcome": "safe_stop"}
            )
            _say(f"  {scheme.name}: SAFE STOP before the arm moved")
            _say(f"safe stop: {stop['reason']}")
            records.left_out = f"the run was e-stopped: {stop['reason']}"
            return True
        return False

    def _score(self, scheme: Scheme, label: str, stop: dict[str, Any] | None) -> None:
        """Assemble the scheme's run from its telemetry (up to the stop's first tick after a safe
        stop, files allowed missing), score it, keep its entry, run and hop latencies."""
        node, records = self.node, self.records
        run, stats, hops = assemble(
            self.run_dir / "telemetry" / label,
            scheme,
            self.trajectory,
            self.sim,
            self.runtime,
            self.offsets,
            allow_missing=stop is not None,
            until_tick=None if stop is None else stop["plant"].get("started_tick"),
        )
        stats["outcome"] = "safe_stop" if stop is not None else "completed"
        stats["cpu_s"]["supervisor"] = round(node.active_cpu_s, 4)  # the ninth process
        stats["counters"]["supervisor"] = {k: v for k, v in node.counters.items() if v}
        plant_status = node.status.get("plant")
        warm = plant_status.warm_start if plant_status is not None else None
        if warm is not None:  # realtime: how long the loop ran, arm held, before the trajectory's t = 0
            stats["warm_start"] = warm.to_json()
        stats["heartbeats"] = node.heartbeat_report()
        if stop is not None:
            stats["safe_stop"] = stop
        records.runs.append(run)
        records.entries.append({**tracking_accuracy(run), **stats})
        records.histograms[scheme.name] = {h: histogram(v) for h, v in hops.items()}
        for h, v in hops.items():
            records.hops.setdefault(h, []).append(v.ravel())
        warmed = f" after a {warm.seconds:g} s warm start ({warm.ended_by})" if warm is not None else ""
        _say(
            f"  {scheme.name}: {'SAFE STOP' if stop else 'done'}, {stats['ticks']} ticks, "
            f"{stats['deadline_misses']['total']} deadline misses{warmed}"
        )

    def summary(self) -> dict[str, Any]:
        """summary.json of the schemes run so far: the entries, the run-wide latency, the time
        base, the outcome with every safe stop, the schemes not run, the faults injected."""
        node, records, runtime = self.node, self.records, self.runtime
        merged = {h: percentiles_us(np.concatenate(v)) for h, v in records.hops.items()}
        summary = distributed_summary(
            self.trajectory.name, records.entries, runtime, self.transport_name, merged
        )
        summary["time_base"] = {
            "clock": "CLOCK_MONOTONIC of the supervisor's host; other hosts' offsets by round trip "
            "(smallest of 8), applied only between nodes on different hosts",
            "offsets_us": {
                n: {"offset": round(o / 1e3, 1), "rtt": round(r / 1e3, 1), "applied": n in self.offsets}
                for n, (o, r) in sorted(node.clock_offsets.items())
            },
        }
        summary["outcome"] = "safe_stop" if records.stops else "completed"
        if records.stops:
            summary["safe_stop"] = records.stops[0]
            if len(records.stops) > 1:
                summary["safe_stops"] = records.stops
        if records.not_run:
            summary["not_run"] = records.not_run
        elif node.estop_request is not None:  # came as the last scheme ended: the arm was at rest
            summary["estop_after_completion"] = node.estop_request.record()
        faults = stats_faults(self.run_dir / "telemetry")
        if runtime.faults or runtime.dynamics_slow or faults:
            summary["faults"] = {"config": runtime.faults, "seed": runtime.fault_seed, "injected": faults}
        return summary

    def _write_results(self) -> None:
        """The run directory: latency_histograms.json, then summary.json, provenance, the runs."""
        summary = self.summary()
        write_json(self.run_dir / "latency_histograms.json", self.records.histograms)
        sim, trajectory = self.sim, self.trajectory
        write_run_directory(
            self.run_dir,
            summary,
            provenance(
                {"sim": sim.to_dict(), "runtime": self.runtime.to_dict()},
                {
                    "trajectory": {"name": trajectory.name, "source": trajectory.source},
                    "schemes": [s.name for s in self.schemes],
                    "seeds": {"mismatch_seed": sim.mismatch_seed, "noise_seed": sim.noise_seed},
                },
            ),
            self.records.runs,
            {"kind": "distributed"},
            figures=self.figures,
        )


def ends_the_run(stop: dict[str, Any], lost: set[str]) -> str | None:
    """Why a scheme's safe stop leaves the schemes after it out, or None when the next can start
    from rest: a fault a node reported (a tracking error, misses in a row) leaves every node
    alive and the next configure releases the brakes; an operator's e-stop, a lost node or one
    in ERROR ends the run."""
    if stop.get("kind") == "fault" and not lost:
        return None
    if stop.get("kind") == "estop":
        return f"the run was e-stopped: {stop['reason']}"
    return f"{stop.get('scheme', 'a scheme')} stopped and its cause stays: {stop['reason']}"


def stats_faults(telemetry: Path) -> dict[str, dict[str, int]]:
    """What each node's fault layer injected (meta_fault_<link>_<counter>), summed over the run."""
    out: dict[str, dict[str, int]] = {}
    for path in sorted(telemetry.glob("*/*.npz")):
        with np.load(path) as f:
            for key in f.files:
                if key.startswith("meta_fault_"):
                    link, counter = key[len("meta_fault_") :].split("_", 1)
                    slot = out.setdefault(f"{path.stem}.{link}", {})
                    slot[counter] = int(f[key])  # cumulative per process: the last run's value
    return out


def link_kinds(links: dict[str, str]) -> dict[str, str]:
    """What each tick link rides, by name ("fieldbus", "wiring"): "mq" for a run's same-host
    queues (mq:NAMESPACE), "zenoh", or the CAN link as given (can:INTERFACE:CHANNEL…)."""
    return {name: spec.split(":", 1)[0] if spec.startswith("mq") else spec for name, spec in links.items()}


def distributed_summary(
    trajectory: str,
    entries: list[dict[str, Any]],
    runtime: RuntimeConfig,
    transport_name: str,
    latency_us: dict[str, Any],
) -> dict[str, Any]:
    """summary.json of a distributed run: per scheme, plus run-wide ticks, misses and latency."""
    summary: dict[str, Any] = {
        "kind": "distributed",
        "clock": runtime.clock,
        "transport": transport_name,
        "links": {**link_kinds(runtime.links), "control plane": "zenoh"},
        "trajectory": trajectory,
        "schemes": entries,
        "ticks": sum(e["ticks"] for e in entries),
        "deadline_misses": sum(e["deadline_misses"]["total"] for e in entries),
        "latency_us": latency_us,
    }
    if len(entries) == 1:
        summary.update({k: v for k, v in entries[0].items() if k not in ("trajectory", "deadline_misses")})
        summary["deadline_misses_by_kind"] = entries[0]["deadline_misses"]
    return summary
