"""The live view (`ddarm run --live`): a Foxglove WebSocket server in the supervisor's process.

The plant and the dynamics server put one LIVE message every N-th tick (N = round(1 / (50 Hz ·
T)), bus.model.config.LiveConfig) on `live/{node}` (bus.wire.messages), each joint one every 10·N-th (its
sample and torque hops, and v̂ where no dynamics server computes); the supervisor hands each to
`LiveView.on_live` as it arrives, adds what it knows itself (each joint's q_d from the run's
trajectory, each node's health, the safe stop) from `poll`, and the server sends every channel
to the Foxglove clients subscribed to it (none subscribed: nothing is encoded nor sent). A
joint's channel at tick k is made of the plant's LIVE of k (the encoder reading q it sent, the
τ it took with its flags, the joint's fallbacks so far), the dynamics server's (v̂) and q_d(t)
of the trajectory: the same values the joint had, without six more streams. Channels (JSON with a JSON
schema, except the two foxglove ones; k the trajectory's tick, t its time (k − settle)·T in s):

    /joints             ddarm.Joints: k, t, and six of each (index j: joint j+1): q (the encoder
                        reading), q_d, error = q_d − q (rad), v_hat (rad/s; IJC: the joint's
                        newest, ≤ 10 N ticks old), tau (N·m, the command taken), saturated,
                        fallback, deadline_misses (fallbacks so far); one message, not six
    /plant              ddarm.Plant: k, t, the true q (rad) and v (rad/s) at sample k, tau taken
                        for tick k (N·m; null: not in yet), braked (6), stopping, done,
                        late_commands, watchdog_trips
    /latency            ddarm.Latency: k, t, per joint the four hops' latency, µs (sample: plant →
                        joint, state: joint → dynamics, torque: dynamics → joint, command: joint
                        → plant; null where there is none, as IJC's state and torque; sample and
                        torque: the joint's newest, ≤ 10 N ticks old)
    /deadline_misses    ddarm.DeadlineMisses: k, t, joint_fallbacks (6), late_at_plant,
                        dynamics_budget, total = fallbacks + late at the plant (so far)
    /run                ddarm.Run (10 Hz): scheme, label, k, n_ticks, t, clock, period_s, every (N)
    /health             ddarm.Health (10 Hz): per node its state, ms since its last STATUS, lost,
                        error; whether the arm is watched (active)
    /safe_stop          ddarm.SafeStop (10 Hz): state (idle, active, stopping, stopped), reason,
                        started_tick, complete_tick, braked (6), duration_s
    /arm/transforms     foxglove.FrameTransforms: world → link1 → … → link6 at the plant's q
    /arm/scene          foxglove.SceneUpdate: each link's shapes from the MJCF, in its own frame
                        (frame-locked; a braked link red), every 1 s and when a brake engages

/joints, /latency and /deadline_misses are per tick k: sent once the plant's and
(CT, RCT) the dynamics server's LIVE of k are in (or, partial, once a tick 2 N later arrives).
Every message carries the supervisor's wall-clock time of its
arrival as its log time (the ones made from one LIVE share it: /plant and /arm/transforms).

This module is the process shell (the server, its channels, what is waiting per tick, when to
send); what each record says is built by supervisor.live_records, pure functions of what came in.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from bus.model.arm import Link, arm_links
from bus.model.config import LiveConfig, SimConfig
from bus.model.segments import SegmentTable
from bus.wire.messages import LiveDynamicsMsg, LiveJointMsg, LiveMsg, LivePlantMsg
from supervisor.live_records import (
    HOPS,
    Tick,
    frame_transforms,
    health_record,
    joints_record,
    latency_record,
    link_offsets,
    misses_record,
    plant_record,
    safe_stop_record,
    scene_update,
    us,
)

HEALTH_PERIOD_S = 0.1  # /health and /safe_stop
SCENE_PERIOD_S = 1.0  # /arm/scene again (for clients that connected since)
#: Foxglove's WebSocket subprotocols this server speaks (foxglove-sdk 0.30: the v1 protocol of
#: serverInfo / advertise / subscribe and binary messageData frames, under these names)
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.sdk.v1.1")

_NUMBER = {"type": "number"}
_INT = {"type": "integer"}
_BOOL = {"type": "boolean"}
_STR = {"type": "string"}


def _six(item: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": item, "minItems": 6, "maxItems": 6}


def _nullable(item: dict[str, Any]) -> dict[str, Any]:
    return {"type": ["number", "null"]} if item is _NUMBER else {"anyOf": [item, {"type": "null"}]}


def _schema(title: str, description: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object", "properties": properties}


_TICK = {"k": _INT, "t": _NUMBER}

SCHEMAS: dict[str, dict[str, Any]] = {
    "joints": _schema(
        "ddarm.Joints",
        "The six joints' loops at tick k (index j: joint j+1): rad, rad/s, N·m",
        {
            **_TICK,
            "q": _six(_NUMBER),
            "q_d": _six(_nullable(_NUMBER)),
            "error": _six(_nullable(_NUMBER)),
            "v_hat": _six(_nullable(_NUMBER)),
            "tau": _six(_nullable(_NUMBER)),
            "saturated": _six(_BOOL),
            "fallback": _six(_BOOL),
            "deadline_misses": _six(_INT),
        },
    ),
    "plant": _schema(
        "ddarm.Plant",
        "The arm at sample k: true q (rad), v (rad/s), the torques taken (N·m), the brakes",
        {
            **_TICK,
            "q": _six(_NUMBER),
            "v": _six(_NUMBER),
            "tau": _six(_nullable(_NUMBER)),
            "braked": _six(_BOOL),
            "stopping": _BOOL,
            "done": _BOOL,
            "late_commands": _INT,
            "watchdog_trips": _INT,
        },
    ),
    "latency": _schema(
        "ddarm.Latency",
        "Each hop's latency at tick k, per joint, µs (null: none)",
        {**_TICK, **{f"{hop}_us": _six(_nullable(_NUMBER)) for hop in HOPS}},
    ),
    "misses": _schema(
        "ddarm.DeadlineMisses",
        "Deadline misses so far at tick k",
        {
            **_TICK,
            "joint_fallbacks": _six(_INT),
            "late_at_plant": _INT,
            "dynamics_budget": _INT,
            "total": _INT,
        },
    ),
    "run": _schema(
        "ddarm.Run",
        "The scheme running and the plant's progress",
        {
            "scheme": _STR,
            "label": _STR,
            **_TICK,
            "n_ticks": _INT,
            "clock": _STR,
            "period_s": _NUMBER,
            "every": _INT,
        },
    ),
    "health": _schema(
        "ddarm.Health",
        "Each node's health as the supervisor sees it (its heartbeats)",
        {
            "watching": _BOOL,
            "nodes": {
                "type": "object",
                "additionalProperties": {
                    "type": "object",
                    "properties": {"state": _STR, "age_ms": _NUMBER, "lost": _BOOL, "error": _STR},
                },
            },
        },
    ),
    "safe_stop": _schema(
        "ddarm.SafeStop",
        "The safe stop: idle, active (the arm is watched), stopping, stopped",
        {
            "state": _STR,
            "reason": _nullable(_STR),
            "started_tick": _nullable(_INT),
            "complete_tick": _nullable(_INT),
            "braked": _six(_BOOL),
            "duration_s": _nullable(_NUMBER),
        },
    ),
}

#: each JSON channel: topic → its schema's key in SCHEMAS
JSON_TOPICS: dict[str, str] = {
    "/joints": "joints",
    "/plant": "plant",
    "/latency": "latency",
    "/deadline_misses": "misses",
    "/run": "run",
    "/health": "health",
    "/safe_stop": "safe_stop",
}
TRANSFORMS_TOPIC = "/arm/transforms"
SCENE_TOPIC = "/arm/scene"


class LiveView:
    """The Foxglove server and its channels (module docstring). Thread-safe: `on_live` runs in
    the transport's callback threads, `start_scheme` and `poll` in the supervisor's loop, one at
    a time (the server's own threads send what is logged)."""

    def __init__(self, config: LiveConfig, sim: SimConfig, clock: str):
        import foxglove
        from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel

        self.config, self.sim, self.clock = config, sim, clock
        self.every = config.every(sim.period)
        self.context = foxglove.Context()  # ours alone: no other channel reaches this server
        self.server = foxglove.start_server(
            name="ddarm", host=config.host, port=config.port, context=self.context
        )
        self.channels = {
            topic: foxglove.Channel(topic, schema=SCHEMAS[kind], context=self.context)
            for topic, kind in JSON_TOPICS.items()
        }
        self.transforms = FrameTransformsChannel(TRANSFORMS_TOPIC, context=self.context)
        self.scene = SceneUpdateChannel(SCENE_TOPIC, context=self.context)
        self.links: tuple[Link, ...] = arm_links()
        self.offsets = link_offsets(self.links)  # each link's from its parent, for its transform
        self.scheme, self.label, self.n_ticks, self.uses_dynamics = "", "", 0, False
        self.ticks: dict[int, Tick] = {}
        self.tables: list[SegmentTable] = []  # the trajectory's, per joint: q_d(t)
        self.run_k = 0  # the newest tick of the plant's LIVE (/run)
        self.joint_newest: list[LiveJointMsg | None] = [None] * 6  # each joint's newest LIVE
        self.braked: tuple[bool, ...] = (False,) * 6
        self.received = 0  # LIVE messages handed in
        self._health_due = 0.0
        self._scene_due = 0.0
        self._lock = threading.Lock()

    @property
    def url(self) -> str:
        """ws://HOST:PORT, where Foxglove connects ("Open connection" → Foxglove WebSocket)."""
        return f"ws://{self.config.host}:{self.server.port}"

    def close(self) -> None:
        """Stop the server (its clients are disconnected)."""
        self.server.stop()

    # -- from the supervisor -------------------------------------------------------------------

    def start_scheme(
        self, scheme: str, label: str, n_ticks: int, uses_dynamics: bool, tables: list[SegmentTable]
    ) -> None:
        """A scheme is configured: what /run says from now on, the trajectory's per-joint segment
        tables (q_d); the last scheme's ticks flushed."""
        with self._lock:
            self._flush(None)
            self.scheme, self.label, self.n_ticks, self.uses_dynamics = scheme, label, n_ticks, uses_dynamics
            self.tables, self.joint_newest, self.run_k = tables, [None] * 6, 0
            self.braked = (False,) * 6
            self._log("/run", self._run_record(0), time.time_ns())
            self._scene_due = 0.0

    def on_live(self, msg: LiveMsg) -> None:
        """One node's LIVE (decoded and checked: bus.wire.messages): its channels now, its share of
        its tick's /latency and /deadline_misses."""
        with self._lock:
            self._on_live(msg)

    def _on_live(self, msg: LiveMsg) -> None:
        self.received += 1
        if isinstance(msg, LiveJointMsg):  # not one of the tick's sources: its newest, for the hops
            self.joint_newest[msg.header.joint] = msg
            return
        now = time.time_ns()
        k = msg.header.k
        t = self.sim.tick_time(k)
        tick = self.ticks.get(k)
        if tick is None:
            tick = self.ticks[k] = Tick()
        tick.sources.add(msg.node)
        if isinstance(msg, LivePlantMsg):
            self._on_plant(msg, k, t, now)
            tick.plant = msg
            tick.hops["command"] = [us(ns) for ns in msg.command_latency_ns]
        elif isinstance(msg, LiveDynamicsMsg):
            tick.hops["state"] = [us(ns) for ns in msg.state_latency_ns]
            tick.dynamics_budget = msg.budget_misses
            tick.v_hat = msg.v_hat
        expected = 2 if self.uses_dynamics else 1
        if len(tick.sources) >= expected:
            self._send_tick(k, tick, now)
            del self.ticks[k]
        self._flush(k - 2 * self.every)

    def _on_plant(self, msg: LivePlantMsg, k: int, t: float, now: int) -> None:
        self._log_if_watched("/plant", lambda: plant_record(msg, k, t), now)
        self.run_k = k
        if msg.braked != self.braked:
            self.braked = msg.braked
            self._scene_due = 0.0  # redraw now: a braked link turns red
        if self.transforms.has_sinks():
            self.transforms.log(frame_transforms(self.links, self.offsets, msg.q, now), log_time=now)

    def next_due(self) -> float:
        """CLOCK_MONOTONIC s of poll's next update (/health, /safe_stop or the scene)."""
        return min(self._health_due, self._scene_due if self.scene.has_sinks() else math.inf)

    def poll(self, supervisor: Any) -> None:
        """From the supervisor's loop, as often as it likes: /health and /safe_stop every
        HEALTH_PERIOD_S, /arm/scene every SCENE_PERIOD_S (and at once after a brake engaged).
        `supervisor`: the SupervisorNode (its status, last_seen, lost, watching, stopping)."""
        with self._lock:
            self._poll(supervisor)

    def _poll(self, supervisor: Any) -> None:
        mono = time.monotonic()
        if mono >= self._health_due:
            self._health_due = mono + HEALTH_PERIOD_S
            now = time.time_ns()
            self._log("/health", health_record(supervisor, mono), now)
            self._log("/safe_stop", safe_stop_record(supervisor, self.braked), now)
            if self.scheme:  # (a scheme configured)
                self._log("/run", self._run_record(self.run_k), now)
        if mono >= self._scene_due and self.scene.has_sinks():
            self._scene_due = mono + SCENE_PERIOD_S
            self.scene.log(scene_update(self.links, self.braked), log_time=time.time_ns())

    # -- the records ---------------------------------------------------------------------------

    def _log(self, topic: str, record: dict[str, Any], now: int) -> None:
        channel = self.channels[topic]
        if channel.has_sinks():  # a client subscribed: encode it (else nothing to do)
            channel.log(json.dumps(record).encode(), log_time=now)

    def _log_if_watched(self, topic: str, record: Callable[[], dict[str, Any]], now: int) -> None:
        """_log, the record built only if a client subscribed to `topic` (most LIVE go unwatched)."""
        channel = self.channels[topic]
        if channel.has_sinks():
            channel.log(json.dumps(record()).encode(), log_time=now)

    def _run_record(self, k: int) -> dict[str, Any]:
        return {
            "scheme": self.scheme,
            "label": self.label,
            "k": k,
            "n_ticks": self.n_ticks,
            "t": self.sim.tick_time(k),
            "clock": self.clock,
            "period_s": self.sim.period,
            "every": self.every,
        }

    def _send_tick(self, k: int, tick: Tick, now: int) -> None:
        """Send tick k's /joints (once the plant's LIVE is in), /latency and /deadline_misses,
        its sample and torque hops each joint's newest."""
        t = self.sim.tick_time(k)
        for j, newest in enumerate(self.joint_newest):
            if newest is not None:
                tick.hops["sample"][j] = us(newest.sample_latency_ns)
                tick.hops["torque"][j] = us(newest.torque_latency_ns)
        if tick.plant is not None:
            self._log_if_watched(
                "/joints", lambda: joints_record(k, t, tick, self.tables, self.joint_newest), now
            )
        self._log_if_watched("/latency", lambda: latency_record(k, t, tick), now)
        self._log_if_watched("/deadline_misses", lambda: misses_record(k, t, tick), now)

    def _flush(self, before: int | None) -> None:
        """Send, partial, every tick below `before` (None: all) that is still waiting."""
        now = time.time_ns()
        for k in sorted(self.ticks):
            if before is not None and k >= before:
                break
            self._send_tick(k, self.ticks.pop(k), now)


def start_live_view(config: LiveConfig, sim: SimConfig, clock: str) -> LiveView | None:
    """The live view, listening (its URL printed for the log); None, saying why, if its server
    cannot start (the port taken, say): the run goes on without it."""
    try:
        view = LiveView(config, sim, clock)
    except Exception as e:  # the SDK raises its own error types for a bind failure
        print(
            f"supervisor: live view: cannot listen on {config.host}:{config.port}: {e}; running without it",
            file=sys.stderr,
            flush=True,
        )
        return None
    print(
        f"supervisor: live view on {view.url} (Foxglove: Open connection → Foxglove WebSocket), "
        f"every {view.every} ticks",
        file=sys.stderr,
        flush=True,
    )
    return view
