"""The live view (`ddarm run --live`, supervisor.live): the nodes' LIVE stream, checked on decode,
off by default; the arm's kinematics from the MJCF against MuJoCo; and a lockstep run watched
through a Foxglove WebSocket client, its values against the run's telemetry."""

import collections
import json
import math
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest

from bus.model.arm import ROBOT_DESCRIPTION, arm_links, world_frames
from bus.model.config import ConfigError, LiveConfig, RuntimeConfig, SimConfig
from bus.node import State
from bus.transports.transport import ProtocolError, Publisher, Transport, TransportConfig, open_transport
from bus.wire import messages as m
from bus.wire.messages import KeySpace, MessageType, decode, encode_json, encode_segment
from deploy.launch import free_port
from dynamics_server.node import DynamicsNode
from joint_controllers.node import JointNode
from plant_sim.node import PlantNode
from supervisor.live import JSON_TOPICS, SCENE_TOPIC, SUBPROTOCOLS, TRANSFORMS_TOPIC
from supervisor.node import StepTimeout, SupervisorNode
from supervisor.trajectory import load_trajectory

ROOT = Path(__file__).resolve().parent.parent
KEYS = KeySpace()
SIM = SimConfig()
N = LiveConfig().every(SIM.period)  # 10 at 2 ms


# -- the switch and the stream's messages ----------------------------------------------------------


def test_the_stream_is_off_by_default_and_decimated_to_about_50_hz():
    assert RuntimeConfig().live.enabled is False
    assert [LiveConfig().every(T) for T in (0.001, 0.002, 0.005, 0.01, 0.05)] == [20, 10, 4, 2, 1]
    on = RuntimeConfig(live=LiveConfig(enabled=True, port=9000))
    assert RuntimeConfig.from_dict(json.loads(json.dumps(on.to_dict()))) == on  # config.json round trip
    for bad in ({"port": 70000}, {"port": -1}, {"rate": 0.0}, {"host": ""}, {"enabled": "yes"}):
        with pytest.raises(ConfigError):
            LiveConfig(**bad)


def test_the_cli_carries_the_switch_into_the_run_s_configuration():
    from deploy.cli import build_parser, runtime_from_args

    run = build_parser().parse_args(["run", "--live", "--live-port", "9001", "--live-host", "0.0.0.0"])
    assert runtime_from_args(run).live == LiveConfig(enabled=True, host="0.0.0.0", port=9001)
    assert runtime_from_args(build_parser().parse_args(["run"])).live == LiveConfig()
    deploy = build_parser().parse_args(["deploy", "up", "--topology", "t.toml", "--live"])
    assert runtime_from_args(deploy).live.enabled
    with pytest.raises(ConfigError, match="need --live"):
        runtime_from_args(build_parser().parse_args(["run", "--live-port", "9001"]))


def live_messages() -> list[bytes]:
    return [
        m.encode_live_plant(
            40,
            0.08,
            7,
            [0.1] * 6,
            [0.2] * 6,
            [1.0, math.nan, 0, 0, 0, 0],
            [500, -1, -2, 0, 0, 0],
            [True, False, False, False, False, True],
            True,
            False,
            3,
            1,
            q_meas=[0.11] * 6,
            saturated=[False, True, False, False, False, False],
            fallback=[False, False, True, False, False, False],
            fallbacks=[0, 1, 2, 3, 4, 5],
        ),
        m.encode_live_dynamics(
            40, 0.08, 7, [100, 200, 300, 400, 500, 600], 25_000, 2, 41, v_hat=[-0.2, 0, 0, 0, 0, 0.3]
        ),
        m.encode_live_joint(1, 40, 0.08, 7, 0.5, 0.51, -0.2, 3.5, 800, 900, True, False, 4),
    ]


