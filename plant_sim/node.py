"""The plant as a process: publishes encoder samples, takes amplifier commands, keeps the clock.

Inputs:  COMMAND on ddarm/wiring/command/{j} (joint j's torque for tick k, N·m)
Outputs: SAMPLE on ddarm/wiring/sample (six encoder counts, q_meas rad, v_meas rad/s; tick k)

The plant owns time. Two clocks, one code path into Plant.advance():

  lockstep  after publishing sample k the plant waits until the commands of tick k from all six
            joints are in, then integrates the period [kT, (k+1)T). Joint j's command takes
            effect at simulated time max(its sim_time, kT + compute_delay), rounded up to a
            physics substep; a later instant falls into a later period. Nothing depends on the
            wall clock, so the run is bit-for-bit the in-process reference's (same config).
  realtime  sample k is published when the wall clock reaches t0 + kT; a command is taken into
            its amplifier when it arrives ("applied"), i.e. at the substep of its arrival after
            the published sample; the period's physics is integrated just before sample k+1.
            A late command is simply late (zero-order hold), counted if past apply_deadline.
            Waking late for a sample is a host overrun, counted apart; deadlines run from the
            sample actually published.

Telemetry (per tick, saved at deactivate): true q, v; q_meas; the command of tick k and its
arrival, latency, apply substep and flags; publish time; overruns.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from bus.config import RuntimeConfig, SimConfig
from bus.messages import (
    FLAG_FALLBACK,
    FLAG_SATURATED,
    Command,
    KeySpace,
    Message,
    encode_sample,
    hop_latency_ns,
)
from bus.node import Recorder, RoleNode, State
from bus.transport import Transport
from plant_sim.plant import Plant

PLANT_FIELDS: dict[str, tuple[int, ...]] = {
    "q": (6,),
    "v": (6,),
    "q_meas": (6,),
    "v_meas": (6,),
    "tau": (6,),
    "fallback": (6,),
    "saturated": (6,),
    "late": (6,),
    "apply_substep": (6,),
    "publish_ns": (),
    "wake_late_ns": (),
    "overrun": (),
    "cmd_recv_ns": (6,),
    "cmd_latency_ns": (6,),
    "applied_ns": (6,),
}


class PlantNode(RoleNode):
    """The MuJoCo arm behind the bus. See the module docstring for the two clocks."""

    spin_below = 0.0002  # the plant owns the clock: spin the last 200 µs before a sample

    def __init__(
        self,
        transport: Transport,
        sim: SimConfig,
        runtime: RuntimeConfig,
        telemetry_dir: str | Path,
        keys: KeySpace | None = None,
    ):
        super().__init__("plant", transport, sim, runtime, telemetry_dir, keys)
        self.plant = Plant(sim)
        self.n_sub = sim.substeps_per_tick
        self.h_ns = round(sim.physics_substep * 1e9)
        self.sample_pub = transport.publisher(self.keys.sample)
        self.listen(self.keys.command_all)  # one subscription (one callback thread), not six
        self.k = 0
        self.n_ticks = 0
        self.done = False
        self.rec: Recorder | None = None
        self.counters.update(commands=0, stale_commands=0, late_commands=0, overruns=0)

    # -- lifecycle -----------------------------------------------------------------------------

    def on_configure(self, body: dict[str, Any]) -> None:
        self.run_label = str(body["label"])
        self.n_ticks = int(body["n_ticks"])
        self.plant.reset(np.asarray(body["q0"], dtype=float))
        self.rec = Recorder(self.n_ticks, PLANT_FIELDS)
        self.pending: list[list[tuple[int, float]]] = [[] for _ in range(6)]  # (absolute substep, τ)
        self.got = np.zeros(6, dtype=bool)
        self.newest_cmd_tick = np.full(6, -1)
        self.k = 0
        self.done = False
        for c in ("commands", "stale_commands", "late_commands", "overruns"):
            self.counters[c] = 0

    def on_activate(self, body: dict[str, Any]) -> None:
        if self.runtime.clock == "lockstep":
            self._publish_sample()
        else:
            self.t0_ns = time.monotonic_ns() + 20_000_000  # first sample 20 ms from now
            self.period_ns = round(self.sim.period * 1e9)

    def on_deactivate(self, body: dict[str, Any]) -> None:
        if self.rec is not None:
            self.rec.save(
                self.telemetry_dir / self.run_label / "plant.npz", ticks=self.k, **self.activity_meta()
            )
        self.end_of_activity()

    def status_extra(self) -> dict[str, Any]:
        return {"tick": self.k, "n_ticks": self.n_ticks, "done": self.done}

    # -- the tick ------------------------------------------------------------------------------

    def _publish_sample(self) -> None:
        k, rec = self.k, self.rec
        assert rec is not None
        s = self.plant.sample()
        rec["q"][k], rec["v"][k], rec["q_meas"][k] = s.q, s.v, s.q_meas
        if s.v_meas is not None:
            rec["v_meas"][k] = s.v_meas
        sample_time = k * self.sim.period
        sim_time = sample_time + self.runtime.latency("sample")
        v_meas = s.v_meas if s.v_meas is not None else np.full(6, math.nan)
        now = time.monotonic_ns()
        self.sample_pub.put(encode_sample(k, sample_time, sim_time, now, s.counts, s.q_meas, v_meas))
        rec["publish_ns"][k] = now
        self.got[:] = False
        self.wait_started = time.monotonic()

    def _advance(self) -> None:
        """Integrate period k with the pending amplifier events; publish sample k+1 or finish."""
        start, end = self.k * self.n_sub, (self.k + 1) * self.n_sub
        events: list[list[tuple[int, float]]] = []
        for j in range(6):
            now_ev = [(max(0, s - start), tau) for s, tau in self.pending[j] if s < end]
            self.pending[j] = [(s, tau) for s, tau in self.pending[j] if s >= end]
            events.append(now_ev)
        self.plant.advance(events)
        self.k += 1
        if self.k >= self.n_ticks:
            self.done = True
            self.publish_status(**self.status_extra())
        elif self.runtime.clock == "lockstep":
            self._publish_sample()

    def on_message(self, key: str, msg: Message, recv_ns: int) -> None:
        if not isinstance(msg, Command) or self.state != State.ACTIVE or self.done or self.rec is None:
            return
        j, kc = msg.header.joint, msg.header.k
        if kc <= self.newest_cmd_tick[j] or kc > self.k:
            self.counters["stale_commands"] += 1
            return
        self.newest_cmd_tick[j] = kc
        self.counters["commands"] += 1
        rec = self.rec
        tau = self.plant.clamp_one(j, msg.tau)
        rec["tau"][kc, j] = tau
        rec["fallback"][kc, j] = 1.0 if msg.flags & FLAG_FALLBACK else 0.0
        rec["saturated"][kc, j] = 1.0 if msg.flags & FLAG_SATURATED else 0.0
        rec["cmd_recv_ns"][kc, j] = recv_ns
        rec["cmd_latency_ns"][kc, j] = hop_latency_ns(recv_ns, msg.header.send_ns)
        if self.runtime.clock == "lockstep":
            t_apply = max(msg.header.sim_time, msg.header.sample_time + self.sim.compute_delay)
            substep = math.ceil(t_apply / self.sim.physics_substep - 1e-9)
            late = t_apply - msg.header.sample_time > self.runtime.apply_deadline + 1e-12
        else:
            offset_ns = recv_ns - int(rec["publish_ns"][self.k])
            substep = self.k * self.n_sub + max(0, math.ceil(offset_ns / self.h_ns))
            late = (recv_ns - int(rec["publish_ns"][kc])) > self.runtime.apply_deadline * 1e9
        rec["apply_substep"][kc, j] = substep - kc * self.n_sub
        rec["applied_ns"][kc, j] = time.monotonic_ns() if self.runtime.clock == "realtime" else recv_ns
        rec["late"][kc, j] = 1.0 if late else 0.0
        if late:
            self.counters["late_commands"] += 1
        self.pending[j].append((substep, tau))
        if kc == self.k:
            self.got[j] = True
            if self.runtime.clock == "lockstep" and self.got.all():
                self._advance()

    def next_timeout(self) -> float:
        if self.state != State.ACTIVE or self.done:
            return 0.05
        if self.runtime.clock == "lockstep":
            return max(1e-6, self.wait_started + self.runtime.lockstep_timeout - time.monotonic())
        published = self.rec is not None and self.rec["publish_ns"][self.k] >= 0
        due = self.t0_ns + (self.k + 1 if published else self.k) * self.period_ns
        return (due - time.monotonic_ns()) / 1e9

    def on_timeout(self) -> None:
        if self.state != State.ACTIVE or self.done or self.rec is None:
            return
        if self.runtime.clock == "lockstep":
            missing = [f"joint{j + 1}" for j in range(6) if not self.got[j]]
            self.fail(
                f"lockstep: no command of tick {self.k} from {', '.join(missing)} within "
                f"{self.runtime.lockstep_timeout:g} s"
            )
            return
        now = time.monotonic_ns()
        if self.rec["publish_ns"][self.k] >= 0:  # sample k is out: integrate period k first
            self._advance()
            if self.done:
                return
        due = self.t0_ns + self.k * self.period_ns
        late_ns = now - due
        self.rec["wake_late_ns"][self.k] = late_ns
        if late_ns > self.runtime.overrun_threshold * self.period_ns:
            self.counters["overruns"] += 1
            self.rec["overrun"][self.k] = 1.0
        self._publish_sample()
