"""RunConfig (deploy/run_config.py): config.json round-trips exactly; a run-config TOML reads its
tables (and the older SimConfig-only form); every error names the file, the table and the key;
flags given on the command line override the file (deploy/flags.py)."""

import json

import pytest

from bus.model.config import ConfigError, LiveConfig, RealtimeKnobs, RuntimeConfig, SafetyConfig, SimConfig
from bus.transports.transport import TransportConfig
from deploy.cli import build_parser, run_config_from_args
from deploy.flags import RUNTIME_FLAGS, SIM_FLAGS
from deploy.run_config import RunConfig

FULL = RunConfig(
    sim=SimConfig(period=0.001, stuck_encoders={"3": 0.5}, safety=SafetyConfig(watchdog_ticks=4)),
    runtime=RuntimeConfig(
        clock="realtime",
        torque_wait=0.0007,
        links={"fieldbus": "zenoh", "wiring": "mq"},
        faults={"fieldbus": {"drop": 0.05}},
        process_faults=[{"action": "kill", "node": "joint3", "at": 1.0}],
        knobs=RealtimeKnobs(cpu_affinity={"joints": [1]}, cpu_latency_us=None),
        live=LiveConfig(enabled=True, port=9001),
    ),
    transport=TransportConfig(connect=("tcp/127.0.0.1:7447",), express=False),
    placement={"plant": "rig", "supervisor": "desk"},
    figures=False,
)


@pytest.mark.parametrize("run", [RunConfig(), FULL], ids=["defaults", "full"])
def test_config_json_round_trips_exactly(run, tmp_path):
    text = run.to_json()
    assert RunConfig.from_json(text) == run
    assert RunConfig.from_json(text).to_json() == text
    (tmp_path / "config.json").write_text(text)
    assert RunConfig.load(tmp_path / "config.json") == run


def test_an_older_config_json_without_transport_still_loads(tmp_path):
    path = tmp_path / "config.json"
    path.write_text(
        json.dumps({"sim": SimConfig().to_dict(), "runtime": {}, "placement": {}, "figures": True})
    )
    assert RunConfig.load(path) == RunConfig()


