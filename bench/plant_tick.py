"""Benchmark: the CPU of the plant's tick in its own code, back to back and as in the loop.

The plant's realtime tick is one timer wake-up (integrate the period just ended with the
amplifier events the commands made, read the sensors, record, SAMPLE out) and six COMMAND
handlers (each: the header checked, τ into its amplifier, the input recorded). This drives a
real PlantNode (CT3's defaults, realtime clock, MuJoCo's physics) through `on_timeout` and
`Node.handle` on an in-process bus — no other process, no syscall of a link — and measures
the thread CPU (time.thread_time_ns) of the tick's wake-up and its six handlers:

* back to back: tick after tick, caches warm;
* as in the loop: a sleep before the wake-up (T less the commands' wait) and of 0.1 ms before
  each command, as the process waits on its inbox in a realtime run: on this VM a CPU that has
  halted comes back to cold caches, and the same code costs several times its warm CPU.

The wake-up is also shown apart, and MuJoCo's own `mj_step` calls of the period (the same
substeps, the same way) as the physics floor. The warm start is skipped (the bench names the
start tick), so every tick is a trajectory tick. Each figure is the median of --rounds rounds
of --ticks ticks; figures are of this machine on this day (the date is printed).

Usage: .venv/bin/python bench/plant_tick.py [--period 2ms] [--ticks 1000] [--rounds 3]
"""

from __future__ import annotations

import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import deploy  # noqa: E402, F401  (one BLAS thread per process, before numpy loads)

# isort: split
import mujoco  # noqa: E402

from bench.joint_tick import tick_bench_cli  # noqa: E402
from bus.model.config import RuntimeConfig, SimConfig  # noqa: E402
from bus.transports.inproc import InProcTransport  # noqa: E402
from bus.transports.transport import TransportConfig  # noqa: E402
from bus.wire import messages as m  # noqa: E402
from plant_sim.node import PlantNode  # noqa: E402

COMMAND_GAP_S = 0.0001  # between two commands' arrivals in the loop (six within ~0.6 ms)


def active_plant(period: float, n_ticks: int, hub: str = "bench-plant-tick") -> PlantNode:
    """The plant on an inproc bus (`hub`), configured and active for n_ticks rows at rest at
    0 rad, realtime clock, past its warm start (row 0 is wire tick 0, due now)."""
    transport = InProcTransport(TransportConfig(backend="inproc", hub=hub))
    node = PlantNode(transport, SimConfig(period=period), RuntimeConfig(clock="realtime"))
    control = {"label": "00-CT3", "scheme": "CT3", "n_ticks": n_ticks, "q0": [0.0] * 6, "segments": [1] * 6}
    node.handle("c", m.encode_json(m.MessageType.CONTROL, {"command": "configure", **control}, 0), 0)
    node.handle("c", m.encode_json(m.MessageType.CONTROL, {"command": "activate"}, 0), 0)
    node.warming = False  # (the warm start names wire tick 0 as row 0: bench-only shortcut)
    node.t0_ns = time.monotonic_ns()
    return node


def commands(node: PlantNode, k: int, period: float) -> list[tuple[str, bytes]]:
    """Tick k's six COMMANDs: the arm's bias torque now (gravity's, Coriolis') and a small
    wave, a PD term holding it near 0 rad (it moves a little, never to a joint limit)."""
    d = node.plant.data
    tau = [
        float(d.qfrc_bias[j] - 50.0 * d.qpos[j] - 5.0 * d.qvel[j]) + 0.5 * math.sin(k / 40.0 + j)
        for j in range(6)
    ]
    return [
        (node.keys.command(j), m.encode_command(j, k, k * period, k * period + 3e-4, 0, tau[j], 0))
        for j in range(6)
    ]


def measure(period: float, ticks: int, rounds: int, gap: bool) -> tuple[float, float, float]:
    """Medians over `rounds` of the mean thread CPU (µs) of (a tick: its wake-up and six
    handlers; the wake-up alone; the period's mj_step calls alone, as the wake-up made them)."""
    n_ticks = (rounds + 1) * ticks + 2
    node = active_plant(period, n_ticks)
    plant = node.plant
    steps_ns = [0]
    step = mujoco.mj_step

    def timed_step(model: object, data: object, nstep: int = 1) -> None:
        t = time.thread_time_ns()
        step(model, data, nstep)
        steps_ns[0] += time.thread_time_ns() - t

    tick_means, wake_means, step_means = [], [], []
    before = period - 6 * COMMAND_GAP_S
    try:
        for r in range(rounds + 1):
            total = wake = 0
            steps_ns[0] = 0
            for k in range(r * ticks, (r + 1) * ticks):
                msgs = commands(node, k, period)
                if gap:
                    time.sleep(before)
                node.t0_ns = time.monotonic_ns() - k * node.period_ns  # on time (the bench's sleeps pace it)
                t0 = time.thread_time_ns()
                node.on_timeout()  # (k > 0: period k−1 integrated first) sample k out
                t1 = time.thread_time_ns()
                total += t1 - t0
                wake += t1 - t0
                for key, payload in msgs:
                    if gap:
                        time.sleep(COMMAND_GAP_S)
                    t2 = time.thread_time_ns()
                    node.handle(key, payload, time.monotonic_ns())
                    total += time.thread_time_ns() - t2
            if r:  # round 0 loads the code: not measured
                tick_means.append(total / ticks / 1e3)
                wake_means.append(wake / ticks / 1e3)
                step_means.append(steps_ns[0] / ticks / 1e3)
            if r == 0:  # the physics floor, from round 1 on (plant_sim.plant calls mujoco.mj_step)
                mujoco.mj_step = timed_step
    finally:
        mujoco.mj_step = step  # (the module as it was, whatever happened)
    assert node.counters["commands"] == 6 * (rounds + 1) * ticks, node.counters
    assert node.stop is None and plant.k == (rounds + 1) * ticks - 1
    node.close()
    return statistics.median(tick_means), statistics.median(wake_means), statistics.median(step_means)


def main(argv: list[str] | None = None) -> int:
    args, period, when = tick_bench_cli(__doc__ or "", argv)
    print(f"the plant's tick (wake-up + six COMMAND handlers), thread CPU a tick; {when}; T = {args.period}")
    print("| how | tick (µs) | its wake-up (µs) | of it, mj_step (µs) |\n| --- | ---: | ---: | ---: |")
    for name, gap in (("back to back (warm)", False), ("as in the loop (sleeps between)", True)):
        tick, wake, steps = measure(period, args.ticks, args.rounds, gap)
        print(f"| {name} | {tick:.1f} | {wake:.1f} | {steps:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
