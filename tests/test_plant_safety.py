"""The plant's safety hardware and sensor faults: brakes, stuck encoders, the amplifier
watchdog, lost and bad commands, and the safe stop (plant_sim.plant, plant_sim.node).

Everything runs in this process: the plant node over the inproc transport, lockstep, driven
by CONTROL and COMMAND messages from the test (and on_timeout called by hand, as serve()
would). Deterministic: no wall clock is asserted on.
"""

import math
import time

import numpy as np
import pytest

from bus.model.arm import TABLE1_J, TABLE1_KP, TABLE1_KV
from bus.model.config import RuntimeConfig, SafetyConfig, Scheme, SimConfig
from bus.node import State
from bus.transports.transport import ProtocolError, TransportConfig, open_transport
from bus.wire.control_plane import Control
from bus.wire.messages import (
    Header,
    KeySpace,
    MessageType,
    SampleMsg,
    StatusMsg,
    TelemetryMsg,
    decode,
    encode_command,
    encode_json,
    encode_lost,
)
from joint_controllers.controller import JointController
from plant_sim.node import PlantNode
from plant_sim.plant import Plant
from supervisor.telemetry import store_telemetry
from supervisor.trajectory import load_trajectory

SIM = SimConfig()
KEYS = KeySpace()
Q_POSE = np.array([0.2, -0.3, 0.5, 0.1, 0.3, 0.0])  # joint 3 (pitch) at 0.5 rad: gravity acts on it


def idle(plant: Plant) -> None:
    plant.advance([[] for _ in range(6)])


# -- the plant: brakes, stop damping, stuck encoders ---------------------------------------------


def test_brake_holds_gravity_loaded_joint3_with_the_motor_off_and_without_it_joint3_falls():
    q0 = np.array([0.0, 0.0, 0.5, 0.0, 0.0, 0.0])
    free = Plant(SIM)
    free.reset(q0)
    held = Plant(SIM)
    held.reset(q0)
    held.engage_brake(2)
    assert held.braked.tolist() == [False, False, True, False, False, False]
    q3_free, q3_held = [], []
    for _ in range(round(2.0 / SIM.period)):  # 2 s, motors at 0 N·m
        idle(free)
        idle(held)
        q3_free.append(free.data.qpos[2])
        q3_held.append(held.data.qpos[2])
    assert np.max(np.abs(np.array(q3_held) - 0.5)) < 1e-3  # ~2.7e-4 rad: 4.3 N·m on a 15.6 kN·m/rad brake
    assert abs(q3_free[-1] - 0.5) > 0.05
    # the brake carries joint 3's gravity load (M q̈ + bias = τ: at rest τ ≈ bias, ~ −4 N·m here)
    assert np.sign(held.tau_applied[2]) == np.sign(held.data.qfrc_bias[2])
    assert 1.0 < abs(held.tau_applied[2]) < SIM.safety.brake_torque[2]
    assert held.tau_held[2] == 0.0  # the motor is off
    held.release_brakes()
    assert not held.braked.any()
    for _ in range(100):
        idle(held)
    assert abs(held.data.qpos[2] - 0.5) > 1e-3  # released: it falls again


def test_a_braked_axis_ignores_its_commands_and_the_brake_is_clipped_at_its_capacity():
    plant = Plant(SIM)
    plant.reset(Q_POSE)
    plant.engage_brake(5)  # joint 6: 0.2 N·m brake, 0.1 N·m motor
    plant.advance([[(0, 0.1)] if j == 5 else [] for j in range(6)])
    assert plant.tau_held[5] == 0.0 and plant.data.ctrl[5] == 0.0
    plant.data.qvel[5] = 100.0  # a brake torque far beyond capacity is clipped
    assert plant.brake_torque()[5] == pytest.approx(-SIM.safety.brake_torque[5])
    assert plant.brake_torque()[:5].tolist() == [0.0] * 5


