"""Types of dynamics_server.tick_codec (compiled from tick_codec.pyx)."""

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