def test_live_messages_decode_to_what_was_sent():
    plant, dynamics, joint = (decode(p) for p in live_messages())
    assert isinstance(plant, m.LivePlantMsg) and plant.node == "plant" and plant.header.k == 40
    assert plant.q == (0.1,) * 6 and plant.tau[0] == 1.0 and math.isnan(plant.tau[1])
    assert plant.command_latency_ns == (500, -1, -2, 0, 0, 0)
    assert plant.braked == (True, False, False, False, False, True) and plant.stopping and not plant.done
    assert (plant.late_commands, plant.watchdog_trips) == (3, 1)
    assert plant.q_meas == (0.11,) * 6 and plant.saturated[1] and plant.fallback[2]
    assert sum(plant.saturated) == sum(plant.fallback) == 1 and plant.fallbacks == (0, 1, 2, 3, 4, 5)
    assert isinstance(dynamics, m.LiveDynamicsMsg) and dynamics.node == "dynamics"
    assert dynamics.state_latency_ns == (100, 200, 300, 400, 500, 600) and dynamics.computed == 41
    assert dynamics.v_hat == (-0.2, 0, 0, 0, 0, 0.3)
    assert isinstance(joint, m.LiveJointMsg) and joint.node == "joint2" and joint.header.joint == 1
    assert (joint.q, joint.q_d, joint.v_hat, joint.tau) == (0.5, 0.51, -0.2, 3.5)
    assert joint.saturated and not joint.fallback and joint.deadline_misses == 4
    assert m.key_kind(KEYS.live("joint2")) == "live"


def malformed_live() -> list[bytes]:
    plant, dynamics, joint = live_messages()
    head = m.HEADER.size
    out = [
        plant[:-1],  # short
        joint + b"\0",  # long
        plant[:head],  # no source
        plant[:head] + b"\x09" + plant[head + 1 :],  # unknown source
        dynamics[:head] + b"\x03" + dynamics[head + 1 :],  # a dynamics body called a joint's
        joint[:2] + (6).to_bytes(2, "little") + joint[4:],  # joint 7
        plant[:2] + (0).to_bytes(2, "little") + plant[4:],  # the plant's, for one joint
        m.encode_live_joint(1, 40, 0.08, 7, math.nan, 0.5, 0, 0, 0, 0, False, False, 0),
        m.encode_live_joint(1, 40, 0.08, 7, 0.5, 0.5, 0, math.inf, 0, 0, False, False, 0),
        m.encode_live_plant(40, 0.08, 7, [0.1] * 6, [math.inf] * 6, [0] * 6, [0] * 6, [0] * 6, 0, 0, 0, 0),
        m.encode_live_plant(40, 0.08, 7, [0.1] * 6, [0] * 6, [math.inf] * 6, [0] * 6, [0] * 6, 0, 0, 0, 0),
    ]
    bad_flags = bytearray(joint)
    bad_flags[-5] |= 0x80  # a flag bit this version does not know
    braked_at = head + 1 + 4 * 6 * 8  # after the source byte, q, v, τ and the command hops
    bad_mask = bytearray(plant)
    bad_mask[braked_at] = 0x40  # a seventh axis braked
    bad_joint_flags = bytearray(plant)
    bad_joint_flags[braked_at + 2 + 8 + 6 * 8] = 0x40  # a seventh joint saturated
    return [
        *out,
        bytes(bad_flags),
        bytes(bad_mask),
        bytes(bad_joint_flags),
        m.encode_live_plant(
            40, 0.08, 7, [0.1] * 6, [0] * 6, [0] * 6, [0] * 6, [0] * 6, 0, 0, 0, 0, q_meas=[math.nan] * 6
        ),
        m.encode_live_dynamics(40, 0.08, 7, [0] * 6, 0, 0, 0, v_hat=[math.inf] * 6),
    ]


def test_a_malformed_live_message_is_refused_on_decode():
    for i, payload in enumerate(malformed_live()):
        with pytest.raises(ProtocolError):
            decode(payload)
            pytest.fail(f"malformed LIVE #{i} decoded")


