"""Assemble a distributed run from the nodes' telemetry, and its latency and deadline figures.

Each node sends, at deactivate, one file per run over the bus (TELEMETRY, bus.node.RoleNode);
the supervisor stores it as <telemetry>/<label>/{plant,dynamics,jointN}.npz (`store_telemetry`;
see each role's node module for its fields). From them:

  - the same per-tick series as the in-process reference (supervisor.evaluation.SERIES), so the
    two are scored and compared by the same code;
  - latency per hop, from the receiver's arrival time minus the sender's send time (both
    CLOCK_MONOTONIC; valid on one host), in µs:
        sample             plant → joint             (SAMPLE)
        state              joint → dynamics server   (JOINT_STATE)
        torque             dynamics server → joint   (TORQUE)
        command            joint → plant             (COMMAND)
        dynamics_compute   six inputs complete → τ(k) published, in the dynamics server
        sample_to_applied  sample k published → τ_j(k) taken into the amplifier
  - message counts per hop, and deadline misses: joint fallbacks (no τ(k) by torque_wait),
    commands late at the plant (after apply_deadline), dynamics budget misses, host overruns.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from bus.model.config import RuntimeConfig, Scheme, SimConfig
from bus.wire.messages import LATENCY_NOT_MEASURED, TelemetryMsg
from bus.wire.records import DYNAMICS_FIELDS
from supervisor.evaluation import SERIES, SchemeRun
from supervisor.trajectory import Trajectory


def store_telemetry(msg: TelemetryMsg, telemetry_dir: str | Path) -> Path:
    """Write a received TELEMETRY file to telemetry_dir/label/file (atomically: a reader never
    sees half a file); returns its path. Names are plain (bus.wire.messages.decode checks them)."""
    folder = Path(telemetry_dir) / msg.label
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / msg.file
    partial = path.with_name(f".{msg.file}.{msg.node}.part")
    partial.write_bytes(msg.data)
    partial.replace(path)
    return path


HOP_NAMES = ("sample", "state", "torque", "command", "dynamics_compute", "sample_to_applied")


def percentiles_us(ns: np.ndarray) -> dict[str, float]:
    """p50, p90, p99, p999 and max of nanosecond samples (negative = missing), in µs."""
    x = np.asarray(ns, dtype=float).ravel()
    x = x[x >= 0] / 1e3
    if x.size == 0:
        return {
            "p50": float("nan"),
            "p90": float("nan"),
            "p99": float("nan"),
            "p999": float("nan"),
            "max": float("nan"),
            "n": 0,
        }
    p = np.percentile(x, [50, 90, 99, 99.9])
    return {
        "p50": round(float(p[0]), 1),
        "p90": round(float(p[1]), 1),
        "p99": round(float(p[2]), 1),
        "p999": round(float(p[3]), 1),
        "max": round(float(x.max()), 1),
        "n": int(x.size),
    }


def histogram(ns: np.ndarray) -> dict[str, list[float]]:
    """A log-spaced histogram (1 µs .. 10 s, 20 bins per decade) of nanosecond samples."""
    x = np.asarray(ns, dtype=float).ravel()
    x = x[x >= 0] / 1e3
    edges = np.logspace(0, 7, 141)
    counts, _ = np.histogram(np.clip(x, edges[0], edges[-1]), bins=edges)
    return {"edges_us": [round(float(e), 3) for e in edges], "counts": counts.astype(int).tolist()}


def can_counters(files: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, int]]:
    """Per node, its CAN links' frame counters (meta_can_<link>_<counter>; see bus.can.frames),
    as counted by the end of this scheme's run (cumulative over a process's life)."""
    out: dict[str, dict[str, int]] = {}
    for node, f in files.items():
        counters = {k[len("meta_can_") :]: int(f[k]) for k in f if k.startswith("meta_can_")}
        if counters:
            out[node] = counters
    return out


def _missing_like(a: np.ndarray) -> np.ndarray:
    return np.full(a.shape, -1 if a.dtype.kind == "i" else np.nan, dtype=a.dtype)


def load_node_files(folder: Path) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for path in sorted(folder.glob("*.npz")):
        with np.load(path) as f:
            out[path.stem] = {k: f[k] for k in f.files}
    return out


def hop_samples(
    files: dict[str, dict[str, np.ndarray]], uses_dynamics: bool, offsets_ns: dict[str, int] | None = None
) -> dict[str, np.ndarray]:
    """Raw latency samples (ns) of each hop of one run.

    offsets_ns: node → its clock's offset from the supervisor's (measured by round trips) for
    nodes on other hosts; a hop's latency is then (recv − offset_receiver) − (send − offset_sender).
    Nodes not in it share the supervisor's clock (offset 0)."""
    off = offsets_ns or {}
    joints = [files[f"joint{j}"] for j in range(1, 7)]
    plant = files["plant"]

    def corrected(lat: np.ndarray, sender: str | list[str], receiver: str | list[str]) -> np.ndarray:
        s = np.array([off.get(n, 0) for n in sender]) if isinstance(sender, list) else off.get(sender, 0)
        r = (
            np.array([off.get(n, 0) for n in receiver])
            if isinstance(receiver, list)
            else off.get(receiver, 0)
        )
        return np.where(lat >= 0, lat - r + s, -1) if off else lat

    names = [f"joint{j}" for j in range(1, 7)]
    hops = {
        "sample": corrected(np.stack([jf["sample_latency_ns"] for jf in joints], axis=1), "plant", names),
        "command": corrected(plant["cmd_latency_ns"], names, "plant"),
        "sample_to_applied": np.where(
            plant["applied_ns"] >= 0, plant["applied_ns"] - plant["publish_ns"][:, None], -1
        ),
    }
    if uses_dynamics:
        dyn = files["dynamics"]
        hops["state"] = corrected(dyn["state_latency_ns"], names, "dynamics")
        hops["torque"] = corrected(
            np.stack([jf["torque_latency_ns"] for jf in joints], axis=1), "dynamics", names
        )
        hops["dynamics_compute"] = np.where(
            dyn["publish_ns"] >= 0, dyn["publish_ns"] - dyn["complete_ns"], -1
        )
    return hops


