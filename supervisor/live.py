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
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from bus.model.arm import Link, arm_links, hinge_rotation
from bus.model.config import LiveConfig, SimConfig
from bus.model.segments import SegmentTable
from bus.wire.messages import LiveDynamics, LiveJoint, LiveMsg, LivePlant

HEALTH_PERIOD_S = 0.1  # /health and /safe_stop
SCENE_PERIOD_S = 1.0  # /arm/scene again (for clients that connected since)
HOPS = ("sample", "state", "torque", "command")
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


def _us(ns: int) -> float | None:
    """A hop latency in µs, None for none (−1: not in, −2: not measured)."""
    return ns / 1e3 if ns >= 0 else None


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


@dataclass
class _Tick:
    """What came in for one tick k of /latency and /deadline_misses."""

    sources: set[str] = field(default_factory=set)
    hops: dict[str, list[float | None]] = field(default_factory=lambda: {h: [None] * 6 for h in HOPS})
    dynamics_budget: int = 0
    plant: LivePlant | None = None  # its command hops, fallbacks and late commands
    v_hat: tuple[float, ...] | None = None  # the dynamics server's inputs of k


class LiveView:
    """The Foxglove server and its channels (module docstring). Thread-safe: `on_live` runs in
    the transport's callback threads, `start_scheme` and `poll` in the supervisor's loop, one at
    a time (the server's own threads send what is logged)."""

    def __init__(self, config: LiveConfig, sim: SimConfig, clock: str):
        import foxglove
        from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel
        from foxglove.messages import Vector3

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
        #: each link's fixed offset from its parent (the MJCF's), for its transform
        self.offsets = [
            Vector3(x=float(lk.pos[0]), y=float(lk.pos[1]), z=float(lk.pos[2])) for lk in self.links
        ]
        self.scheme, self.label, self.n_ticks, self.uses_dynamics = "", "", 0, False
        self.ticks: dict[int, _Tick] = {}
        self.tables: list[SegmentTable] = []  # the trajectory's, per joint: q_d(t)
        self.run_k = 0  # the newest tick of the plant's LIVE (/run)
        self.joint_newest: list[LiveJoint | None] = [None] * 6  # each joint's newest LIVE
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
        if isinstance(msg, LiveJoint):  # not one of the tick's sources: its newest, for the hops
            self.joint_newest[msg.header.joint] = msg
            return
        now = time.time_ns()
        k = msg.header.k
        t = self.sim.tick_time(k)
        tick = self.ticks.get(k)
        if tick is None:
            tick = self.ticks[k] = _Tick()
        tick.sources.add(msg.node)
        if isinstance(msg, LivePlant):
            self._on_plant(msg, k, t, now)
            tick.plant = msg
            tick.hops["command"] = [_us(ns) for ns in msg.command_latency_ns]
        elif isinstance(msg, LiveDynamics):
            tick.hops["state"] = [_us(ns) for ns in msg.state_latency_ns]
            tick.dynamics_budget = msg.budget_misses
            tick.v_hat = msg.v_hat
        expected = 2 if self.uses_dynamics else 1
        if len(tick.sources) >= expected:
            self._send_tick(k, tick, now)
            del self.ticks[k]
        self._flush(k - 2 * self.every)

    def _on_plant(self, msg: LivePlant, k: int, t: float, now: int) -> None:
        from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Timestamp

        self._log_if_watched(
            "/plant",
            lambda: {
                "k": k,
                "t": t,
                "q": list(msg.q),
                "v": list(msg.v),
                "tau": [_finite_or_none(x) for x in msg.tau],
                "braked": list(msg.braked),
                "stopping": msg.stopping,
                "done": msg.done,
                "late_commands": msg.late_commands,
                "watchdog_trips": msg.watchdog_trips,
            },
            now,
        )
        self.run_k = k
        if msg.braked != self.braked:
            self.braked = msg.braked
            self._scene_due = 0.0  # redraw now: a braked link turns red
        if not self.transforms.has_sinks():
            return
        stamp = Timestamp(now // 1_000_000_000, now % 1_000_000_000)
        transforms = []
        for link, offset, angle in zip(self.links, self.offsets, msg.q, strict=True):
            w, x, y, z = hinge_rotation(link, angle)
            transforms.append(
                FrameTransform(
                    timestamp=stamp,
                    parent_frame_id=link.parent,
                    child_frame_id=link.name,
                    translation=offset,
                    rotation=Quaternion(x=x, y=y, z=z, w=w),
                )
            )
        self.transforms.log(FrameTransforms(transforms=transforms), log_time=now)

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
            self._log("/health", self._health(supervisor, mono), now)
            self._log("/safe_stop", self._safe_stop(supervisor), now)
            if self.scheme:  # (a scheme configured)
                self._log("/run", self._run_record(self.run_k), now)
        if mono >= self._scene_due and self.scene.has_sinks():
            self._scene_due = mono + SCENE_PERIOD_S
            self.scene.log(self._scene_update(), log_time=time.time_ns())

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

    def _send_tick(self, k: int, tick: _Tick, now: int) -> None:
        t = self.sim.tick_time(k)
        for j, newest in enumerate(self.joint_newest):
            if newest is not None:
                tick.hops["sample"][j] = _us(newest.sample_latency_ns)
                tick.hops["torque"][j] = _us(newest.torque_latency_ns)
        if tick.plant is not None:
            self._log_if_watched("/joints", lambda: self._joints_record(k, t, tick), now)
        self._log_if_watched(
            "/latency", lambda: {"k": k, "t": t, **{f"{h}_us": v for h, v in tick.hops.items()}}, now
        )
        plant = tick.plant  # (a partial tick without it: nothing counted yet)
        fallbacks = list(plant.fallbacks) if plant is not None else [0] * 6
        late = plant.late_commands if plant is not None else 0
        self._log_if_watched(
            "/deadline_misses",
            lambda: {
                "k": k,
                "t": t,
                "joint_fallbacks": fallbacks,
                "late_at_plant": late,
                "dynamics_budget": tick.dynamics_budget,
                "total": sum(fallbacks) + late,
            },
            now,
        )

    def _joints_record(self, k: int, t: float, tick: _Tick) -> dict[str, Any]:
        """/joints at tick k: the plant's side of each joint, v̂, q_d(t) of the trajectory."""
        plant = tick.plant
        assert plant is not None
        q_d: list[float | None] = [table.evaluate(t)[0] for table in self.tables] or [None] * 6
        if tick.v_hat is not None:
            v_hat: list[float | None] = list(tick.v_hat)
        else:  # no dynamics server (IJC): each joint's newest
            v_hat = [None if newest is None else newest.v_hat for newest in self.joint_newest]
        return {
            "k": k,
            "t": t,
            "q": list(plant.q_meas),
            "q_d": q_d,
            "error": [None if d is None else d - q for d, q in zip(q_d, plant.q_meas, strict=True)],
            "v_hat": v_hat,
            "tau": [_finite_or_none(x) for x in plant.tau],
            "saturated": list(plant.saturated),
            "fallback": list(plant.fallback),
            "deadline_misses": list(plant.fallbacks),
        }

    def _flush(self, before: int | None) -> None:
        """Send, partial, every tick below `before` (None: all) that is still waiting."""
        now = time.time_ns()
        for k in sorted(self.ticks):
            if before is not None and k >= before:
                break
            self._send_tick(k, self.ticks.pop(k), now)

    def _health(self, supervisor: Any, mono: float) -> dict[str, Any]:
        from supervisor.node import NODES

        nodes = {}
        for name in NODES:
            status = supervisor.status.get(name)
            seen = supervisor.last_seen.get(name)
            nodes[name] = {
                "state": (status.state if status is not None else None) or "unknown",
                "age_ms": round((mono - seen) * 1e3, 1) if seen is not None else None,
                "lost": name in supervisor.lost,
                "error": (status.error if status is not None else None) or "",
            }
        return {"watching": bool(supervisor.watching), "nodes": nodes}

    def _safe_stop(self, supervisor: Any) -> dict[str, Any]:
        plant = supervisor.status.get("plant")
        report = plant.safe_stop if plant is not None else None
        if report is not None and report.complete_tick is not None:
            state = "stopped"
        elif supervisor.stopping or report is not None:
            state = "stopping"
        elif supervisor.watching:
            state = "active"
        else:
            state = "idle"
        braked = list(self.braked)
        if plant is not None and plant.braked is not None:  # the plant's heartbeat: 1-based axes
            braked = [j + 1 in plant.braked for j in range(6)]
        return {
            "state": state,
            "reason": report.reason if report is not None else None,
            "started_tick": report.started_tick if report is not None else None,
            "complete_tick": report.complete_tick if report is not None else None,
            "braked": braked,
            "duration_s": report.duration_s if report is not None else None,
        }

    def _scene_update(self) -> Any:
        """Each link's shapes (bus.model.arm: from the MJCF) as a frame-locked entity in its frame."""
        from foxglove.messages import (
            Color,
            CubePrimitive,
            CylinderPrimitive,
            Pose,
            Quaternion,
            SceneEntity,
            SceneUpdate,
            SpherePrimitive,
            Vector3,
        )

        entities = []
        for j, link in enumerate(self.links):
            if self.braked[j]:
                color = Color(r=0.85, g=0.15, b=0.1, a=1.0)
            else:
                shade = 0.55 + 0.07 * (j % 2)
                color = Color(r=shade, g=shade, b=shade + 0.1, a=1.0)
            cylinders, spheres, cubes = [], [], []
            for shape in link.shapes:
                pose = Pose(
                    position=Vector3(x=float(shape.pos[0]), y=float(shape.pos[1]), z=float(shape.pos[2])),
                    orientation=Quaternion(
                        x=float(shape.quat[1]),
                        y=float(shape.quat[2]),
                        z=float(shape.quat[3]),
                        w=float(shape.quat[0]),
                    ),
                )
                size = Vector3(x=float(shape.size[0]), y=float(shape.size[1]), z=float(shape.size[2]))
                if shape.kind == "cylinder":
                    cylinders.append(
                        CylinderPrimitive(pose=pose, size=size, bottom_scale=1.0, top_scale=1.0, color=color)
                    )
                elif shape.kind == "sphere":
                    spheres.append(SpherePrimitive(pose=pose, size=size, color=color))
                else:
                    cubes.append(CubePrimitive(pose=pose, size=size, color=color))
            entities.append(
                SceneEntity(
                    frame_id=link.name,
                    id=link.name,
                    frame_locked=True,
                    cylinders=cylinders,
                    spheres=spheres,
                    cubes=cubes,
                )
            )
        return SceneUpdate(entities=entities)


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