class Recorder:
    """A stand-in LiveView: what the supervisor hands it."""

    def __init__(self) -> None:
        self.got: list[m.LiveMsg] = []
        self.polls = 0

    def on_live(self, msg):
        self.got.append(msg)

    def poll(self, supervisor):
        self.polls += 1

    def start_scheme(self, *a):
        pass


def test_the_supervisor_drops_and_counts_malformed_or_misattributed_live_messages(tmp_path):
    runtime = RuntimeConfig(live=LiveConfig(enabled=True))
    with open_transport(TransportConfig(backend="inproc", hub=f"test-live-{time.monotonic_ns()}")) as bus:
        view = Recorder()
        sup = SupervisorNode(bus, SIM, runtime, tmp_path, live=view)  # type: ignore[arg-type]
        plant, dynamics, joint = live_messages()
        bus.publisher(KEYS.live("plant")).put(plant)
        bus.publisher(KEYS.live("joint2")).put(joint)
        bus.publisher(KEYS.live("joint3")).put(joint)  # joint 2's stream on joint 3's key
        bus.publisher(KEYS.live("plant")).put(dynamics)  # the dynamics server's on the plant's
        bad = malformed_live()
        for payload in bad:
            bus.publisher(KEYS.live("joint2")).put(payload)
        with pytest.raises(StepTimeout):  # (nothing to wait for: the loop runs its 0.3 s)
            sup.pump(lambda: False, 0.3, "the live messages")
        assert [msg.node for msg in view.got] == ["plant", "joint2"] and view.polls > 0
        assert sup.counters["malformed.live"] == len(bad) and sup.counters["misattributed"] == 2
        sup.close()


# -- the arm as the live view draws it --------------------------------------------------------------


def test_the_link_frames_from_the_mjcf_are_mujoco_s_forward_kinematics():
    model = mujoco.MjModel.from_xml_path(str(ROBOT_DESCRIPTION))
    data = mujoco.MjData(model)
    rng = np.random.default_rng(16)
    for _ in range(20):
        q = rng.uniform(-2.5, 2.5, 6)
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        for i, (pos, quat) in enumerate(world_frames(q)):
            body = model.body(f"link{i + 1}").id
            np.testing.assert_allclose(pos, data.xpos[body], atol=1e-12)
            assert min(np.abs(quat - data.xquat[body]).max(), np.abs(quat + data.xquat[body]).max()) < 1e-12


def test_the_shapes_are_the_mjcf_s_geoms():
    """Each geom's centre and axis as MuJoCo places it in its body; a capsule adds end spheres."""
    model = mujoco.MjModel.from_xml_path(str(ROBOT_DESCRIPTION))
    for i, link in enumerate(arm_links()):
        body = model.body(f"link{i + 1}").id
        (geom,) = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body]
        main = link.shapes[0]
        np.testing.assert_allclose(main.pos, model.geom_pos[geom], atol=1e-12)
        z_ours = m_rotate(main.quat, [0, 0, 1])
        z_mujoco = m_rotate(model.geom_quat[geom], [0, 0, 1])
        np.testing.assert_allclose(np.abs(z_ours), np.abs(z_mujoco), atol=1e-12)
        kind = int(model.geom_type[geom])
        names = {
            int(mujoco.mjtGeom.mjGEOM_CAPSULE): "cylinder",
            int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
        }
        assert main.kind == names.get(kind, "sphere")
        assert main.size[0] == pytest.approx(2 * model.geom_size[geom][0])
        if kind != int(mujoco.mjtGeom.mjGEOM_SPHERE):
            assert main.size[2] == pytest.approx(2 * model.geom_size[geom][1])
        capsule = kind == int(mujoco.mjtGeom.mjGEOM_CAPSULE)
        assert len(link.shapes) == (3 if capsule else 1)


def m_rotate(quat, v):
    from bus.model.arm import quat_rotate

    return quat_rotate(np.asarray(quat, dtype=float), np.asarray(v, dtype=float))


# -- the nodes' stream, in process: on with --live, nothing without ---------------------------------