def test_a_toml_reads_its_tables_and_the_older_sim_only_form(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text(
        "figures = false\n[sim]\nperiod = 0.001\n[sim.kalman]\njerk_psd = 5\n"
        '[runtime]\nclock = "realtime"\ntracking_error_limit = 0.5\n[runtime.links]\nwiring = "mq"\n'
        "[runtime.knobs]\nsched_fifo = 0\n[transport]\nexpress = false\n"
    )
    run = RunConfig.from_toml(path)
    assert run.sim.period == 0.001 and run.sim.kalman.jerk_psd == 5.0 and not run.figures
    assert run.runtime.clock == "realtime" and run.runtime.tracking_error_limit == 0.5
    assert run.runtime.links == {"fieldbus": "auto", "wiring": "mq"} and run.runtime.knobs.sched_fifo == 0
    assert run.transport == TransportConfig(express=False)
    old = tmp_path / "old.toml"
    old.write_text("period = 0.001\n[kalman]\njerk_psd = 5\n")
    assert RunConfig.from_toml(old) == RunConfig(sim=SimConfig.from_toml(old))


@pytest.mark.parametrize(
    "text, fragments",
    [
        ("[sim]\nperiodd = 0.001\n", ["[sim]", "unknown keys periodd"]),
        ("[simulation]\nperiod = 0.001\n", ["unknown keys simulation"]),
        ("[runtime.knobs]\ngc_mod = 'freeze'\n", ["[runtime.knobs]", "gc_mod"]),
        ('[sim]\nperiod = "2ms"\n', ["[sim]", "period = '2ms'", "a number"]),
        ("[runtime]\nmax_consecutive_misses = 1.5\n", ["[runtime]", "max_consecutive_misses", "an integer"]),
        ("[runtime.live]\nenabled = 1\n", ["[runtime.live]", "enabled", "true or false"]),
        ("[sim]\nperiod = 5.0\n", ["[sim]", "period = 5.0", "[0.0001, 1]"]),
        ("[runtime]\nclock = 'wall'\n", ["[runtime]", "clock"]),
        ("[transport]\nbackend = 'carrier-pigeon'\n", ["[transport]", "carrier-pigeon"]),
        ("[sim\n", ["run.toml"]),
    ],
)
def test_every_error_names_the_file_the_table_and_the_key(tmp_path, text, fragments):
    path = tmp_path / "run.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        RunConfig.from_toml(path)
    message = str(err.value)
    assert message.startswith(str(path)) and "\n" not in message, message
    for fragment in fragments:
        assert fragment in message, message


def test_a_bad_config_json_names_the_file(tmp_path):
    path = tmp_path / "config.json"
    path.write_text(json.dumps({"runtime": {"fault_seed": -1}}))
    with pytest.raises(ConfigError, match=r"config.json: \[runtime\] fault_seed = -1"):
        RunConfig.load(path)


def test_flags_given_override_the_file_and_flags_left_out_keep_it(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text(
        "[sim]\nperiod = 0.001\nmismatch_seed = 7\n"
        '[runtime]\nclock = "realtime"\ntracking_error_limit = 0.5\n[transport]\nexpress = false\n'
    )
    args = build_parser().parse_args(
        ["run", "--config", str(path), "--tracking-limit", "0.25", "--period", "2ms"]
    )
    run = run_config_from_args(args)
    assert run.sim.period == 0.002 and run.sim.mismatch_seed == 7  # given; the file's
    assert run.runtime.clock == "realtime" and run.runtime.tracking_error_limit == 0.25
    assert run.transport.express is False
    args = build_parser().parse_args(["run", "--config", str(path), "--clock", "lockstep"])
    assert run_config_from_args(args).runtime.clock == "lockstep"


def test_every_flag_of_the_table_reaches_its_field():
    argv = [
        "run",
        *("--period", "1ms", "--mismatch", "0.2", "--mismatch-seed", "3", "--noise-seed", "4"),
        *("--no-quantization", "--velocity-sensor", "--clock", "realtime", "--torque-wait", "0.5ms"),
        *("--apply-deadline", "0.8ms", "--dynamics-budget", "0.4ms", "--gc", "freeze", "--sched-fifo", "5"),
        *("--timer-slack-ns", "1000", "--cpu-latency-us", "off", "--fault-seed", "9", "--max-misses", "3"),
        *("--heartbeat-timeout", "300ms", "--tracking-limit", "0.75", "--fieldbus", "zenoh"),
        *("--wiring", "mq", "--live", "--live-host", "0.0.0.0", "--live-port", "9002"),
    ]
    run = run_config_from_args(build_parser().parse_args(argv))
    assert run.sim == SimConfig(
        period=0.001, mismatch=0.2, mismatch_seed=3, noise_seed=4, encoder_bits=0, velocity_sensor=True
    )
    assert run.runtime == RuntimeConfig(
        clock="realtime",
        torque_wait=0.0005,
        apply_deadline=0.0008,
        dynamics_budget=0.0004,
        knobs=RealtimeKnobs(gc_mode="freeze", sched_fifo=5, timer_slack_ns=1000, cpu_latency_us=None),
        fault_seed=9,
        max_consecutive_misses=3,
        heartbeat_timeout=0.3,
        tracking_error_limit=0.75,
        links={"fieldbus": "zenoh", "wiring": "mq"},
        live=LiveConfig(enabled=True, host="0.0.0.0", port=9002),
    )
    assert len({f.option for f in SIM_FLAGS + RUNTIME_FLAGS}) == len(SIM_FLAGS + RUNTIME_FLAGS)


def test_exact_model_wins_over_mismatch_and_period_caps_the_substep():
    args = build_parser().parse_args(["reference", "--mismatch", "0.3", "--exact-model", "--period", "0.2ms"])
    sim = run_config_from_args(args).sim
    assert sim.mismatch == 0.0 and sim.period == sim.physics_substep == 0.0002


def test_the_config_help_states_the_precedence():
    help_text = build_parser()._subparsers._group_actions[0].choices["run"].format_help()  # type: ignore[union-attr]
    assert "a flag given on the command line overrides the file" in " ".join(help_text.split())
