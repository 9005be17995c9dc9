"""`ddarm reference` as a user runs it: a subprocess, its exit code, its outputs."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from supervisor.report import read_mcap

ROOT = Path(__file__).resolve().parent.parent


def ddarm(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "deploy.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def test_reference_json_summary_run_dir_and_provenance(tmp_path):
    out = ddarm(
        "reference", "--trajectory", "T1", "--scheme", "CT3,RCT3,IJC3", "--out", str(tmp_path), "--json"
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["trajectory"] == "T1"
    assert [s["scheme"] for s in summary["schemes"]] == ["CT3", "RCT3", "IJC3"]
    for s in summary["schemes"]:
        assert len(s["max_pos_error"]) == 6 and len(s["max_vel_error"]) == 6
        assert len(s["saturation_counts"]) == 6
    run_dir = Path(summary["run_dir"])
    assert json.loads((run_dir / "summary.json").read_text()) == summary
    prov = json.loads((run_dir / "provenance.json").read_text())
    assert prov["config"]["period"] == 0.002 and prov["seeds"]["mismatch_seed"] == 0
    assert len(prov["estimated_model"]["links"]) == 6
    assert prov["git_commit"] and prov["packages"]["mujoco"]
    runs = read_mcap(run_dir / "timeseries.mcap")
    assert set(runs) == {"CT3", "RCT3", "IJC3"}
    ct3 = runs["CT3"]
    assert ct3["tau"].shape[1] == 6 and ct3.t[0] < 0 <= ct3.t[-1]
    figures = {p.name for p in (run_dir / "figures").glob("*.png")}
    for name in (
        "fig02_desired_joint2.png",
        "fig03_position_tracking_CT3.png",
        "fig13_pos_error_joint3.png",
        "fig17_torque_joint3.png",
        "fig20_torque_components_CT3_joint3.png",
    ):
        assert name in figures


def test_reference_prints_table_with_paper_numbers(tmp_path):
    out = ddarm("reference", "--scheme", "CT3,IJC3", "--out", str(tmp_path), "--no-figures")
    assert out.returncode == 0, out.stderr
    assert "CT3" in out.stdout and "IJC3" in out.stdout and "0.022" in out.stdout  # paper's CT3 joint 1
    assert "run directory:" in out.stdout


BAD_FILES = {
    "unreadable.toml": ("[[waypoint]\nt = 1", "unreadable.toml"),
    "missing_q.toml": ("[[waypoint]]\nt = 0.5\n", "waypoint 1"),
    "not_numeric.toml": ('[[waypoint]]\nt = 0.5\nq = [0, "a", 0, 0, 0, 0]\n', "waypoint 1"),
    "nan.toml": ("[[waypoint]]\nt = 0.5\nq = [0, nan, 0, 0, 0, 0]\n", "waypoint 1"),
    "not_increasing.toml": (
        "[[waypoint]]\nt = 1.0\nq = [0, 0, 0, 0, 0, 0]\n[[waypoint]]\nt = 1.0\nq = [0, 0.1, 0, 0, 0, 0]\n",
        "waypoint 2",
    ),
    "out_of_range.toml": (
        "[[waypoint]]\nt = 0.5\nq = [0, 0, 0, 0, 0, 0]\n[[waypoint]]\nt = 3.0\nq = [0, 0, 2.9, 0, 0, 0]\n",
        "waypoint 2",
    ),
    "blend_too_long.toml": (
        "blend = 0.5\n[[waypoint]]\nt = 0.5\nq = [0, 0, 0, 0, 0, 0]\n"
        "[[waypoint]]\nt = 0.8\nq = [0, 0.1, 0, 0, 0, 0]\n",
        "waypoint",
    ),
    "too_fast.toml": (
        "[[waypoint]]\nt = 0.5\nq = [0, 0, 0, 0, 0, 0]\n[[waypoint]]\nt = 0.8\nq = [0, 1.0, 0, 0, 0, 0]\n",
        "10",
    ),
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_bad_trajectory_file_gives_one_clear_line_and_nonzero_exit(tmp_path, name):
    text, expected = BAD_FILES[name]
    path = tmp_path / name
    path.write_text(text)
    out = ddarm("reference", "--trajectory", str(path), "--scheme", "CT3", "--out", str(tmp_path), timeout=60)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], out.stderr
    assert not list(tmp_path.glob("*reference*")), "no run directory for a rejected file"


def test_missing_file_and_unknown_scheme_are_clear_errors(tmp_path):
    out = ddarm("reference", "--trajectory", str(tmp_path / "nope.toml"), timeout=60)
    assert out.returncode == 2 and "nope.toml" in out.stderr and "Traceback" not in out.stderr
    out = ddarm("reference", "--scheme", "CT4", timeout=60)
    assert out.returncode == 2 and "CT4" in out.stderr and "Traceback" not in out.stderr


SATURATING = (
    "[[waypoint]]\nt = 0.5\nq = [0, 0, 0, 0, 0, 0]\n[[waypoint]]\nt = 1.5\nq = [1.7, 1.7, 0, 0, 0, 0]\n"
)


def test_saturating_trajectory_refused_unless_allowed(tmp_path):
    path = tmp_path / "fast.toml"
    path.write_text(SATURATING)
    out = ddarm("reference", "--trajectory", str(path), "--scheme", "CT3", "--out", str(tmp_path), timeout=60)
    assert out.returncode == 3 and "joint 2" in out.stderr and "--allow-saturation" in out.stderr
    out = ddarm(
        "reference",
        "--trajectory",
        str(path),
        "--scheme",
        "CT3",
        "--out",
        str(tmp_path),
        "--allow-saturation",
        "--json",
        "--no-figures",
    )
    assert out.returncode == 0, out.stderr
    assert "warning: joint 2" in out.stderr
    summary = json.loads(out.stdout)
    assert summary["saturation_warnings"] and summary["saturation_counts"][1] > 0
