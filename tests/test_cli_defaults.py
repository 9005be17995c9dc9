"""Every CLI default is its configuration's default: the configurations built from flags left
out equal the dataclasses' own, and every default a --help text names is the value the run
takes (a default is written once, in bus/model/config.py; the help is made from it)."""

import argparse
import re

import pytest

from bus.model.config import (
    APPLY_DEADLINE_FRACTION,
    DYNAMICS_BUDGET_FRACTION,
    TORQUE_WAIT_FRACTION,
    LiveConfig,
    RealtimeKnobs,
    RuntimeConfig,
    SimConfig,
)
from bus.transports.transport import TransportConfig
from deploy.cli import build_parser, config_from_args, run_config_from_args, runtime_from_args

COMMANDS_THAT_RUN = ("reference", "run", "deploy", "faults")
RUNTIME_COMMANDS = ("run", "deploy", "faults")

#: dest → the value its help's "(default …)" must name, as the help writes it
DOCUMENTED = {
    "period": f"{SimConfig.period * 1e3:g}ms",
    "mismatch": f"{SimConfig.mismatch:.2f}",
    "mismatch_seed": str(SimConfig.mismatch_seed),
    "noise_seed": str(SimConfig.noise_seed),
    "torque_wait": f"{TORQUE_WAIT_FRACTION:g} T",
    "apply_deadline": f"{APPLY_DEADLINE_FRACTION:g} T",
    "dynamics_budget": f"{DYNAMICS_BUDGET_FRACTION:g} T",
    "sched_fifo": str(RealtimeKnobs.sched_fifo),
    "cpu_latency_us": str(RealtimeKnobs.cpu_latency_us),
    "fault_seed": str(RuntimeConfig.fault_seed),
    "max_consecutive_misses": str(RuntimeConfig.max_consecutive_misses),
    "heartbeat_period": f"{RuntimeConfig(clock='realtime').heartbeat().period * 1e3:g}ms realtime",
    "heartbeat_timeout": f"{RuntimeConfig(clock='realtime').heartbeat().timeout * 1e3:g}ms realtime",
    "tracking_error_limit": f"{RuntimeConfig.tracking_error_limit:g}",
    "live_host": LiveConfig.host,
    "live_port": str(LiveConfig.port),
    "transport": TransportConfig.backend,
}
#: defaults that are not a configuration's (the kernel's, the CLI's own), as their help names them
NOT_A_CONFIG = {"timer_slack_ns", "fieldbus", "listen", "realtime_priority", "out", "periods"}


def subparsers() -> dict[str, argparse.ArgumentParser]:
    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def _args(command: str) -> list[str]:
    return [command, "up", "--topology", "t.toml"] if command == "deploy" else [command]


@pytest.mark.parametrize("command", COMMANDS_THAT_RUN)
def test_flags_left_out_give_the_configuration_s_defaults(command):
    args = build_parser().parse_args(_args(command))
    assert config_from_args(args) == SimConfig()
    if command in RUNTIME_COMMANDS:
        assert runtime_from_args(args) == RuntimeConfig()
    if command == "run":  # the one with the bus flags
        assert run_config_from_args(args).transport == TransportConfig()


@pytest.mark.parametrize("command", sorted(subparsers()))
def test_every_default_a_help_names_is_the_configuration_s(command):
    for action in subparsers()[command]._actions:
        found = re.search(r"\(default:? ([^;,)]+)", action.help or "")
        if found is None or action.dest in NOT_A_CONFIG or action.dest == "scheme":
            continue
        assert action.dest in DOCUMENTED, f"{command} --{action.dest}: a default not checked here"
        assert found.group(1) == DOCUMENTED[action.dest], f"{command} --{action.dest}: {action.help}"


@pytest.mark.parametrize("command", COMMANDS_THAT_RUN)
def test_the_scheme_default_its_help_names_is_the_one_it_runs(command):
    parser = subparsers()[command]
    (scheme,) = [a for a in parser._actions if a.dest == "scheme"]
    assert scheme.help.endswith(f"default {scheme.default}")
    assert build_parser().parse_args(_args(command)).scheme == scheme.default
