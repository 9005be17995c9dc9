"""The supervisor's safe stop, and the records of a stop for summary.json.

Safe stop = CONTROL safe_stop to the plant, which then ignores the joints, damps every axis and
engages the holding brakes (plant_sim.node); once its STATUS reports the stop complete, the live
nodes are deactivated (they send their telemetry). With the plant itself lost there is nothing
to command (a real arm's fail-safe brakes hold it): only the live nodes are deactivated.
"""

from __future__ import annotations

import sys
import time
from typing import TYPE_CHECKING, Any

from supervisor.failures import RunFailed, SafetyStop

if TYPE_CHECKING:
    from supervisor.node import SupervisorNode

__all__ = ["estopped_at_rest", "safe_stop"]

_PLANT_GONE = "the plant is gone: nothing left to command (a real arm's fail-safe brakes would hold it)"


def safe_stop(sup: SupervisorNode, stop: SafetyStop, run_index: int, label: str) -> dict[str, Any]:
    """Stop the arm at the plant, wait for its brakes (the pace of runtime.clock: lockstep
    free-runs the stop as fast as this host lets it, realtime on the wall clock), deactivate
    the live nodes; return the record of the stop (with stop_delivery_ms: detection → the
    plant's receipt, when the plant reports it)."""
    sup.safety.stopping, sup.safety.during_stop = True, []
    sup.faults.pending = []
    detected_ns = int(stop.detail.get("detected_ns", time.monotonic_ns()))
    print(f"supervisor: safe stop: {stop}", file=sys.stderr, flush=True)
    if "plant" in sup.lost:
        return _without_the_plant(sup, stop, run_index, label)
    sup.send("safe_stop", nodes=["plant"], reason=str(stop), detected_ns=detected_ns)

    def complete() -> bool:
        plant = sup.status.get("plant")
        return plant is not None and plant.safe_stop is not None and plant.safe_stop.complete_tick is not None

    try:
        pace = 30.0 if sup.runtime.clock == "lockstep" else 1.5
        sup.pump(complete, 5.0 + sup.sim.safety.stop_timeout * pace, "the plant to complete its safe stop")
        report = sup.status["plant"].safe_stop
        assert report is not None
        plant_stop = report.to_json()
        _deactivate_the_live(
            sup,
            run_index,
            label,
            "the live nodes to deactivate (and send their telemetry) after the safe stop",
        )
    finally:
        sup.safety.stopping = False
    sup.resume_stopped()
    record = {
        **stop.record(),
        "label": label,
        "plant": plant_stop,
        "during_stop": sup.safety.during_stop,
        "process_faults": sup.faults.done,
    }
    received = plant_stop.get("stop_received_ns")
    if received is not None:
        record["stop_delivery_ms"] = round((int(received) - detected_ns) / 1e6, 2)
    return record


def _without_the_plant(sup: SupervisorNode, stop: SafetyStop, run_index: int, label: str) -> dict[str, Any]:
    """The plant itself is gone (dead or silent): no stop to command, no record of the arm.
    The live nodes are deactivated (their telemetry comes in); the record says so."""
    try:
        _deactivate_the_live(sup, run_index, label, "the live nodes to deactivate")
    finally:
        sup.safety.stopping = False
    sup.resume_stopped()
    return {
        **stop.record(),
        "label": label,
        "plant": {"note": _PLANT_GONE},
        "plant_lost": True,
        "during_stop": sup.safety.during_stop,
        "process_faults": sup.faults.done,
    }


def _deactivate_the_live(sup: SupervisorNode, run_index: int, label: str, what: str) -> None:
    """Deactivate every node not lost and collect its telemetry (5 s); a node that cannot
    answer (hung) is noted in during_stop as no_deactivate, its telemetry missing."""
    alive = [n for n in sup.nodes if n not in sup.lost]
    sup.send("deactivate", run_index=run_index, nodes=alive)
    try:
        sup.collect_telemetry(alive, run_index, label, 5.0, what)
    except RunFailed:
        silent = [n for n in alive if not sup.deactivated([n], run_index, label)()]
        sup.safety.during_stop.append({"kind": "no_deactivate", "nodes": silent})


def estopped_at_rest(sup: SupervisorNode, stop: SafetyStop, label: str, phase: str) -> dict[str, Any]:
    """The record of an e-stop that came while the arm was not active: the scheme `label` does
    not start in `phase` (the plant is never activated, the arm never moved)."""
    return {
        **stop.record(),
        "label": label,
        "phase": phase,
        "plant": {"note": "never activated: the arm did not move"},
        "during_stop": [],
        "process_faults": sup.faults.done,
    }
