"""Every config value and flag is checked before any process starts: a number must be finite and
inside its documented range, a seed a non-negative integer; the error is one line naming the
file (when there is one), the field and the allowed range, and nothing is started or written.
(Trajectory files: tests/test_trajectory.py; topology files: tests/test_deploy.py; messages:
tests/test_fuzz.py.)"""

import subprocess
import sys

import pytest

from bus.model.config import ConfigError, RuntimeConfig, SimConfig

BAD_CONFIG = {  # TOML line → what the one-line error must name
    "period = inf": ["period = inf", "[0.0001, 1]"],
    "period = 1e-9": ["period = 1e-09", "[0.0001, 1]"],
    "settle_time = nan": ["settle_time = nan", "finite"],
    "tail_time = -1.0": ["tail_time", "[0, 60]"],
    "encoder_bits = 70": ["encoder_bits = 70", "[0, 32]"],
    "encoder_bits = 1.5": ["encoder_bits", "an integer"],
    "mismatch = nan": ["mismatch", "finite"],
    "mismatch_seed = -1": ["mismatch_seed = -1", "[0, 4.29497e+09]"],
    "noise_seed = 1e30": ["noise_seed", "an integer"],
    "velocity_noise_std = inf": ["velocity_noise_std", "finite"],
    "compute_delay = nan": ["compute_delay", "finite"],
    "[kalman]\njerk_psd = inf": ["kalman.jerk_psd", "finite"],
    "[safety]\nwatchdog_ticks = 1e9": ["safety.watchdog_ticks", "an integer"],
}

BAD_RUNTIME = {
    "heartbeat_timeout": (float("inf"), "[0.001, 3600]"),
    "tracking_error_limit": (float("inf"), "[1e-06, 1e+09]"),
    "max_consecutive_misses": (0, "[1, 2.14748e+09]"),
    "torque_wait": (float("nan"), "[1e-06, 10]"),
    "lockstep_timeout": (float("inf"), "[0.001, 86400]"),
    "fault_seed": (-1, "[0, 4.29497e+09]"),
    "timeout_scale": (float("nan"), "[1, 10000]"),
}


@pytest.mark.parametrize("line", list(BAD_CONFIG), ids=list(BAD_CONFIG))
def test_a_bad_config_value_is_one_line_naming_the_file_field_and_range(tmp_path, line):
    path = tmp_path / "bad.toml"
    path.write_text(line + "\n")
    with pytest.raises(ConfigError) as err:
        SimConfig.from_toml(path)
    message = str(err.value)
    assert "\n" not in message and message.startswith(str(path)), message
    for fragment in BAD_CONFIG[line]:
        assert fragment in message, message


@pytest.mark.parametrize("field", list(BAD_RUNTIME), ids=list(BAD_RUNTIME))
def test_a_bad_runtime_value_is_refused_naming_its_range(field):
    value, allowed = BAD_RUNTIME[field]
    with pytest.raises(ConfigError) as err:
        RuntimeConfig(**{field: value})
    assert field in str(err.value) and allowed in str(err.value), str(err.value)


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    "flags, fragment",
    [
        (["--period", "1e-9"], "period = 1e-09"),
        (["--mismatch-seed", "-1"], "mismatch_seed = -1"),
        (["--tracking-limit", "inf"], "tracking_error_limit = inf"),
        (["--heartbeat-timeout", "nan"], "argument --heartbeat-timeout: not a duration"),  # argparse's
        (["--max-misses", "0"], "max_consecutive_misses = 0"),
    ],
)
def test_a_bad_flag_stops_ddarm_run_before_anything_starts(tmp_path, flags, fragment):
    out = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "run", "--scheme", "CT3", "--out", str(tmp_path), *flags],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2, out
    assert fragment in out.stderr.splitlines()[-1] and "Traceback" not in out.stderr, out.stderr
    assert not list(tmp_path.iterdir())  # no run directory, no process