def test_safe_stop_torque_is_clamped_velocity_damping():
    plant = Plant(SIM)
    plant.data.qvel[:] = [0.01, 2.0, -0.5, 1.0, -300.0, 0.0]
    expected = np.clip(-TABLE1_J * SIM.safety.stop_bandwidth * plant.data.qvel, -plant.tau_max, plant.tau_max)
    np.testing.assert_array_equal(plant.safe_stop_torque(), expected)
    assert plant.safe_stop_torque()[4] == 1.0  # clamped to joint 5's 1 N·m


def test_advance_with_a_stop_damps_every_free_axis_from_its_substep():
    moving = Plant(SIM)
    moving.reset(Q_POSE)
    moving.data.qvel[:] = [0.5, -1.0, 0.0, 2.0, 0.0, 0.0]
    v0 = moving.data.qvel.copy()
    moving.advance([[(0, 5.0)] for _ in range(6)], stop_from=0)  # commands are ignored
    assert np.all(np.abs(moving.data.qvel[[0, 1, 3]]) < np.abs(v0[[0, 1, 3]]))
    assert np.all(np.sign(moving.tau_applied[[0, 1, 3]]) == -np.sign(v0[[0, 1, 3]]))


def stepped(config: SimConfig, ticks: int, tau: np.ndarray) -> list:
    plant = Plant(config)
    plant.reset(Q_POSE)
    out = []
    for _ in range(ticks):
        out.append(plant.sample())
        plant.step(tau)
    return out


def test_stuck_encoder_freezes_from_its_first_stuck_sample_and_nothing_else_changes():
    tau = np.array([20.0, 5.0, 0.0, 0.05, 0.0, 0.005])  # the arm moves
    t_s = 0.006  # 3 T, not exact in binary: the first stuck sample is k = 3
    fresh = stepped(SIM, 10, tau)
    stuck = stepped(SimConfig(stuck_encoders={"2": t_s}), 10, tau)
    for k in range(10):
        np.testing.assert_array_equal(stuck[k].q, fresh[k].q)  # the physics is untouched
        others = [0, 2, 3, 4, 5]
        np.testing.assert_array_equal(stuck[k].counts[others], fresh[k].counts[others])
        if k < 3:
            assert stuck[k].counts[1] == fresh[k].counts[1]
        else:
            assert stuck[k].counts[1] == fresh[2].counts[1] and stuck[k].q_meas[1] == fresh[2].q_meas[1]
    assert len({s.counts[1] for s in fresh[2:]}) > 3  # joint 2 really moved meanwhile
    at_zero = stepped(SimConfig(stuck_encoders={"1": 0.0}), 5, tau)
    assert {s.counts[0] for s in at_zero} == {fresh[0].counts[0]}  # stuck from sample 0


def test_default_config_and_the_brake_path_give_the_same_numbers_as_a_fresh_plant():
    tau = np.array([20.0, 5.0, 1.0, 0.05, 0.02, 0.005])
    a, b = Plant(SIM), Plant(SimConfig(stuck_encoders={}))
    b.engage_brake(2)
    b.advance([[] for _ in range(6)], stop_from=0)
    b.reset(Q_POSE)  # reset releases the brake and restarts everything
    a.reset(Q_POSE)
    events = [[(0, float(t))] for t in tau]
    for k in range(5):
        sa, sb = a.sample(), b.sample()
        np.testing.assert_array_equal(sa.counts, sb.counts)
        np.testing.assert_array_equal(sa.q_meas, sb.q_meas)
        a.step(tau)
        if k % 2:
            b.step(tau)
        else:  # the brake/stop path with nothing braked and no stop in this period
            b.advance(events, stop_from=SIM.substeps_per_tick)
        np.testing.assert_array_equal(a.data.qpos, b.data.qpos)
        np.testing.assert_array_equal(a.data.qvel, b.data.qvel)


# -- the plant node over the inproc transport, lockstep -------------------------------------------


