"""The layout of the telemetry files the roles send at deactivate (TELEMETRY, bus.wire.messages):
field → the shape of one row, each file n_ticks rows (bus.node.Recorder). The dynamics server
writes its file with this layout and the supervisor reads it, and stands in for a lost one
with it (supervisor.telemetry): NaN for a value, -1 for a time (a field ending in _ns).
"""

#: the dynamics server's file, per tick k: τ(k) and its inertial / velocity / gravity parts
#: (N·m, six joints), the inputs q (rad) and v̂ (rad/s) it was computed at, each joint state's
#: hop latency, and when the six were complete, τ(k) published, and the compute took
#: (CLOCK_MONOTONIC ns; compute_ns a duration)
DYNAMICS_FIELDS: dict[str, tuple[int, ...]] = {
    "tau": (6,),
    "q": (6,),
    "v_hat": (6,),
    "tau_inertial": (6,),
    "tau_velocity": (6,),
    "tau_gravity": (6,),
    "state_latency_ns": (6,),
    "complete_ns": (),
    "publish_ns": (),
    "compute_ns": (),
}
