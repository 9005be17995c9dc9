"""Helpers shared by the tests that start ddarm processes."""

import subprocess


def ddarm_processes_with(marker: str) -> list[str]:
    """`pgrep -af ddarm` lines whose command line contains marker (e.g. a run's folder)."""
    out = subprocess.run(["pgrep", "-af", "ddarm"], capture_output=True, text=True, timeout=10)
    return [line for line in out.stdout.splitlines() if marker in line and "pgrep" not in line]