class Rig:
    """A lockstep plant node on its own inproc hub, and the test as its six joints."""

    def __init__(self, tmp_path, sim: SimConfig = SIM, n_ticks: int = 60, q0=Q_POSE):
        self.sim = sim
        self.transport = open_transport(
            TransportConfig(backend="inproc", hub=f"test-plant-safety-{time.monotonic_ns()}")
        )
        self.node = PlantNode(self.transport, sim, RuntimeConfig(clock="lockstep"))
        self.samples: list[SampleMsg] = []
        self.statuses: list[dict] = []
        self.telemetry_dir = (
            tmp_path  # what the plant sends at deactivate is stored here, as the supervisor does
        )
        self.transport.subscribe(KEYS.telemetry("plant"), self._on_telemetry)
        self.transport.subscribe(KEYS.sample, self._on_sample)
        self.transport.subscribe(KEYS.status("plant"), self._on_status)
        self.ctl = self.transport.publisher(KEYS.control)
        self.cmd = [self.transport.publisher(KEYS.command(j)) for j in range(6)]
        self.q0 = np.asarray(q0, dtype=float)
        self.sent = 0  # commands sent
        self.n_ticks = n_ticks
        self.control("configure", label="run0", n_ticks=n_ticks, q0=self.q0.tolist())
        assert self.node.state == State.INACTIVE

    def _on_sample(self, key: str, payload: bytes) -> None:
        msg = decode(payload)
        assert isinstance(msg, SampleMsg)
        self.samples.append(msg)

    def _on_telemetry(self, key: str, payload: bytes) -> None:
        msg = decode(payload)
        assert isinstance(msg, TelemetryMsg)
        store_telemetry(msg, self.telemetry_dir)

    def _on_status(self, key: str, payload: bytes) -> None:
        msg = decode(payload)
        assert isinstance(msg, StatusMsg)
        self.statuses.append(msg.status.to_json())

    def close(self):
        self.transport.close()

    def control(self, command: str, **body):
        if command == "configure":  # what the supervisor's configure carries for the joints too
            body = {"scheme": "CT3", "segments": [1] * 6, **body}
        self.ctl.put(encode_json(MessageType.CONTROL, {"command": command, **body}, 0))

    @property
    def k(self) -> int:
        return self.samples[-1].header.k

    def send(self, j: int, k: int, tau: float):
        self.sent += 1
        t = k * self.sim.period
        self.cmd[j].put(encode_command(j, k, t, t, time.monotonic_ns(), tau, 0))

    def lose(self, j: int, k: int):
        t = k * self.sim.period
        lost = Header(MessageType.COMMAND, j, k, t, t, 0)
        self.cmd[j].put(encode_lost(lost, t, time.monotonic_ns()))

    def hold_torque(self, j: int) -> float:
        """PD about q0 plus the true gravity and Coriolis terms (the test's 'controller')."""
        d = self.node.plant.data
        e, v = self.q0[j] - d.qpos[j], d.qvel[j]
        return float(TABLE1_J[j] * (TABLE1_KP[j] * e - TABLE1_KV[j] * v) + d.qfrc_bias[j])

    def tick(self, lost=(), skip=(), override=None) -> None:
        """Answer the newest sample: joint j's command, a LOST for j in `lost`, nothing for `skip`."""
        k = self.k
        override = override or {}
        for j in range(6):
            if j in skip:
                continue
            if j in lost:
                self.lose(j, k)
            else:
                self.send(j, k, override.get(j, self.hold_torque(j)))

    def last_status(self) -> dict:
        return self.statuses[-1]


