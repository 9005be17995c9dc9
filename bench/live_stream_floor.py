"""The live view's floor: a Foxglove WebSocket server streaming what `ddarm run --live` streams,
with no code of ddarm's (foxglove-sdk and json only), for bench/shortest_period.py --live.

Per frame at --rate Hz (the live view's 50): four JSON records of the live view's sizes (/plant,
/joints, /latency, /deadline_misses: six-joint arrays of floats) and one FrameTransforms of six
links; at 10 Hz three small JSON records (/health, /safe_stop, /run); at 1 Hz nothing more (the
scene is resent once a second by the live view: left out, a few hundred bytes). The process
sleeps between frames as the supervisor's callback thread does, and runs SCHED_FIFO at
--sched-fifo when given (as the floor's other processes). It runs until its stdin closes.

Usage: .venv/bin/python bench/live_stream_floor.py --port P [--rate 50] [--sched-fifo 10]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", type=int, required=True, help="where the server listens (127.0.0.1)")
    p.add_argument("--rate", type=float, default=50.0, help="frames per second (default %(default)s)")
    p.add_argument("--sched-fifo", type=int, default=0, help="SCHED_FIFO priority (0: the normal scheduler)")
    args = p.parse_args(argv)
    if args.sched_fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.sched_fifo))
        except PermissionError:
            pass
    import foxglove
    from foxglove.channels import FrameTransformsChannel
    from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Timestamp, Vector3

    context = foxglove.Context()
    server = foxglove.start_server(name="floor", host="127.0.0.1", port=args.port, context=context)
    frame_topics = ("/plant", "/joints", "/latency", "/deadline_misses")
    slow_topics = ("/health", "/safe_stop", "/run")
    channels = {
        t: foxglove.Channel(t, schema={"type": "object"}, context=context) for t in frame_topics + slow_topics
    }
    transforms = FrameTransformsChannel("/tf", context=context)
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    print("listening", flush=True)
    period = 1.0 / args.rate
    due, k = time.monotonic(), 0
    while not stop.is_set():
        due += period
        time.sleep(max(0.0, due - time.monotonic()))
        k += 1
        now = time.time_ns()
        six = [0.1 * math.sin(k / 50 + j) for j in range(6)]
        records = {
            "/plant": {"k": k, "t": k * period, "q": six, "v": six, "tau": six, "braked": [False] * 6},
            "/joints": {
                "k": k,
                "t": k * period,
                **{f: six for f in ("q", "q_d", "error", "v_hat", "tau")},
                "saturated": [False] * 6,
                "fallback": [False] * 6,
                "deadline_misses": [0] * 6,
            },
            "/latency": {
                "k": k,
                "t": k * period,
                **{f"{h}_us": six for h in ("sample", "state", "torque", "command")},
            },
            "/deadline_misses": {
                "k": k,
                "t": k * period,
                "joint_fallbacks": [0] * 6,
                "late_at_plant": 0,
                "total": 0,
            },
        }
        for topic, record in records.items():
            if channels[topic].has_sinks():
                channels[topic].log(json.dumps(record).encode(), log_time=now)
        if transforms.has_sinks():
            stamp = Timestamp(now // 1_000_000_000, now % 1_000_000_000)
            transforms.log(
                FrameTransforms(
                    transforms=[
                        FrameTransform(
                            timestamp=stamp,
                            parent_frame_id="world" if j == 0 else f"link{j}",
                            child_frame_id=f"link{j + 1}",
                            translation=Vector3(x=0.0, y=0.0, z=0.1),
                            rotation=Quaternion(x=0.0, y=0.0, z=math.sin(six[j] / 2), w=math.cos(six[j] / 2)),
                        )
                        for j in range(6)
                    ]
                ),
                log_time=now,
            )
        if k % max(1, round(args.rate / 10)) == 0:
            for topic in slow_topics:
                if channels[topic].has_sinks():
                    channels[topic].log(
                        json.dumps({"k": k, "state": "active", "nodes": {}}).encode(), log_time=now
                    )
    server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
