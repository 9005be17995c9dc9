"""The run's steps, driven through a SupervisorNode's pump (the module docstring of
supervisor.node tells the order): bring-up (every node up, a full mesh, the clocks measured)
and one scheme (configure, segments, activate, watch, deactivate and telemetry)."""

from __future__ import annotations

import sys
import time
from typing import TYPE_CHECKING

from bus.model.config import Scheme
from bus.wire.messages import encode_segment
from supervisor import safe_stop as stops
from supervisor.failures import SafetyStop
from supervisor.trajectory import Trajectory

if TYPE_CHECKING:
    from supervisor.node import SupervisorNode

__all__ = ["run_scheme", "wait_ready"]


def wait_ready(sup: SupervisorNode, timeout: float) -> None:
    """Wait until every node is up with direct links to every other (each STATUS's peer count,
    and this transport's, ≥ the number of nodes); then measure the clocks."""
    n_peers = len(sup.nodes)  # every other node and this one: a full mesh of direct links

    def meshed() -> bool:
        if not all(n in sup.status for n in sup.nodes):
            return False
        counts = [sup.status[n].peers for n in sup.nodes] + [sup.transport.peer_count()]
        return all(c is None or c >= n_peers for c in counts)

    sup.pump(meshed, timeout, "all nodes to come up with direct links to each other")
    sup.measure_clocks()


def run_scheme(sup: SupervisorNode, trajectory: Trajectory, scheme: Scheme, run_index: int) -> str:
    """One scheme, start to end; returns the telemetry label (its subfolder). An e-stop held
    from before it, or one that came while configuring, stops it before the plant moves."""
    label = f"{run_index:02d}-{scheme.name}"
    n_ticks = sup.sim.tick_count(trajectory.t_end)
    _stop_if_estopped(sup, label, "before configure")
    print(f"  {scheme.name}: configuring", file=sys.stderr, flush=True)
    if sup.live is not None:
        sup.live.start_scheme(scheme.name, label, n_ticks, scheme.uses_dynamics_server, trajectory.tables())
    _configure(sup, trajectory, scheme, run_index, label, n_ticks)
    _stop_if_estopped(sup, label, "configure")
    _watch(sup, scheme, run_index, label, n_ticks)
    sup.send("deactivate", run_index=run_index)
    sup.collect_telemetry(sup.nodes, run_index, label, 30.0, f"{scheme.name}: deactivate and telemetry")
    return label


def _configure(
    sup: SupervisorNode, trajectory: Trajectory, scheme: Scheme, run_index: int, label: str, n_ticks: int
) -> None:
    """CONFIGURE every node, send each joint its segments, ACTIVATE all but the plant."""
    counts = [len(segs) for segs in trajectory.segments]
    sup.send(
        "configure",
        run_index=run_index,
        label=label,
        scheme=scheme.name,
        n_ticks=n_ticks,
        q0=[float(x) for x in trajectory.q_start],
        segments=counts,
        clock=sup.runtime.clock,
    )
    sup.pump(sup.all_acked("configure", run_index), 30.0, f"{scheme.name}: configure")
    for j, segs in enumerate(trajectory.segments):
        for i, seg in enumerate(segs):
            sup.segment_pubs[j].put(encode_segment(seg, i, len(segs), time.monotonic_ns()))
    sup.pump(
        lambda: all(sup.status[f"joint{j + 1}"].segments == counts[j] for j in range(6)),
        10.0,
        f"{scheme.name}: trajectory segments to reach the joints",
    )
    # The plant is activated last (_watch): its first sample must find every joint already ACTIVE.
    others = [n for n in sup.nodes if n != "plant"]
    sup.send("activate", run_index=run_index, nodes=others)
    sup.pump(
        lambda: all(sup.acks.get(n) == ("activate", run_index) for n in others),
        30.0,
        f"{scheme.name}: activate",
    )


def _watch(sup: SupervisorNode, scheme: Scheme, run_index: int, label: str, n_ticks: int) -> None:
    """ACTIVATE the plant and watch until it is done (the strict watchdog, the scheme's process
    faults); on a SafetyStop, the safe stop (its record in stop_record), then the SafetyStop
    raised. `active_cpu_s`: this process's CPU s while the arm was active."""
    budget = 60.0 + n_ticks * sup.sim.period * (30.0 if sup.runtime.clock == "lockstep" else 3.0)

    def plant_done() -> bool:
        st = sup.status.get("plant")
        if sup.progress is not None:
            sup.progress(scheme.name, sup.plant_tick(), n_ticks)
        return st is not None and bool(st.done)

    sup.safety.watching = True
    sup.watchdog.arm()
    sup.faults.arm(sup.runtime.process_faults, scheme.name)
    cpu0 = time.process_time()
    try:
        sup.send("activate", run_index=run_index, nodes=["plant"])
        sup.pump(sup.all_acked("activate", run_index), 30.0, f"{scheme.name}: activate the plant")
        sup.pump(plant_done, budget, f"{scheme.name}: the plant to finish {n_ticks} ticks")
    except SafetyStop as stop:
        sup.safety.watching = False
        sup.active_cpu_s = time.process_time() - cpu0
        sup.stop_record = sup.safe_stop(stop, run_index, label)
        raise
    sup.safety.watching = False
    sup.active_cpu_s = time.process_time() - cpu0


def _stop_if_estopped(sup: SupervisorNode, label: str, phase: str) -> None:
    """An e-stop that came while the arm was not active: the scheme does not start (the plant
    is never activated, the arm never moved); raise it as this scheme's SafetyStop."""
    stop = sup.estop_request
    if stop is not None:
        sup.stop_record = stops.estopped_at_rest(sup, stop, label, phase)
        raise stop