@pytest.fixture
def rig(tmp_path):
    made = []

    def make(**kw):
        r = Rig(tmp_path, **kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def test_lost_commands_are_held_and_counted_and_the_tick_advances(rig):
    r = rig()
    r.control("activate")
    for k in range(5):
        r.tick(override={1: 0.5 + 0.1 * k})
    assert r.k == 5
    tau_before = r.node.plant.tau_held[1]
    assert tau_before == 0.5 + 0.1 * 4
    r.tick(lost={1})
    assert r.k == 6  # the LOST counted as joint 2's input of tick 5
    assert r.node.counters["lost_commands"] == 1
    assert r.node.plant.tau_held[1] == tau_before  # the amplifier held its torque
    rec = r.node.rec
    assert rec["lost"][5, 1] == 1.0 and np.isnan(rec["lost"][4, 1])
    assert rec["tau"][5, 1] == tau_before
    r.lose(1, 5)  # a second notice for the same tick is stale
    assert r.node.counters["stale_commands"] == 1 and r.node.counters["lost_commands"] == 1
    r.tick()
    assert r.k == 7 and r.node.plant.tau_held[1] != tau_before


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_command_is_counted_bad_and_held_never_reaching_the_plant(rig, bad):
    r = rig()
    r.control("activate")
    for _ in range(3):
        r.tick()
    tau_before = r.node.plant.tau_held[0]
    r.tick(override={0: bad})
    assert r.k == 4
    assert r.node.counters["bad_commands"] == 1 and r.node.counters["lost_commands"] == 0
    assert r.node.plant.tau_held[0] == tau_before
    assert np.all(np.isfinite(r.node.plant.data.ctrl)) and np.all(np.isfinite(r.node.plant.data.qpos))
    assert r.node.rec["bad"][3, 0] == 1.0 and r.node.rec["tau"][3, 0] == tau_before
    r.tick(override={0: 1e6})  # finite but beyond the limit: clamped, as before
    assert r.node.counters["bad_commands"] == 1 and r.node.plant.tau_held[0] == r.node.plant.tau_max[0]


def test_the_watchdog_brakes_an_axis_after_M_unusable_ticks_and_the_others_keep_running(rig):
    sim = SimConfig(safety=SafetyConfig(watchdog_ticks=4))
    r = rig(sim=sim, n_ticks=40)
    r.control("activate")
    for _ in range(3):
        r.tick()
    for _ in range(3):  # M − 1 unusable ticks, then a good one: no trip
        r.tick(lost={3})
    r.tick()
    r.tick(override={3: math.nan})  # tick 7 ...
    for _ in range(3):  # ... and 8, 9, 10: four unusable in a row
        r.tick(lost={3})
    assert r.k == 11
    assert r.node.counters["watchdog_trips"] == 1
    assert r.last_status()["braked"] == [4] and r.last_status()["watchdog"] == {"4": 11}
    q_lock = r.node.plant.q_lock[3]
    r.tick(skip={3})  # the braked axis's input still holds the lockstep tick up ...
    assert r.k == 11
    r.tick(skip={0, 1, 2, 4, 5})  # ... until it comes in (the others answered tick 11 already)
    assert r.k == 12
    for _ in range(14):
        r.tick()  # a later command does not release the brake
    assert r.node.counters["commands_to_braked"] == 15
    assert r.node.plant.braked.tolist() == [False, False, False, True, False, False]
    assert abs(r.node.plant.data.qpos[3] - q_lock) < 1e-3
    assert np.all(r.node.rec["braked"][11:26, 3] == 1.0) and np.all(r.node.rec["braked"][:11, 3] == 0.0)
    errors = np.abs(r.node.plant.data.qpos - r.q0)[[0, 1, 2, 4, 5]]
    assert np.all(errors < 0.01)  # the other joints are still under control
    while not r.node.done:
        r.tick()
    assert r.node.k == 40 and r.last_status()["done"]
    r.control("deactivate")
    r.control("configure", label="run1", n_ticks=10, q0=r.q0.tolist())  # the next run: all reset
    assert not r.node.plant.braked.any() and r.node.counters["watchdog_trips"] == 0
    assert r.node.status_extra()["braked"] == [] and r.node.status_extra()["watchdog"] == {}


def test_with_every_axis_braked_the_lockstep_plant_still_waits_for_every_joint(rig):
    # the joints are alive (their inputs arrived LOST): the lockstep tick stays in step with them,
    # so that no sample overtakes a torque at a joint (a host-timing-dependent fallback)
    sim = SimConfig(safety=SafetyConfig(watchdog_ticks=2))
    r = rig(sim=sim, n_ticks=30)
    r.control("activate")
    r.tick(lost=set(range(6)))
    r.tick(lost=set(range(6)))
    assert r.node.plant.braked.all() and r.k == 2
    assert r.node.next_timeout() > 0.0 and r.k == 2  # waiting for tick 2's inputs, not running on
    while not r.node.done:
        r.tick()
    assert r.node.k == 30 and r.node.state == State.ACTIVE
    assert r.node.counters["commands_to_braked"] == 28 * 6


def test_the_realtime_watchdog_trips_an_axis_without_a_usable_command_newer_than_k_minus_M(tmp_path):
    with open_transport(TransportConfig(backend="inproc", hub=f"test-plant-rt-{time.monotonic_ns()}")) as t:
        node = PlantNode(t, SIM, RuntimeConfig(clock="realtime"))
        node.on_configure(Control(command="configure", label="rt", n_ticks=100, q0=tuple(Q_POSE.tolist())))
        m = SIM.safety.watchdog_ticks
        node.watchdog.newest_usable[:] = [30, 30, 30, 30 - 1, 30, 30]
        node._realtime_watchdog(30 + m)  # joint 4's newest is 29 < 30: tripped
        assert node.plant.braked.tolist() == [False, False, False, True, False, False]
        assert node.watchdog.trips == {"4": 30 + m} and node.counters["watchdog_trips"] == 1


def test_safe_stop_mid_run_damps_and_brakes_every_axis_and_ends_the_run(rig, tmp_path):
    r = rig(n_ticks=600)
    r.control("activate")
    for _ in range(50):
        r.tick()
    # set the arm moving: a torque pulse on joints 1, 2, 4 for 50 ticks (open loop)
    push = {0: 60.0, 1: -10.0, 3: 0.05}
    for _ in range(50):
        r.tick(override={j: tau + r.node.plant.data.qfrc_bias[j] for j, tau in push.items()})
    k0 = r.k
    v_at_stop = r.node.plant.data.qvel.copy()
    assert np.abs(v_at_stop[[0, 1, 3]]).min() > 0.3
    detected = time.monotonic_ns()
    r.control("safe_stop", reason="test: operator", nodes=["plant"], detected_ns=detected)
    st = r.last_status()["safe_stop"]
    assert st["started_tick"] == k0 and "complete_tick" not in st  # stopping
    assert st["reason"] == "test: operator" and st["detected_ns"] == detected
    assert st["stop_received_ns"] >= detected
    sent = r.sent
    r.tick()  # the joints' commands of tick k0: ignored
    r.control("safe_stop", reason="again", nodes=["plant"])  # ignored, counted
    assert r.node.counters["safe_stops_ignored"] == 1
    answered = k0
    while not r.node.done:
        r.node.on_timeout()  # what serve() does: the plant runs on by itself, a few ticks a call
        for s in r.samples[answered - r.samples[0].header.k + 1 :]:  # the joints answer them all
            for j in range(6):
                r.send(j, s.header.k, 1.0)
        answered = r.k
    k1 = r.node.k
    assert r.k == k1  # it kept publishing samples
    assert r.node.counters["commands_ignored_in_stop"] == r.sent - sent == 6 * (k1 - k0 + 1)
    st = r.last_status()["safe_stop"]
    assert r.last_status()["done"] and st["complete_tick"] == k1 and st["started_tick"] == k0
    assert st["duration_s"] == pytest.approx((k1 - k0) * SIM.period)
    assert not st["timed_out"] and st["duration_s"] < SIM.safety.stop_timeout  # all came to rest
    assert len(st["braked_tick"]) == 6 and max(st["braked_tick"]) <= k1
    assert all(k0 <= k <= k1 for k in st["braked_tick"])
    assert len(st["q_at_brake"]) == 6 and len(st["q_end"]) == 6
    assert r.last_status()["braked"] == [1, 2, 3, 4, 5, 6]
    assert np.all(np.abs(r.node.plant.data.qvel) < SIM.safety.rest_velocity)
    np.testing.assert_allclose(st["q_end"], r.node.plant.data.qpos)
    # the stop record: q, v, τ, braked per stop tick
    r.control("deactivate")
    with np.load(tmp_path / "run0" / "stop.npz") as f:
        stop = {k: f[k] for k in f.files}
    rows = k1 - k0 + 1
    assert stop["q"].shape == (math.ceil(SIM.safety.stop_timeout / SIM.period) + 10, 6)
    np.testing.assert_array_equal(stop["tick"][:rows], np.arange(k0, k1 + 1))
    assert np.all(np.isnan(stop["q"][rows:]))
    np.testing.assert_allclose(stop["v"][0], v_at_stop)
    np.testing.assert_allclose(stop["q"][rows - 1], st["q_end"])
    k3 = st["braked_tick"][2]
    q3 = stop["q"][k3 - k0 + 1 : rows, 2]
    assert len(q3) > 10 and np.max(np.abs(q3 - st["q_at_brake"][2])) < 1e-3  # joint 3 held by its brake
    assert int(stop["meta_complete_tick"]) == k1 and int(stop["meta_started_tick"]) == k0
    braked = stop["braked"][:rows]
    assert np.all(np.diff(braked, axis=0) >= 0) and np.all(braked[-1] == 1)  # once on, stays on
    assert np.all(np.isnan(stop["tau"][rows - 1 :])) and np.all(np.isfinite(stop["tau"][: rows - 1]))
    for j in (0, 1, 3):  # the pushed axes: damped (the torque opposes v) until braked
        moving = slice(0, st["braked_tick"][j] - k0)
        assert np.all(stop["tau"][moving, j] * stop["v"][moving, j] <= 0.0)
    with np.load(tmp_path / "run0" / "plant.npz") as f:
        assert np.all(np.isfinite(f["q"][: k0 + 1])) and np.all(np.isnan(f["q"][k0 + 1 :]))
        assert int(f["meta_ticks"]) == k0 + 1
    # after the stop: a safe_stop only reports, and the next configure releases everything
    r.control("safe_stop", reason="late", nodes=["plant"])
    assert r.last_status()["safe_stop"] == {"reason": "late", "note": "not active"}
    r.control("configure", label="run1", n_ticks=10, q0=r.q0.tolist())
    assert not r.node.plant.braked.any() and not r.node.stopping
    assert r.node.counters["commands_ignored_in_stop"] == 0 and "safe_stop" not in r.node.status_extra()


def test_a_safe_stop_when_not_active_only_reports(rig):
    r = rig()
    r.control("safe_stop", reason="early", nodes=["plant"])
    assert r.last_status()["safe_stop"] == {"reason": "early", "note": "not active"}
    assert r.node.state == State.INACTIVE and not r.node.stopping
    r.control("safe_stop", reason="not for me", nodes=["joint1"])
    assert r.last_status()["safe_stop"]["reason"] == "early"


def test_safe_stop_from_the_fastest_point_of_T1_under_IJC3(rig):
    """The joints' own control code (IJC3) drives T1; a safe stop at joint 2's fastest point."""
    traj = load_trajectory("T1")
    n = SIM.tick_count(traj.t_end)
    r = rig(n_ticks=n, q0=traj.q[0])
    scheme = Scheme.parse("IJC3")
    tables = traj.tables()
    joints = [JointController(j, scheme, SIM, tables[j], float(traj.q[0][j])) for j in range(6)]
    ts = np.array([SIM.tick_time(k) for k in range(n)])
    v_d2 = np.array([tables[1].evaluate(t)[1] if t >= 0 else 0.0 for t in ts])
    k_fast = int(np.argmax(np.abs(v_d2)))
    r.control("activate")
    while r.k < k_fast:
        s = r.samples[-1]
        for j, joint in enumerate(joints):
            st = joint.update(s.header.k, s.q_meas[j])
            r.send(j, s.header.k, joint.torque_command(st.tau_ijc)[0])
    v_stop = r.node.plant.data.qvel.copy()
    assert abs(v_stop[1]) > 1.5  # T1: joint 2 near 2 rad/s
    r.control("safe_stop", reason="T1 fastest", nodes=["plant"])
    while not r.node.done:
        r.node.on_timeout()
    st = r.last_status()["safe_stop"]
    assert st["duration_s"] < 0.3 and not st["timed_out"]  # 0.244 s: joint 2 from 1.9 rad/s
    assert st["brake_cause"][1] == "rest"  # joint 2 damped to rest, then braked
    assert np.all(np.abs(r.node.plant.data.qvel) < SIM.safety.rest_velocity)
    assert abs(st["q_end"][2] - st["q_at_brake"][2]) < 1e-3  # joint 3 held
    assert r.node.counters["commands_ignored_in_stop"] == 0


def test_the_stop_brakes_an_axis_that_goes_through_rest_between_two_ticks():
    plant = Plant(SIM)
    plant.reset(np.array([0.0, 0.0, 0.0, 0.0, 0.5, 0.0]))  # joint 5 (wrist pitch) loaded by gravity
    g5 = plant.data.qfrc_bias[4]
    plant.data.qvel[4] = 0.03 * np.sign(g5)  # moving up against gravity (q̈ = −bias/M): turns in ~1 ms
    plant.advance([[] for _ in range(6)], stop_from=0)
    # caught at the substep it went through rest: at the next sample it is falling at > 0.02 rad/s
    assert plant.is_braked(4)
    for _ in range(20):
        plant.advance([[] for _ in range(6)], stop_from=0)
    assert abs(plant.data.qpos[4] - 0.5) < 1e-3 and abs(plant.data.qvel[4]) < 1e-3


def test_a_pitch_axis_falling_at_the_stop_is_braked_as_driven_instead_of_sagging(rig):
    r = rig(n_ticks=200)
    r.control("activate")
    for _ in range(20):
        r.tick()
    for _ in range(5):  # joint 3's motor off for 10 ms: it starts to fall
        r.tick(override={2: 0.0})
    v3 = r.node.plant.data.qvel[2]
    assert abs(v3) > SIM.safety.rest_velocity
    r.control("safe_stop", reason="falling", nodes=["plant"])
    q3_stop = r.node.plant.data.qpos[2]
    while not r.node.done:
        r.node.on_timeout()
    st = r.last_status()["safe_stop"]
    assert st["brake_cause"][2] == "driven" and not st["timed_out"]
    assert st["braked_tick"][2] - st["started_tick"] == round(0.01 / SIM.period)  # SAG_WINDOW
    assert abs(st["q_end"][2] - q3_stop) < 0.01  # with the damping alone: ~0.9 rad/s, to the hard stop


def test_a_command_damaged_in_any_bit_never_stalls_the_lockstep_plant_nor_exceeds_a_limit(rig):
    """What bus.transports.faults' corrupt= does: one bit flipped after the version byte. A message that no
    longer decodes becomes a LOST (lockstep); one that still decodes must be filed right."""
    bits = 8 * len(encode_command(0, 0, 0.0, 0.0, 0, 0.0, 0))
    r = rig(n_ticks=bits + 10)
    r.control("activate")
    for bit in range(8, bits):
        k, j = r.k, bit % 6
        for i in range(6):
            if i != j:
                r.send(i, k, r.hold_torque(i))
        t = k * SIM.period
        data = bytearray(encode_command(j, k, t, t, time.monotonic_ns(), r.hold_torque(j), 0))
        data[bit // 8] ^= 1 << (bit % 8)
        try:
            decode(bytes(data))
            r.cmd[j].put(bytes(data))
        except ProtocolError:
            r.lose(j, k)
        assert r.k == k + 1, f"bit {bit}: the plant still waits for tick {k}"
        assert np.all(np.abs(r.node.plant.tau_held) <= r.node.plant.tau_max)
    c = r.node.counters
    assert c["corrupt_commands"] > 0 and c["stale_commands"] == 0
    assert np.all(np.abs(r.node.plant.data.qpos - r.q0) < 0.05)  # the arm survived it