class Queued(Transport):
    """The inproc bus one message at a time: a node's put is queued and `drain` delivers the queue
    in order (as a network would, without the whole lockstep run unrolling inside one put)."""

    def __init__(self, inner: Transport) -> None:
        super().__init__(inner.config)
        self.inner = inner
        self.queue: collections.deque[tuple[Publisher, bytes]] = collections.deque()

    def _publisher(self, key: str, reliable: bool) -> Publisher:
        pub, queue = self.inner.publisher(key, reliable), self.queue

        class Later(Publisher):
            def put(self, payload: bytes) -> None:
                queue.append((pub, bytes(payload)))

        return Later(key)

    def _subscribe(self, key_expr, callback):
        return self.inner.subscribe(key_expr, callback)

    def _close(self) -> None:
        pass

    def drain(self, limit: int = 100_000) -> None:
        for _ in range(limit):
            if not self.queue:
                return
            pub, payload = self.queue.popleft()
            pub.put(payload)
        raise AssertionError("the queue never emptied")


def mini_run(live: bool, n_ticks: int = 25) -> tuple[dict[str, list[m.LiveMsg]], dict[str, object]]:
    """A lockstep CT3 run of n_ticks of V1 on one inproc hub: the plant, the dynamics server and
    the six joints, the test as the supervisor. Returns every LIVE by key, and the nodes."""
    runtime = RuntimeConfig(live=LiveConfig(enabled=live))
    got: dict[str, list[m.LiveMsg]] = {}
    with open_transport(TransportConfig(backend="inproc", hub=f"test-live-{time.monotonic_ns()}")) as hub:
        bus = Queued(hub)
        hub.subscribe(f"{KEYS.prefix}/live/**", lambda key, p: got.setdefault(key, []).append(decode(p)))
        nodes: dict[str, object] = {
            "plant": PlantNode(bus, SIM, runtime),
            "dynamics": DynamicsNode(bus, SIM, runtime),
            **{f"joint{j + 1}": JointNode(j, bus, SIM, runtime) for j in range(6)},
        }
        trajectory = load_trajectory("V1")
        ctl = hub.publisher(KEYS.control)

        def send(command, **body):
            ctl.put(encode_json(MessageType.CONTROL, {"command": command, "run_index": 0, **body}, 0))
            bus.drain()

        send(
            "configure",
            label="00-CT3",
            scheme="CT3",
            n_ticks=n_ticks,
            q0=[float(x) for x in trajectory.q_start],
            segments=[len(s) for s in trajectory.segments],
        )
        for j, segs in enumerate(trajectory.segments):
            pub = hub.publisher(KEYS.segment(j))
            for i, seg in enumerate(segs):
                pub.put(encode_segment(seg, i, len(segs), 0))
        send("activate", nodes=[n for n in nodes if n != "plant"])
        send("activate", nodes=["plant"])  # its first sample: drain runs the whole lockstep run
        plant = nodes["plant"]
        assert isinstance(plant, PlantNode) and plant.done and plant.state == State.ACTIVE
        bus.close()
        return got, nodes


def test_a_run_without_live_publishes_nothing_on_the_live_keys():
    got, nodes = mini_run(live=False)
    assert got == {}
    assert all(n.live_pub is None for n in nodes.values())  # type: ignore[attr-defined]


