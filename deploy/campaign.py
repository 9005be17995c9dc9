"""`ddarm faults`: a fault campaign. Sweeps fieldbus latency × fieldbus loss × encoder noise over
schemes (default CT3, RCT3, IJC3) on a trajectory (default T1), each point a lockstep run of the
nine processes with the faults injected (bus/transports/faults.py), and writes:

    campaign.json   every point: faults, per scheme max |q_d − q| of joints 1-3, deadline misses,
                    outcome (completed | safe stop and why)
    campaign.md     the same as a table
    campaign.png    tracking error against fieldbus latency, a panel per loss × noise, a line per
                    scheme; a safe-stopped run is marked ×
    points/         each point's run directory

Lockstep makes every point reproducible (the fault decisions are seeded): the figure is a
property of the controller, not of this machine's load.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from bus.model.config import FIELDBUS, RuntimeConfig, Scheme, SimConfig
from bus.transports.faults import LinkFaults
from deploy.launch import LaunchFailed, run_distributed
from deploy.progress import RunProgress
from supervisor.rundir import new_run_dir, write_atomic


def run_campaign(
    trajectory: str,
    schemes: list[Scheme],
    sim: SimConfig,
    runtime: RuntimeConfig,
    latencies: list[float],
    losses: list[float],
    noises: list[float],
    out_base: str | Path = "runs",
    quiet: bool = False,
    prefork: bool = False,
) -> tuple[Path, list[dict[str, Any]]]:
    """Run every point of latencies × losses × noises; return (campaign dir, points).
    prefork: each point's roles forked from this process (deploy.prefork). Progress on stderr
    unless quiet (deploy.progress: on a terminal a bar for the campaign's runs above the
    running scheme's, else a line per point and the scheme's plain progress lines)."""
    out = new_run_dir(out_base, f"faults-{Path(trajectory).stem}")
    grid = list(itertools.product(noises, losses, latencies))
    with RunProgress(enabled=not quiet) as display:
        display.job("faults", total=len(grid) * len(schemes))  # a run per point and scheme
        points = _run_points(trajectory, schemes, sim, runtime, grid, out, display, prefork)
    write_atomic(out / "campaign.md", format_campaign(points, [s.name for s in schemes]) + "\n")
    plot_campaign(points, [s.name for s in schemes], out / "campaign.png")
    return out, points


def _run_points(
    trajectory: str,
    schemes: list[Scheme],
    sim: SimConfig,
    runtime: RuntimeConfig,
    grid: list[tuple[float, float, float]],
    out: Path,
    display: RunProgress,
    prefork: bool,
) -> list[dict[str, Any]]:
    """Each point of the grid (noise rad, loss fraction, latency s), each scheme a run of its own;
    campaign.json rewritten after every point. Returns the points."""
    points: list[dict[str, Any]] = []
    started = time.monotonic()
    for i, (noise, loss, latency) in enumerate(grid):
        faults = LinkFaults(delay=latency, drop=loss)
        point_runtime = replace(
            runtime, clock="lockstep", faults={FIELDBUS: faults.to_dict()} if faults.active else {}
        )
        point_sim = replace(sim, encoder_noise_std=noise)
        label = f"latency {latency * 1e3:g} ms, loss {loss * 100:g} %, noise {noise:g} rad"
        display.message(f"[{i + 1}/{len(grid)}] {label} ({time.monotonic() - started:.0f} s so far)")
        point: dict[str, Any] = {
            "latency_s": latency,
            "loss": loss,
            "encoder_noise_std": noise,
            "schemes": {},
        }
        for scheme in schemes:  # a run of its own each: a safe stop of one must not end the others
            try:
                run_dir, summary = run_distributed(  # no per-run figures: the campaign draws its own
                    trajectory,
                    [scheme],
                    point_sim,
                    point_runtime,
                    out_base=out / "points",
                    quiet=True,
                    figures=False,
                    prefork=prefork,
                    progress=display,
                )
            except LaunchFailed as e:
                point.setdefault("errors", {})[scheme.name] = str(e)
                continue
            finally:
                display.job_advance()
            for entry in summary["schemes"]:
                point["schemes"][entry["scheme"]] = {
                    "max_pos_error_j123": round(max(_finite(entry["max_pos_error"][:3])), 6),
                    "deadline_misses": entry["deadline_misses"]["total"],
                    "outcome": entry.get("outcome", "completed"),
                    "reason": entry.get("safe_stop", {}).get("reason", ""),
                    "run_dir": str(run_dir),
                }
        points.append(point)
        write_atomic(
            out / "campaign.json", json.dumps({"trajectory": trajectory, "points": points}, indent=2)
        )
    return points


def _finite(values: list[float]) -> list[float]:
    x = [v for v in values if v is not None and math.isfinite(v)]
    return x or [math.nan]


def format_campaign(points: list[dict[str, Any]], schemes: list[str]) -> str:
    """Markdown table: a row per point, per scheme max |q_d − q| of joints 1-3 (rad), misses, outcome."""
    head = "| fieldbus latency (ms) | loss (%) | encoder noise (rad) | " + " | ".join(schemes) + " |"
    rows = [head, "| ---: | ---: | ---: | " + " | ".join("---" for _ in schemes) + " |"]
    for p in points:
        cells = []
        for s in schemes:
            r = p["schemes"].get(s)
            if r is None:
                cells.append("error")
            elif r["outcome"] == "safe_stop":
                cells.append(f"safe stop ({r['deadline_misses']} misses)")
            else:
                cells.append(f"{r['max_pos_error_j123']:.4f} ({r['deadline_misses']} misses)")
        rows.append(
            f"| {p['latency_s'] * 1e3:g} | {p['loss'] * 100:g} | {p['encoder_noise_std']:g} | "
            + " | ".join(cells)
            + " |"
        )
    return "\n".join(rows)


def plot_campaign(points: list[dict[str, Any]], schemes: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = sorted({(p["loss"], p["encoder_noise_std"]) for p in points})
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False, sharey=True)
    for ax, (loss, noise) in zip(axes[0], panels, strict=True):
        sel = sorted(
            (p for p in points if (p["loss"], p["encoder_noise_std"]) == (loss, noise)),
            key=lambda p: p["latency_s"],
        )
        for s in schemes:
            xs = [p["latency_s"] * 1e3 for p in sel if s in p["schemes"]]
            ys = [p["schemes"][s]["max_pos_error_j123"] for p in sel if s in p["schemes"]]
            (line,) = ax.plot(xs, ys, marker="o", label=s)
            stops = [
                (x, y)
                for x, y, p in zip(xs, ys, sel, strict=False)
                if p["schemes"][s]["outcome"] == "safe_stop"
            ]
            if stops:
                ax.scatter(*zip(*stops, strict=True), marker="x", s=80, color=line.get_color(), zorder=3)
        ax.set_title(f"loss {loss * 100:g} %, encoder noise {noise:g} rad", fontsize=9)
        ax.set_xlabel("fieldbus latency (ms)")
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("max |q_d − q|, joints 1-3 (rad)")
    axes[0][-1].legend(fontsize=8, title="× safe stop", title_fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