def assemble(
    folder: Path,
    scheme: Scheme,
    trajectory: Trajectory,
    sim: SimConfig,
    runtime: RuntimeConfig,
    offsets_ns: dict[str, int] | None = None,
    allow_missing: bool = False,
    until_tick: int | None = None,
) -> tuple[SchemeRun, dict[str, Any], dict[str, np.ndarray]]:
    """(SchemeRun, statistics, raw hop samples) of the run whose telemetry is in `folder`.

    allow_missing: a run ended by a safe stop may lack a lost node's file; its series are then
    missing (NaN, and -1 for times) instead of an error. The plant's file is always needed.
    until_tick: keep ticks before it only (a safe stop's first tick: what the nodes did while
    the plant stopped the arm is not the scheme's)."""
    files = _load_run_files(folder, until_tick)
    missing = _missing_nodes(files, scheme)
    if missing and allow_missing and "plant" in files:
        _fill_missing(files, missing)
        missing = [n for n in missing if n not in files]
    if missing:
        raise FileNotFoundError(f"{folder}: no telemetry from {', '.join(missing)}")
    run = _scheme_run(files, scheme, trajectory, sim)
    hops = hop_samples(files, scheme.uses_dynamics_server, offsets_ns)
    return run, _statistics(files, hops, scheme, sim, runtime), hops


def _load_run_files(folder: Path, until_tick: int | None) -> dict[str, dict[str, np.ndarray]]:
    """The nodes' files of `folder` (stop.npz aside), each per-tick array cut to its first
    `until_tick` rows (None: all); an array is per tick if its length is the plant's rows."""
    files = load_node_files(folder)
    files.pop("stop", None)  # the plant's safe-stop record (stop.npz) is not a node
    if until_tick is not None and "plant" in files:
        rows = files["plant"]["q"].shape[0]
        files = {
            name: {k: (v[:until_tick] if v.ndim and v.shape[0] == rows else v) for k, v in f.items()}
            for name, f in files.items()
        }
    return files


def _missing_nodes(files: dict[str, dict[str, np.ndarray]], scheme: Scheme) -> list[str]:
    """The nodes the scheme runs (plant, joint1-6, the dynamics server if it uses one) without
    a file."""
    missing = [n for n in ("plant", *(f"joint{j}" for j in range(1, 7))) if n not in files]
    if scheme.uses_dynamics_server and "dynamics" not in files:
        missing.append("dynamics")
    return missing


def _fill_missing(files: dict[str, dict[str, np.ndarray]], missing: list[str]) -> None:
    """Stand-ins, in place, for the missing nodes' files: a joint's shaped like a present joint's
    (NaN, -1 for integers; none if no joint's file came), the dynamics server's NaN torques and
    -1 times, as many rows as the plant's."""
    n_rows = files["plant"]["q"].shape[0]
    for name in missing:
        like = next((f for n, f in files.items() if n.startswith("joint")), None)
        if name.startswith("joint") and like is not None:
            files[name] = {k: _missing_like(v) for k, v in like.items() if not k.startswith("meta_")}
        elif name == "dynamics":
            files[name] = {
                f: np.full((n_rows, *shape), -1 if f.endswith("_ns") else np.nan)
                for f, shape in DYNAMICS_FIELDS.items()
            }


