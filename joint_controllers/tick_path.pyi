"""Type stub of the compiled joint_controllers/tick_path.pyx (its docstrings say what each does)."""

from array import array
from collections.abc import Callable
from typing import Any

SAMPLE_SIZE: int
STATE_SIZE: int
TORQUE_SIZE: int
COMMAND_SIZE: int

class TickPath:
    armed: bool
    def __init__(
        self,
        node: Any,
        active: Any,
        joint: int,
        inbox: int,
        message_size: int,
        dispatch: Callable[[bytes], None],
        sample_key: bytes,
        torque_key: bytes,
        sample_tag: int,
        torque_tag: int,
        state_key: bytes,
        state_drop: tuple[str, str],
        state_tag: int,
        command_key: bytes,
        command_drop: tuple[str, str],
        command_tag: int,
        count_drop: Callable[[str, str], None],
    ) -> None: ...
    def arm(
        self,
        state_queue: int,
        command_queue: int,
        base: int,
        n_ticks: int,
        settle_ticks: int,
        period: float,
        piece: tuple[float, float, float, tuple[float, ...] | None, tuple[float, float, float]],
        x: array[float],
        gain: tuple[float, float, float],
        T: float,
        half_T2: float,
        accel_law: int,
        kp: float,
        kv: float,
        tau_max: float,
        state_latency: float,
        command_latency: float,
        yields: bool,
    ) -> None: ...
    def disarm(self) -> None: ...
    def receive(self, timeout: float) -> bool | None: ...
