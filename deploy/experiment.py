"""The reference experiment: the paper's comparison, run in one process, written to a run dir."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bus.model.config import Scheme, SimConfig
from deploy.reference import run_scheme
from dynamics_server.model import InverseDynamics
from supervisor.evaluation import SchemeRun, tracking_accuracy
from supervisor.feasibility import saturation_report
from supervisor.rundir import new_run_dir, provenance, write_run_directory
from supervisor.trajectory import Trajectory

SchemeProgress = Callable[[str, int, int, int, int], None]  # scheme, i, n_schemes, tick, n_ticks


class SaturationError(RuntimeError):
    """The trajectory needs more torque than the amplifiers give (see --allow-saturation)."""


def check_feasible(trajectory: Trajectory, config: SimConfig, allow_saturation: bool) -> list[str]:
    """Inverse dynamics along the trajectory vs the torque limits; raise unless allowed."""
    problems = saturation_report(trajectory, period=config.period)
    if problems and not allow_saturation:
        raise SaturationError(
            f"trajectory {trajectory.name} needs more torque than the limits: "
            + "; ".join(problems)
            + " (the paper warns CT can go unstable under saturation; --allow-saturation runs it anyway)"
        )
    return problems


def run_reference_experiment(
    trajectory: Trajectory,
    schemes: list[Scheme],
    config: SimConfig,
    out_base: str | Path = "runs",
    figures: bool = True,
    allow_saturation: bool = False,
    progress: SchemeProgress | None = None,
) -> tuple[Path, dict[str, Any]]:
    """Run every scheme in-process, write the run directory, return (run_dir, summary)."""
    warnings = check_feasible(trajectory, config, allow_saturation)
    dynamics = InverseDynamics(config.mismatch, config.mismatch_seed)
    runs: list[SchemeRun] = []
    started = time.perf_counter()
    for i, scheme in enumerate(schemes):

        def tick(k: int, n: int, name: str = scheme.name, i: int = i) -> None:
            if progress is not None:
                progress(name, i, len(schemes), k, n)

        runs.append(run_scheme(trajectory, scheme, config, dynamics, tick))
    names = "all" if len(schemes) == 9 else "-".join(s.name for s in schemes)
    label = f"reference-{trajectory.name}-{names}"
    run_dir = new_run_dir(out_base, label)
    summary: dict[str, Any] = {
        "kind": "reference",
        "trajectory": trajectory.name,
        "schemes": [tracking_accuracy(r) for r in runs],
        "saturation_warnings": warnings,
        "wall_time_s": round(time.perf_counter() - started, 3),
        "run_dir": str(run_dir),
    }
    if len(runs) == 1:
        summary.update({k: v for k, v in summary["schemes"][0].items() if k != "trajectory"})
    prov = provenance(
        config.to_dict(),
        {
            "trajectory": {"name": trajectory.name, "source": trajectory.source},
            "schemes": [s.name for s in schemes],
            "seeds": {"mismatch_seed": config.mismatch_seed, "noise_seed": config.noise_seed},
            "estimated_model": dynamics.mismatch_record(),
        },
    )
    write_run_directory(run_dir, summary, prov, runs, {"provenance": prov}, figures=figures)
    return run_dir, summary