def _stack(files: dict[str, dict[str, np.ndarray]], name: str) -> np.ndarray:
    """(n, 6): field `name` of joint1..joint6's files side by side."""
    return np.stack([files[f"joint{j}"][name] for j in range(1, 7)], axis=1)


def _scheme_run(
    files: dict[str, dict[str, np.ndarray]], scheme: Scheme, trajectory: Trajectory, sim: SimConfig
) -> SchemeRun:
    """The run's SERIES per tick: the plant's q, v, q_meas, τ; the joints' v̂, u, saturated,
    fallback; q_d, v_d, a_d of the trajectory at the tick times t_k = sim.tick_time(k); the
    torque terms of the dynamics server (CT, RCT) or the joints' τ_ijc as tau_inertial (IJC)."""
    plant = files["plant"]
    n = plant["q"].shape[0]
    series = {name: np.zeros((n, 6)) for name in SERIES}
    series["q"], series["v"], series["q_meas"], series["tau"] = (
        plant["q"],
        plant["v"],
        plant["q_meas"],
        plant["tau"],
    )
    for name in ("v_hat", "u", "saturated", "fallback"):
        series[name] = _stack(files, name)
    # Desired values from the trajectory itself, by the same evaluator and tick times the joints
    # use (so identical in lockstep, and defined even where a realtime joint missed a sample).
    t = np.array([sim.tick_time(int(i)) for i in range(n)])
    for j, table in enumerate(trajectory.tables()):
        for i, ti in enumerate(t):
            series["q_d"][i, j], series["v_d"][i, j], series["a_d"][i, j] = table.evaluate(float(ti))
    if scheme.uses_dynamics_server:
        dyn = files["dynamics"]
        for name in ("tau_inertial", "tau_velocity", "tau_gravity"):
            series[name] = dyn[name]
    else:
        series["tau_inertial"] = _stack(files, "tau_ijc")
    return SchemeRun(scheme.name, trajectory.name, np.arange(n), t, series)


def _statistics(
    files: dict[str, dict[str, np.ndarray]],
    hops: dict[str, np.ndarray],
    scheme: Scheme,
    sim: SimConfig,
    runtime: RuntimeConfig,
) -> dict[str, Any]:
    """The run's statistics: ticks n; deadline misses (joint fallbacks, late at the plant, the
    dynamics server's compute over its budget; total = fallbacks + late) and their rate
    total / (6 n); late_share, the share of ticks with any of them; overruns; message counts per
    hop; CAN counters, node counters and status; CPU s; latency percentiles per hop (µs)."""
    plant = files["plant"]
    n = plant["q"].shape[0]
    fallbacks = int(np.nansum(_stack(files, "fallback")))
    plant_late = int(np.nansum(plant["late"]))
    budget = 0
    if scheme.uses_dynamics_server:
        compute = hops["dynamics_compute"]
        budget = int(((compute >= 0) & (compute > runtime.deadlines(sim.period).dynamics_budget * 1e9)).sum())
    stats = {
        "ticks": int(n),
        "deadline_misses": {
            "joint_fallbacks": fallbacks,
            "late_at_plant": plant_late,
            "dynamics_budget": budget,
            "total": fallbacks + plant_late,
        },
        "deadline_miss_rate": round(
            (fallbacks + plant_late) / (6 * max(n, 1)), 6
        ),  # n = 0: stopped in the warm start
        # ticks with at least one joint's fallback or one command late at the plant
        "late_share": round(
            float(
                ((np.nan_to_num(_stack(files, "fallback")) + np.nan_to_num(plant["late"])) > 0)
                .any(axis=1)
                .sum()
            )
            / max(1, n),
            6,
        ),
        "overruns": int(np.nansum(plant["overrun"])),
        "message_counts": {
            h: int(((v >= 0) | (v == LATENCY_NOT_MEASURED)).sum())
            for h, v in hops.items()
            if h != "dynamics_compute"
        },
        "can": can_counters(files),
        "counters": {
            node: {k: v for k, v in json.loads(str(f["meta_counters_json"])).items() if v}
            for node, f in files.items()
            if "meta_counters_json" in f
        },
        "node_status": {
            node: json.loads(str(f["meta_status_json"]))
            for node, f in files.items()
            if "meta_status_json" in f
        },
        "cpu_s": {name: float(f["meta_cpu_s"]) for name, f in files.items() if "meta_cpu_s" in f},
        "active_wall_s": float(plant["meta_active_wall_s"]) if "meta_active_wall_s" in plant else None,
        "latency_us": {h: percentiles_us(v) for h, v in hops.items()},
    }
    if scheme.uses_dynamics_server:
        stats["dynamics_compute_only_us"] = percentiles_us(files["dynamics"]["compute_ns"])
    return stats