@pytest.mark.parametrize("n_ticks", [25, 21])
def test_with_live_each_node_puts_one_message_every_n_ticks_with_its_record_s_values(n_ticks):
    """The plant and the dynamics server: rows 0, 10, 20 (N = 10 at 2 ms); the plant's row k
    goes out with sample k + 1, or when the run ends at k + 1 (n_ticks = 21: its last row is one).
    The joints: every 10 N = 100 rows, row 0 here."""
    got, nodes = mini_run(live=True, n_ticks=n_ticks)
    assert set(got) == {KEYS.live(n) for n in nodes}
    for name, node in nodes.items():
        msgs = got[KEYS.live(name)]
        rows = [0] if name.startswith("joint") else [0, 10, 20]
        assert sorted(msg.header.k for msg in msgs) == rows, name
        assert all(msg.node == name for msg in msgs)
        rec = node.rec  # type: ignore[attr-defined]
        for msg in msgs:
            k = msg.header.k
            if isinstance(msg, m.LiveJointMsg):
                assert (msg.q, msg.q_d, msg.v_hat, msg.tau) == (
                    rec["q"][k],
                    rec["q_d"][k],
                    rec["v_hat"][k],
                    rec["tau"][k],
                )
                assert msg.sample_latency_ns == rec["sample_latency_ns"][k] >= 0
                assert msg.torque_latency_ns == rec["torque_latency_ns"][k] >= 0
            elif isinstance(msg, m.LivePlantMsg):
                np.testing.assert_array_equal(msg.q, rec["q"][k])
                np.testing.assert_array_equal(msg.v, rec["v"][k])
                np.testing.assert_array_equal(msg.tau, rec["tau"][k])
                np.testing.assert_array_equal(msg.command_latency_ns, rec["cmd_latency_ns"][k])
                np.testing.assert_array_equal(msg.q_meas, rec["q_meas"][k])
                np.testing.assert_array_equal(msg.saturated, rec["saturated"][k] == 1.0)
                np.testing.assert_array_equal(msg.fallback, rec["fallback"][k] == 1.0)
                assert not msg.stopping and msg.braked == (False,) * 6
                assert msg.done == (k == n_ticks - 1)
            else:
                assert isinstance(msg, m.LiveDynamicsMsg)
                np.testing.assert_array_equal(msg.state_latency_ns, rec["state_latency_ns"][k])
                assert msg.computed == k + 1
                assert msg.v_hat == tuple(nodes[f"joint{j + 1}"].rec["v_hat"][k] for j in range(6))  # type: ignore[attr-defined]


# -- a lockstep run watched through a Foxglove WebSocket client -------------------------------------


