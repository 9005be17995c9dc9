"""The exit codes of `ddarm` and of each role process: one name per outcome."""

from __future__ import annotations

from enum import IntEnum


class ExitCode(IntEnum):
    """What a `ddarm` command (or a role process) ending with this code means."""

    OK = 0  #: done; a run completed every scheme
    RUN_FAILED = 1  #: a run or a command failed (the message names the node and the step)
    BAD_INPUT = 2  #: a bad flag, file or value; nothing was started
    NEEDS_SATURATION = 3  #: the trajectory needs more torque than the limits (see --allow-saturation)
    SAFE_STOP = 4  #: the supervisor stopped the arm safely (summary.json says why)
    INTERRUPTED = 130  #: Ctrl-C (128 + SIGINT), the run stopped and its processes reaped

    @classmethod
    def of_run(cls, summary: dict) -> ExitCode:
        """A finished run's code, from its summary.json: SAFE_STOP if the arm was stopped safely."""
        return cls.SAFE_STOP if summary.get("outcome") == "safe_stop" else cls.OK
