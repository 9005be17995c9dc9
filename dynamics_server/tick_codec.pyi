"""Types of dynamics_server.tick_codec (compiled from tick_codec.pyx)."""

from collections.abc import Callable
from typing import Any

import numpy as np

STATE_SIZE: int
TORQUE_SIZE: int
NOT_STATE: int
NO_SLOT: int
FILED: int
COMPLETE: int

class TickSlot:
    inputs: np.ndarray
    q: np.ndarray
    v: np.ndarray
    u: np.ndarray
    mask: int
    sim_time: float
    sample_time: float
    latency_ns: list[int]
    def __init__(self) -> None: ...
    def reset(self, sample_time: float) -> None: ...

class StateFiler:
    slots: dict[int, TickSlot]
    tick: int
    sample_time: float
    def __init__(self, slots: dict[int, TickSlot], state_tag: int, latency_not_measured: int) -> None: ...
    def file(self, payload: bytes, recv_ns: int) -> int: ...

class TorqueEncoder:
    def __init__(self, version: int, kind: int, all_joints: int) -> None: ...
    def encode(
        self, k: int, sample_time: float, sim_time: float, send_ns: int, tau: np.ndarray, compute_ns: int
    ) -> bytes: ...
    def send_to(
        self,
        key: bytes,
        queues: tuple[int, ...],
        receivers: tuple[tuple[str, str], ...],
        count_drop: Callable[[str, str], None],
    ) -> None: ...
    def send(self) -> None: ...

class StateInbox:
    taken: int
    def __init__(
        self,
        filer: StateFiler,
        node: Any,
        active: Any,
        lock: Any,
        compute: Callable[[int, int], None],
        inbox: int,
        message_size: int,
        dispatch: Callable[[bytes], None],
        state_stem: bytes,
    ) -> None: ...
    def receive(self, timeout: float) -> bool | None: ...