def pb_fields(buf: bytes) -> list[tuple[int, object]]:
    """(field number, value) of a protobuf message: varints as ints, fixed64 as doubles,
    length-delimited as bytes (enough for FrameTransforms)."""

    def varint(i: int) -> tuple[int, int]:
        shift = out = 0
        while True:
            b = buf[i]
            out |= (b & 0x7F) << shift
            i, shift = i + 1, shift + 7
            if not b & 0x80:
                return out, i

    fields: list[tuple[int, object]] = []
    i = 0
    while i < len(buf):
        key, i = varint(i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = varint(i)
        elif wire == 1:
            value, i = struct.unpack_from("<d", buf, i)[0], i + 8
        elif wire == 2:
            n, i = varint(i)
            value, i = buf[i : i + n], i + n
        elif wire == 5:
            value, i = struct.unpack_from("<f", buf, i)[0], i + 4
        else:
            raise ValueError(f"wire type {wire}")
        fields.append((number, value))
    return fields


def frame_transforms(buf: bytes) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
    """foxglove.FrameTransforms → [(parent, child, translation, (w, x, y, z))] (proto3: a 0.0
    field is not on the wire)."""
    out = []
    for number, tf in pb_fields(buf):
        assert number == 1
        parts = dict(pb_fields(tf))  # type: ignore[arg-type]
        t = dict(pb_fields(parts.get(4, b"")))  # type: ignore[arg-type]
        r = dict(pb_fields(parts.get(5, b"")))  # type: ignore[arg-type]
        out.append(
            (
                parts[2].decode(),  # type: ignore[union-attr]
                parts[3].decode(),  # type: ignore[union-attr]
                np.array([t.get(1, 0.0), t.get(2, 0.0), t.get(3, 0.0)]),
                np.array([r.get(4, 0.0), r.get(1, 0.0), r.get(2, 0.0), r.get(3, 0.0)]),
            )
        )
    return out


def test_the_protobuf_reader_reads_the_sdk_s_frame_transforms():
    from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Vector3

    msg = FrameTransforms(
        transforms=[
            FrameTransform(
                parent_frame_id="world",
                child_frame_id="link1",
                translation=Vector3(x=0.0, y=-1.5, z=0.5),
                rotation=Quaternion(x=0.1, y=0.0, z=0.3, w=0.9),
            )
        ]
    )
    ((parent, child, t, r),) = frame_transforms(msg.encode())
    assert (parent, child) == ("world", "link1")
    np.testing.assert_array_equal(t, [0.0, -1.5, 0.5])
    np.testing.assert_array_equal(r, [0.9, 0.1, 0.0, 0.3])


class Watcher(threading.Thread):
    """A Foxglove WebSocket client (the `websockets` package): connects as soon as the server
    listens, subscribes to every channel advertised, keeps (topic, log time ns, payload) of every
    messageData frame until the server goes away or `stop` is set."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.channels: dict[int, dict] = {}
        self.server_info: dict = {}
        self.subprotocol: str | None = None
        self.messages: list[tuple[str, int, bytes]] = []
        self.stop = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._run()
        except BaseException as e:  # seen by the test
            self.error = e

    def _run(self) -> None:
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.client import connect

        end = time.monotonic() + 25
        while not self.stop.is_set():
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    break
            except OSError:
                if time.monotonic() > end:
                    raise TimeoutError("the live view never listened") from None
                time.sleep(0.05)
        # the v1 protocol (serverInfo, advertise with each channel's schema, subscribe, binary
        # messageData), which foxglove-sdk 0.30 names foxglove.sdk.v1
        with connect(f"ws://127.0.0.1:{self.port}", subprotocols=[SUBPROTOCOLS[0]], open_timeout=5) as ws:
            self.subprotocol = ws.subprotocol
            by_sub: dict[int, str] = {}
            while not self.stop.is_set():
                try:
                    frame = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                except ConnectionClosed:
                    return
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op["op"] == "serverInfo":
                        self.server_info = op
                    elif op["op"] == "advertise":
                        subs = []
                        for ch in op["channels"]:
                            self.channels[ch["id"]] = ch
                            by_sub[ch["id"]] = ch["topic"]
                            subs.append({"id": ch["id"], "channelId": ch["id"]})
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    continue
                if frame[0] == 0x01:  # messageData: sub id u32, log time u64, payload
                    sub, log_time = struct.unpack_from("<IQ", frame, 1)
                    self.messages.append((by_sub[sub], log_time, bytes(frame[13:])))


@pytest.mark.timeout(60)
def test_a_lockstep_run_watched_live_in_foxglove(tmp_path):
    """`ddarm run --live`: during a lockstep CT3 run of V1 a WebSocket client sees every channel
    advertised and the values of the run's telemetry (joint 2's q and q_d, the plant's q, the arm's
    transforms as MuJoCo places link 6 at that q), the scheme, the latencies, the health."""
    port = free_port()
    watcher = Watcher(port)
    watcher.start()
    argv = [sys.executable, "-m", "deploy.cli", "run", "--trajectory", "V1", "--scheme", "CT3"]
    argv += ["--live", "--live-port", str(port), "--no-figures", "--json", "--out", str(tmp_path)]
    argv += ["--prefork"]  # the roles forked from one import (deploy.prefork): seconds off the start
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=45)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
        watcher.stop.set()
        watcher.join(timeout=10)
    assert proc.returncode == 0, err[-3000:]
    assert watcher.error is None, repr(watcher.error)
    summary = json.loads(out)
    assert summary["outcome"] == "completed"
    assert summary["counters"].get("supervisor", {}) == {}  # every LIVE well-formed, on its node's key
    run_dir = Path(summary["run_dir"])
    assert f"live view on ws://127.0.0.1:{port}" in (run_dir / "logs" / "supervisor.log").read_text()

    assert watcher.subprotocol == "foxglove.sdk.v1" and watcher.server_info["name"] == "ddarm"
    topics = {ch["topic"]: ch for ch in watcher.channels.values()}
    assert set(topics) == {*JSON_TOPICS, TRANSFORMS_TOPIC, SCENE_TOPIC}
    assert topics[TRANSFORMS_TOPIC]["schemaName"] == "foxglove.FrameTransforms"
    assert topics[SCENE_TOPIC]["schemaName"] == "foxglove.SceneUpdate"
    assert topics["/joints"]["schemaName"] == "ddarm.Joints" and topics["/joints"]["encoding"] == "json"

    def received(topic):
        return [(t, p) for name, t, p in watcher.messages if name == topic]

    def records(topic):
        return [json.loads(p) for _, p in received(topic)]

    joint_dir = run_dir / "telemetry" / "00-CT3"
    joint2, plant = np.load(joint_dir / "joint2.npz"), np.load(joint_dir / "plant.npz")
    joints = records("/joints")
    assert len(joints) >= 20, len(joints)  # V1: 601 ticks, one in N = 10 (the client connects first)
    for r in joints:  # joint 2 (index 1): the values it had, from the plant's, the dynamics' LIVE
        k = r["k"]
        assert k % N == 0
        assert abs(r["q"][1] - joint2["q"][k]) <= 1e-9 and abs(r["q_d"][1] - joint2["q_d"][k]) <= 1e-9
        assert abs(r["error"][1] - (joint2["q_d"][k] - joint2["q"][k])) <= 1e-9
        assert abs(r["tau"][1] - joint2["tau"][k]) <= 1e-9
        assert abs(r["v_hat"][1] - joint2["v_hat"][k]) <= 1e-9
        assert r["deadline_misses"][1] == int(np.sum(joint2["fallback"][: k + 1] == 1.0))
        assert r["t"] == pytest.approx(SIM.tick_time(k))

    plant_by_time = {t: json.loads(p) for t, p in received("/plant")}
    assert len(plant_by_time) >= 20
    for r in plant_by_time.values():
        np.testing.assert_allclose(r["q"], plant["q"][r["k"]], rtol=0, atol=1e-9)

    model = mujoco.MjModel.from_xml_path(str(ROBOT_DESCRIPTION))
    data = mujoco.MjData(model)
    checked = 0
    for log_time, payload in received(TRANSFORMS_TOPIC):
        frames = frame_transforms(payload)
        assert [(p, c) for p, c, _, _ in frames] == [("world", "link1")] + [
            (f"link{i}", f"link{i + 1}") for i in range(1, 6)
        ]
        k = plant_by_time[log_time]["k"]  # the /plant message of the same LIVE shares its log time
        pos, rot = np.zeros(3), np.array([1.0, 0, 0, 0])
        for _, _, t, r in frames:
            pos, rot = pos + m_rotate(rot, t), quat_product(rot, r)
        data.qpos[:] = plant["q"][k]
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(pos, data.xpos[model.body("link6").id], rtol=0, atol=1e-9)
        checked += 1
    assert checked >= 20

    runs = records("/run")
    assert runs and {r["scheme"] for r in runs} == {"CT3"} and runs[-1]["every"] == N
    latency = [
        r for r in records("/latency") if all(v is not None for h in r if h.endswith("_us") for v in r[h])
    ]
    assert latency, "no tick with all four hops measured"
    assert all(
        0 < v < 10e6
        for r in latency
        for h in ("sample_us", "state_us", "torque_us", "command_us")
        for v in r[h]
    )
    misses = records("/deadline_misses")
    assert misses and misses[-1]["total"] == sum(misses[-1]["joint_fallbacks"]) + misses[-1]["late_at_plant"]
    health = records("/health")
    assert health and set(health[-1]["nodes"]) == {"plant", "dynamics", *(f"joint{j}" for j in range(1, 7))}
    assert any(r["watching"] and all(n["state"] == "active" for n in r["nodes"].values()) for r in health)
    stops = records("/safe_stop")
    assert {r["state"] for r in stops} <= {"idle", "active"} and "active" in {r["state"] for r in stops}
    assert received(SCENE_TOPIC) and all(len(p) > 100 for _, p in received(SCENE_TOPIC))


def quat_product(a, b):
    from bus.model.arm import quat_mul

    return quat_mul(a, b)


def test_a_live_view_that_cannot_listen_says_so_and_the_run_goes_on_without_it(capsys):
    from supervisor.live import start_live_view

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert start_live_view(LiveConfig(enabled=True, port=port), SIM, "lockstep") is None
    assert f"live view: cannot listen on 127.0.0.1:{port}" in capsys.readouterr().err


def test_the_safe_stop_and_the_brakes_as_the_live_view_shows_them():
    """A LiveView fed a plant stopping with axis 3 braked and polled by a stand-in supervisor:
    /safe_stop goes stopping → stopped, /health names the lost node, the scene draws link 3 red."""
    from types import SimpleNamespace

    from bus.wire.control_plane import SafeStopReport, Status
    from supervisor.live import HEALTH_PERIOD_S, LiveView

    port = free_port()
    view = LiveView(LiveConfig(enabled=True, port=port), SIM, "realtime")
    watcher = Watcher(port)
    watcher.start()
    try:
        end = time.monotonic() + 10
        while not (len(watcher.channels) == len(JSON_TOPICS) + 2 and view.scene.has_sinks()):
            assert time.monotonic() < end and watcher.error is None, watcher.error
            time.sleep(0.02)
        report = SafeStopReport(reason="joint4 lost", started_tick=100)
        plant = Status(node="plant", state="active", braked=(3,), safe_stop=report)
        sup = SimpleNamespace(
            status={"plant": plant},
            last_seen={"plant": time.monotonic()},
            lost={"joint4"},
            watching=False,
            stopping=True,
        )
        view.start_scheme("CT3", "00-CT3", 1000, True, [])
        view.poll(sup)
        braked = [False, False, True, False, False, False]
        stopping = m.encode_live_plant(
            110, 0.22, 0, [0.1] * 6, [0.0] * 6, [0.0] * 6, [0] * 6, braked, True, False, 0, 0
        )
        view.on_live(decode(stopping))
        view.poll(sup)  # the scene again at once: a brake engaged
        time.sleep(HEALTH_PERIOD_S + 0.01)
        sup.status["plant"] = Status(
            node="plant",
            state="active",
            braked=(3,),
            safe_stop=SafeStopReport(
                reason="joint4 lost", started_tick=100, complete_tick=150, duration_s=0.1
            ),
        )
        view.poll(sup)
        end = time.monotonic() + 5
        while (
            sum(name == "/safe_stop" for name, _, _ in watcher.messages) < 2
            or sum(name == SCENE_TOPIC for name, _, _ in watcher.messages) < 2
        ):
            assert time.monotonic() < end, [name for name, _, _ in watcher.messages]
            time.sleep(0.02)
    finally:
        view.close()
        watcher.stop.set()
        watcher.join(timeout=5)
    stops = [json.loads(p) for name, _, p in watcher.messages if name == "/safe_stop"]
    assert [s["state"] for s in stops] == ["stopping", "stopped"]
    assert (
        stops[-1]["braked"] == braked
        and stops[-1]["complete_tick"] == 150
        and stops[-1]["reason"] == "joint4 lost"
    )
    health = [json.loads(p) for name, _, p in watcher.messages if name == "/health"][-1]
    assert health["nodes"]["joint4"]["lost"] and health["nodes"]["plant"]["state"] == "active"
    assert health["nodes"]["joint1"]["state"] == "unknown" and not health["watching"]
    red = struct.pack("<d", 0.85)  # a braked link's colour (proto3 doubles: little-endian fixed64)
    scenes = [p for name, _, p in watcher.messages if name == SCENE_TOPIC]
    assert red not in scenes[0] and red in scenes[-1]
