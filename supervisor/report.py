"""Reports of the tracking experiments (Khosla & Kanade 1987, §5.2): Table 2, MCAP logs, Figures 2-20.

* :func:`format_table2` — the maximum tracking errors of each scheme (the paper's Table 2) as a
  plain-text table that is also GitHub Markdown, with our numbers beside the paper's for the
  schemes the paper reports (CT3, RCT3, IJC3; joints 1-3).
* :func:`write_mcap` / :func:`read_mcap` — every tick of every run as JSON messages in an MCAP
  file that Foxglove opens (channel ``/<scheme>/joints``), and its exact read-back.
* :func:`write_figures` — PNGs after the paper's Figures 2-20 (its comparisons of CT3, IJC3 and
  RCT3), and a figure each for the u1 and u2 schemes; :func:`figure_plan` says what each holds.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from supervisor.evaluation import PAPER_TABLE2, SERIES, SchemeRun

#: Name of the MCAP metadata record written by :func:`write_mcap`.
MCAP_METADATA_NAME = "ddarm"
#: Name of the JSON schema of the per-tick messages.
MCAP_SCHEMA_NAME = "ddarm.JointsTick"

_N_JOINTS = 6


# --------------------------------------------------------------------------------------------------
# Table 2
# --------------------------------------------------------------------------------------------------


def _sig3(x: float) -> str:
    """3 significant digits, trailing zeros kept (0.0120, 1.23e-05); NaN (no scored sample: the
    scheme stopped before t = 0) as "not scored", inf as such."""
    x = float(x)
    if math.isnan(x):
        return "not scored"
    if not math.isfinite(x):
        return str(x)
    if x == 0.0:
        return "0"
    return f"{x:#.3g}"


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]], align: Sequence[str]) -> list[str]:
    """A Markdown pipe table padded so that it also reads as a plain-text table.

    align: per column "l" or "r".
    """
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    widths = [max(w, 3) for w in widths]

    def cell(text: str, i: int) -> str:
        return text.rjust(widths[i]) if align[i] == "r" else text.ljust(widths[i])

    lines = ["| " + " | ".join(cell(h, i) for i, h in enumerate(header)) + " |"]
    seps = [("-" * (w - 1) + ":") if a == "r" else ("-" * w) for w, a in zip(widths, align, strict=True)]
    lines.append("| " + " | ".join(seps) + " |")
    for r in rows:
        lines.append("| " + " | ".join(cell(c, i) for i, c in enumerate(r)) + " |")
    return lines


def table2_sections(
    summaries: list[dict],
) -> tuple[str, list[tuple[str, list[str], list[list[str]], str]], str]:
    """The content of :func:`format_table2` as data: (heading, sections, saturation line), each
    section (title, header, rows of cell text, alignment: one "l" or "r" per column). The same
    tables are printed as text and drawn in report.html."""
    summaries = [s for s in summaries if "max_pos_error" in s]  # (a scheme stopped before it moved)
    schemes = [str(s["scheme"]) for s in summaries]
    trajectories = sorted({str(s["trajectory"]) for s in summaries if s.get("trajectory") is not None})
    on = f" on {', '.join(trajectories)}" if trajectories else ""
    heading = f"Maximum tracking errors{on} (ours; scored samples t >= 0; plant's true state)"
    sections: list[tuple[str, list[str], list[list[str]], str]] = []
    if not summaries:
        return heading, sections, ""
    for key, title in (("max_pos_error", "pos err (rad)"), ("max_vel_error", "vel err (rad/s)")):
        n_j = max(len(s[key]) for s in summaries)
        rows = [
            [str(j + 1)] + [_sig3(s[key][j]) if j < len(s[key]) else "-" for s in summaries]
            for j in range(n_j)
        ]
        sections.append((title, ["joint", *schemes], rows, "r" * (1 + len(schemes))))

    # The paper's Table 2 is for T1 only: compare only runs of T1.
    in_paper = [s for s in summaries if s["scheme"] in PAPER_TABLE2 and s.get("trajectory", "T1") == "T1"]
    if in_paper:
        rows = []
        for s in in_paper:
            paper = PAPER_TABLE2[s["scheme"]]
            for j in range(3):
                row = [str(s["scheme"]), str(j + 1)]
                for key, pkey in (("max_pos_error", "pos"), ("max_vel_error", "vel")):
                    ours, theirs = float(s[key][j]), float(paper[pkey][j])
                    ratio = ours / theirs if theirs else math.nan
                    row += [_sig3(ours), f"{theirs:g}", _sig3(ratio)]
                rows.append(row)
        header = ["scheme", "joint", "pos err (rad)", "paper", "ratio", "vel err (rad/s)", "paper", "ratio"]
        title = "Comparison with the paper's Table 2 (T1, joints 1-3; ratio = ours / paper)"
        sections.append((title, header, rows, "lrrrrrrr"))

    saturated = [
        (s["scheme"], [int(c) for c in s["saturation_counts"]])
        for s in summaries
        if any(int(c) for c in s.get("saturation_counts", ()))
    ]
    if saturated:
        parts = "; ".join(f"{name} {counts}" for name, counts in saturated)
        saturation = f"Torque saturation (ticks at the limit, joints 1-6, settling included): {parts}"
    else:
        saturation = "Torque saturation: none."
    return heading, sections, saturation


def format_table2(summaries: list[dict]) -> str:
    """The maximum tracking errors of each scheme, in the style of the paper's Table 2.

    summaries: :func:`supervisor.evaluation.tracking_accuracy` dicts (needs "scheme",
    "max_pos_error", "max_vel_error"; uses "trajectory" and "saturation_counts" if present),
    shown in the order given.

    Layout (fits a terminal with all nine schemes): two tables of ours — position errors and
    velocity errors, joints 1-6 as rows, one column per scheme — then, for the schemes that are in
    the paper's Table 2 and ran on T1, a compact comparison (scheme, joint 1-3, ours, paper,
    ours/paper), and a line on torque saturation if any scheme hit the limit.
    """
    heading, sections, saturation = table2_sections(summaries)
    if not sections:
        return "(no runs)"
    out: list[str] = [heading, ""]
    for title, header, rows, align in sections:
        out += [title, ""]
        out += _md_table(header, rows, list(align))
        out.append("")
    out.append(saturation)
    return "\n".join(out)


# --------------------------------------------------------------------------------------------------
# MCAP
# --------------------------------------------------------------------------------------------------


def _series_names(run: SchemeRun) -> list[str]:
    """The run's series, in SERIES order first, then any others in their own order."""
    return [n for n in SERIES if n in run.series] + [n for n in run.series if n not in SERIES]


def _json_schema(names: Iterable[str]) -> bytes:
    value = {
        "type": ["number", "null", "string"],
        "description": 'float; null = NaN; "Infinity"/"-Infinity" = ±inf',
    }
    props: dict[str, Any] = {
        "k": {"type": "integer", "description": "controller tick index"},
        "t": {"type": "number", "description": "trajectory time, s (negative while settling)"},
    }
    for n in names:
        props[n] = {
            "type": "array",
            "items": value,
            "minItems": _N_JOINTS,
            "maxItems": _N_JOINTS,
            "description": f"{n}, joints 1-6",
        }
    schema = {
        "$schema": "http://json-schema.org/draft-07/schema#",
        "title": MCAP_SCHEMA_NAME,
        "type": "object",
        "properties": props,
        "required": list(props),
    }
    return json.dumps(schema, sort_keys=False).encode()


def _rows_to_json(arr: np.ndarray) -> list:
    """(n, m) float array -> list of lists whose JSON is valid (no NaN/Infinity literals) and exact.

    Finite values stay floats (json writes repr(float), which round-trips float64 exactly);
    NaN -> null; ±inf -> "Infinity"/"-Infinity" (numpy parses both back).
    """
    arr = np.asarray(arr, dtype=np.float64)
    rows = arr.tolist()
    if np.isfinite(arr).all():
        return rows
    for i in np.flatnonzero(~np.isfinite(arr).all(axis=1)):
        rows[i] = [_nonfinite_to_json(x) for x in rows[i]]
    return rows


def _nonfinite_to_json(x: float) -> float | str | None:
    if math.isnan(x):
        return None
    if math.isinf(x):
        return "Infinity" if x > 0 else "-Infinity"
    return x


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def write_mcap(path, runs: list[SchemeRun], metadata: dict) -> None:
    """Write every tick of every run to an MCAP file (JSON messages, jsonschema schemas).

    One channel per scheme, ``/<scheme>/joints``, one message per tick with payload
    ``{"k": int, "t": float, <series name>: [6 floats], ...}``. log_time = publish_time = ns of
    ``t - t0`` where t0 is the earliest ``t[0]`` of all runs (so that trajectory time t = 0 lines up
    on every channel in Foxglove; with equal settling it is each run's own ``t[0]``); sequence =
    the tick's row index. Messages are written in log-time order across channels, zstd-compressed.
    Channel metadata holds the run's trajectory and its ``extra`` (JSON). ``metadata`` is written as
    the metadata record "ddarm", non-string values as their JSON.
    """
    from mcap.writer import Writer

    runs = list(runs)
    topics = [f"/{r.scheme}/joints" for r in runs]
    if len(set(topics)) != len(topics):
        raise ValueError(f"duplicate schemes in runs: {[r.scheme for r in runs]}")
    stamps = _log_stamps(runs)

    with open(path, "wb") as f:
        writer = Writer(f, compression=_mcap_compression())
        writer.start(profile="", library="ddarm supervisor.report")
        schema_ids: dict[bytes, int] = {}
        channel_ids, payloads = [], []
        for r in runs:
            channel_ids.append(_register_run(writer, r, schema_ids))
            payloads.append(_run_columns(r))

        order = sorted((int(stamp), ri, i) for ri, st in enumerate(stamps) for i, stamp in enumerate(st))
        for log_ns, ri, i in order:
            ks, ts, cols = payloads[ri]
            msg = {"k": int(ks[i]), "t": ts[i]}
            for n, rows in cols.items():
                msg[n] = rows[i]
            writer.add_message(
                channel_id=channel_ids[ri],
                log_time=log_ns,
                publish_time=log_ns,
                sequence=i,
                data=json.dumps(msg, allow_nan=False).encode(),
            )

        meta = {
            str(k): v if isinstance(v, str) else json.dumps(v, default=_jsonable) for k, v in metadata.items()
        }
        writer.add_metadata(MCAP_METADATA_NAME, meta)
        writer.finish()


def _log_stamps(runs: list[SchemeRun]) -> list[np.ndarray]:
    """Per run, each tick's log time, ns: rint((t − t0)·1e9), t0 the earliest t[0] of all runs
    (0 if none has a tick); a run whose log times would be negative or go back raises ValueError."""
    t0 = min((float(r.t[0]) for r in runs if len(r.t)), default=0.0)
    stamps = []
    for r in runs:
        t = np.asarray(r.t, dtype=np.float64)
        ns = np.rint((t - t0) * 1e9).astype(np.int64)
        if len(ns) and (ns[0] < 0 or np.any(np.diff(ns) < 0)):
            raise ValueError(f"{r.scheme}: t must be non-decreasing (log times would go back)")
        stamps.append(ns)
    return stamps


def _mcap_compression() -> Any:
    """zstd if the zstandard module is there, else none."""
    from mcap.writer import CompressionType

    try:
        import zstandard  # noqa: F401

        return CompressionType.ZSTD
    except ImportError:  # pragma: no cover
        return CompressionType.NONE


def _register_run(writer: Any, r: SchemeRun, schema_ids: dict[bytes, int]) -> int:
    """Register run r's channel ``/<scheme>/joints`` (its schema once per distinct schema:
    `schema_ids`, schema → id, is updated) with its trajectory and ``extra`` as metadata; its id."""
    schema = _json_schema(_series_names(r))
    if schema not in schema_ids:
        schema_ids[schema] = writer.register_schema(name=MCAP_SCHEMA_NAME, encoding="jsonschema", data=schema)
    chan_meta = {"scheme": str(r.scheme), "trajectory": str(r.trajectory)}
    try:
        chan_meta["extra"] = json.dumps(r.extra, default=_jsonable)
    except (TypeError, ValueError):
        chan_meta["extra"] = json.dumps({"unserialisable": sorted(map(str, r.extra))})
    return writer.register_channel(
        topic=f"/{r.scheme}/joints",
        message_encoding="json",
        schema_id=schema_ids[schema],
        metadata=chan_meta,
    )


def _run_columns(r: SchemeRun) -> tuple[list[Any], list[float], dict[str, list[Any]]]:
    """(k per tick, t per tick s, series name → its rows as JSON values) of run r; a series
    whose row count is not len(t) raises ValueError."""
    cols = {n: _rows_to_json(r.series[n]) for n in _series_names(r)}
    for n, rows in cols.items():
        if len(rows) != len(r.t):
            raise ValueError(f"{r.scheme}: series {n} has {len(rows)} rows, t has {len(r.t)}")
    return np.asarray(r.k).tolist(), np.asarray(r.t, dtype=np.float64).tolist(), cols


def read_mcap(path) -> dict[str, SchemeRun]:
    """Read back a file written by :func:`write_mcap`: scheme -> SchemeRun (k, t, series exact).

    NaN comes back as NaN (any payload), ±inf as ±inf; ``extra`` is its JSON (arrays as lists).
    """
    from mcap.reader import make_reader

    chans: dict[int, dict[str, Any]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for channel in summary.channels.values() if summary is not None else ():
            chans[channel.id] = {"channel": channel, "seq": [], "msgs": []}
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            c = chans.get(channel.id)
            if c is None:
                c = chans[channel.id] = {"channel": channel, "seq": [], "msgs": []}
            c["seq"].append(message.sequence)
            c["msgs"].append(json.loads(message.data))

    runs: dict[str, SchemeRun] = {}
    for c in chans.values():
        ch = c["channel"]
        order = np.argsort(np.asarray(c["seq"]), kind="stable")
        msgs = [c["msgs"][i] for i in order]
        if msgs:
            names = [n for n in msgs[0] if n not in ("k", "t")]
            series = {
                n: np.array([m[n] for m in msgs], dtype=np.float64).reshape(len(msgs), -1) for n in names
            }
        else:
            series = {n: np.empty((0, _N_JOINTS)) for n in SERIES}
        scheme = ch.metadata.get("scheme") or ch.topic.strip("/").removesuffix("/joints")
        extra = json.loads(ch.metadata["extra"]) if "extra" in ch.metadata else {}
        runs[scheme] = SchemeRun(
            scheme=scheme,
            trajectory=ch.metadata.get("trajectory", ""),
            k=np.array([m["k"] for m in msgs], dtype=np.int64),
            t=np.array([m["t"] for m in msgs], dtype=np.float64),
            series=series,
            extra=extra,
        )
    return runs


def read_mcap_metadata(path) -> dict[str, str]:
    """The "ddarm" metadata record of a file written by :func:`write_mcap` (values as strings)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for rec in make_reader(f).iter_metadata():
            if rec.name == MCAP_METADATA_NAME:
                return dict(rec.metadata)
    return {}


# --------------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------------

#: The schemes the paper compares (§5.2: Figures 3-17 draw CT3, IJC3 and RCT3, all with u3), in
#: the order it numbers their tracking figures.
PAPER_SCHEMES = ("CT3", "IJC3", "RCT3")
#: The paper's figure numbers for the per-scheme tracking plots.
_POS_FIG = {"CT3": 3, "IJC3": 4, "RCT3": 5}
_VEL_FIG = {"CT3": 6, "IJC3": 7, "RCT3": 8}
#: One colour per torque law, the same in every figure (a comparison varies the torque law).
_LAW_COLOR = {"CT": "tab:blue", "IJC": "tab:red", "RCT": "tab:green"}
_LAW_ORDER = ("CT", "IJC", "RCT")
#: The tracking errors drawn: (file tag, desired, actual, unit, title word).
_ERRORS = (("pos", "q_d", "q", "rad", "Position"), ("vel", "v_d", "v", "rad/s", "Velocity"))
#: In Figures 9-14 a scheme whose largest |error| is below this fraction of the largest scheme's
#: is drawn again in a panel below, on its own scale (on T1, CT3's joint-1 error is 1/40 of IJC3's).
ZOOM_BELOW = 0.1


def _laws(name: str) -> tuple[str, int]:
    """(torque law, acceleration law) of a scheme name; ("", 0) for a name that is no scheme."""
    from bus.model.config import ConfigError, Scheme

    try:
        scheme = Scheme.parse(name)
    except ConfigError:
        return "", 0
    return scheme.torque_law, scheme.accel_law


def _by_torque_law(names: Iterable[str]) -> list[str]:
    """Scheme names in the paper's order of torque laws (CT, IJC, RCT), then any others."""
    rank = {law: i for i, law in enumerate(_LAW_ORDER)}
    return sorted(names, key=lambda n: (rank.get(_laws(n)[0], len(rank)), _laws(n)[1]))


def figure_plan(runs: Sequence[SchemeRun]) -> dict[str, list[str]]:
    """What :func:`write_figures` draws: PNG file name → the schemes drawn in it, in order.

    A figure never mixes acceleration laws: the u1 schemes lag the trajectory by k_v·v/k_p
    (0.5 rad on T1's joint 2) and would flatten the others. Figures 9-17 are the paper's
    comparison of the torque laws with u3 (CT3, IJC3, RCT3: those of them that ran; if no u3
    scheme ran, the schemes of the highest acceleration law that did); the schemes of each other
    acceleration law present get a figure of their own, u<i>_errors_and_torques.png.
    """
    names = [r.scheme for r in runs]
    if not names:
        return {}
    plan: dict[str, list[str]] = {"fig02_desired_joint2.png": [names[0]]}
    paper = [s for s in PAPER_SCHEMES if s in names]
    for kind, numbers in (("position", _POS_FIG), ("velocity", _VEL_FIG)):
        for s in paper or names:
            n = numbers.get(s)
            plan[f"fig{n:02d}_{kind}_tracking_{s}.png" if n else f"{kind}_tracking_{s}.png"] = [s]
    laws = sorted({_laws(s)[1] for s in names})
    compared_law = 3 if paper else laws[-1]
    compared = _by_torque_law(s for s in names if _laws(s)[1] == compared_law)
    figno = 9
    for j in range(3):
        for kind, *_ in _ERRORS:
            plan[f"fig{figno:02d}_{kind}_error_joint{j + 1}.png"] = compared
            figno += 1
    for j in range(3):
        plan[f"fig{15 + j}_torque_joint{j + 1}.png"] = compared
    if "CT3" in names:
        for j in range(3):
            plan[f"fig{18 + j}_torque_components_CT3_joint{j + 1}.png"] = ["CT3"]
    for law in laws:
        if law != compared_law:
            group = _by_torque_law(s for s in names if _laws(s)[1] == law)
            plan[f"u{law}_errors_and_torques.png" if law else "other_errors_and_torques.png"] = group
    return plan


def write_figures(out_dir, runs: list[SchemeRun]) -> list[Path]:
    """PNGs after the paper's Figures 2-20 (scored samples t >= 0 only), as :func:`figure_plan`
    lays them out. Returns the paths written.

    * fig02_desired_joint2.png — q_d (rad), v_d (rad/s), a_d (rad/s²) of joint 2 (of the first run);
    * fig03..05_position_tracking_<S>.png, fig06..08_velocity_tracking_<S>.png — q_d vs q and
      v_d vs v, joints 1-3, for CT3/IJC3/RCT3 if present (else position_tracking_<S>.png and
      velocity_tracking_<S>.png for every scheme);
    * fig09..14_{pos,vel}_error_joint<j>.png — q_d − q (rad) and v_d − v (rad/s) of the u3
      schemes overlaid, each labelled with its maximum |error|; a scheme whose maximum is below
      ZOOM_BELOW of the largest is drawn again below on its own scale;
    * fig15..17_torque_joint<j>.png — applied torque (N·m) of the u3 schemes overlaid;
    * fig18..20_torque_components_CT3_joint<j>.png — CT3's inertial, velocity-dependent and
      gravity torques, their sum and the applied torque (if CT3 is present);
    * u1_errors_and_torques.png, u2_errors_and_torques.png — the schemes of that acceleration
      law: position error, velocity error and applied torque (columns) of joints 1-3 (rows),
      each panel on its own scale.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = list(runs)
    written: list[Path] = []
    if not runs:
        return written
    plan = figure_plan(runs)
    by_name = {r.scheme: r for r in runs}

    spare = iter([tuple(rgba) for rgba in plt.get_cmap("tab10")(range(4, 10))])  # after the laws' four
    color = {r.scheme: _LAW_COLOR.get(_laws(r.scheme)[0]) or next(spare, "k") for r in runs}
    one_traj = len({r.trajectory for r in runs}) == 1
    traj = f" ({runs[0].trajectory})" if one_traj and runs[0].trajectory else ""

    def label(r: SchemeRun) -> str:
        return r.scheme if one_traj else f"{r.scheme} ({r.trajectory})"

    def scored(r: SchemeRun, name: str | None = None) -> np.ndarray:
        s = r.scored
        return r.t[s] if name is None else np.asarray(r[name])[s]

    def peak(x: np.ndarray) -> float:
        x = np.abs(x[np.isfinite(x)])
        return float(x.max()) if x.size else math.nan

    def save(fig, name: str) -> None:
        p = out / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)

    def drawn(name: str) -> list[SchemeRun]:
        return [by_name[s] for s in plan[name]]

    # Figure 2: desired trajectory of joint 2.
    r0 = runs[0]
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(7, 6.5), layout="constrained")
    for ax, (name, unit) in zip(axes, (("q_d", "rad"), ("v_d", "rad/s"), ("a_d", "rad/s²")), strict=True):
        ax.plot(scored(r0), scored(r0, name)[:, 1], color="k", lw=1.2)
        ax.set_ylabel(f"{name} ({unit})")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"Figure 2: Desired trajectories for joint 2{traj}")
    save(fig, "fig02_desired_joint2.png")

    # Figures 3-8: position and velocity tracking, joints 1-3, per scheme.
    for kind, des, act, unit, numbers_of, word in (
        ("position", "q_d", "q", "rad", _POS_FIG, "Position"),
        ("velocity", "v_d", "v", "rad/s", _VEL_FIG, "Velocity"),
    ):
        for fname in [f for f in plan if f.endswith(".png") and f"{kind}_tracking_" in f]:
            (r,) = drawn(fname)
            fig, axes = plt.subplots(3, 1, sharex=True, figsize=(7, 6.5), layout="constrained")
            t = scored(r)
            d, a = scored(r, des), scored(r, act)
            for j, ax in enumerate(axes):
                ax.plot(t, d[:, j], color="k", lw=1.0, ls="--", label=f"desired {des}")
                ax.plot(t, a[:, j], color=color[r.scheme], lw=1.2, label=f"actual {act}")
                ax.set_ylabel(f"joint {j + 1} ({unit})")
                ax.grid(alpha=0.3)
            axes[0].legend(loc="best", fontsize=8)
            axes[-1].set_xlabel("time (s)")
            n = numbers_of.get(r.scheme)
            prefix = f"Figure {n}: " if n else ""
            fig.suptitle(f"{prefix}{word} tracking in {r.scheme}{traj}")
            save(fig, fname)

    # Figures 9-14: tracking errors per joint, the compared schemes (u3) overlaid.
    figno = 9
    for j in range(3):
        for kind, des, act, unit, word in _ERRORS:
            fname = f"fig{figno:02d}_{kind}_error_joint{j + 1}.png"
            errors = [(r, scored(r, des)[:, j] - scored(r, act)[:, j]) for r in drawn(fname)]
            peaks = [peak(e) for _, e in errors]
            top = max((p for p in peaks if math.isfinite(p)), default=0.0)
            # a scheme below a tenth of the largest error is a flat line on the shared axis: it
            # is drawn again below, on its own scale
            small = [(r, e) for (r, e), p in zip(errors, peaks, strict=True) if p < ZOOM_BELOW * top]
            if small:
                fig, (ax, zoom) = plt.subplots(
                    2, 1, sharex=True, figsize=(7, 5.6), height_ratios=(3, 1.6), layout="constrained"
                )
            else:
                fig, ax = plt.subplots(figsize=(7, 4), layout="constrained")
            for (r, e), p in zip(errors, peaks, strict=True):
                ax.plot(scored(r), e, color=color[r.scheme], lw=1.0, label=f"{label(r)} (max {p:.3g})")
            ax.axhline(0.0, color="k", lw=0.5)
            ax.set_ylabel(f"{des} − {act} ({unit})")
            ax.grid(alpha=0.3)
            ax.legend(loc="best", fontsize=8)
            ax.set_title(f"Figure {figno}: {word} tracking errors of joint {j + 1}{traj}")
            if small:
                for r, e in small:
                    zoom.plot(scored(r), e, color=color[r.scheme], lw=1.0)
                zoom.axhline(0.0, color="k", lw=0.5)
                zoom.grid(alpha=0.3)
                zoom.set_ylabel(f"({unit})")
                zoom.set_title(f"{', '.join(label(r) for r, _ in small)} on its own scale", fontsize=9)
                ax = zoom
            ax.set_xlabel("time (s)")
            save(fig, fname)
            figno += 1

    # Figures 15-17: applied torque per joint, the compared schemes (u3) overlaid.
    for j in range(3):
        fname = f"fig{15 + j}_torque_joint{j + 1}.png"
        fig, ax = plt.subplots(figsize=(7, 4), layout="constrained")
        for r in drawn(fname):
            ax.plot(scored(r), scored(r, "tau")[:, j], color=color[r.scheme], lw=1.0, label=label(r))
        ax.set_xlabel("time (s)")
        ax.set_ylabel("torque τ (N·m)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        ax.set_title(f"Figure {15 + j}: Applied torque of joint {j + 1}{traj}")
        save(fig, fname)

    # Figures 18-20: torque components of CT3.
    if "fig18_torque_components_CT3_joint1.png" in plan:
        ct3 = by_name["CT3"]
        t = scored(ct3)
        comps = [(n, scored(ct3, n)) for n in ("tau_inertial", "tau_velocity", "tau_gravity")]
        component_sum = np.sum([c for _, c in comps], axis=0)
        tau = scored(ct3, "tau")
        names = {
            "tau_inertial": "inertial M̃(q)u",
            "tau_velocity": "velocity-dependent C̃(q,v)v",
            "tau_gravity": "gravity g̃(q)",
        }
        for j in range(3):
            fig, ax = plt.subplots(figsize=(9, 4), layout="constrained")
            ax.plot(t, tau[:, j], color="tab:red", lw=3.0, alpha=0.35, label="applied τ")
            ax.plot(t, component_sum[:, j], color="k", lw=0.9, ls="--", label="sum of components")
            for (part, c), shade in zip(comps, ("tab:blue", "tab:orange", "tab:green"), strict=True):
                ax.plot(t, c[:, j], color=shade, lw=1.1, label=names[part])
            ax.set_xlabel("time (s)")
            ax.set_ylabel(f"joint {j + 1} torque (N·m)")
            ax.grid(alpha=0.3)
            ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)  # off the curves
            ax.set_title(f"Figure {18 + j}: Torque components in CT3, joint {j + 1}{traj}")
            save(fig, f"fig{18 + j}_torque_components_CT3_joint{j + 1}.png")

    # The other acceleration laws (u1, u2): errors and torques of their schemes, on their own.
    for fname in [f for f in plan if f.endswith("_errors_and_torques.png")]:
        group = drawn(fname)
        law = fname.split("_", 1)[0]
        fig, axes = plt.subplots(3, 3, sharex=True, figsize=(13, 8.5), layout="constrained")
        for j in range(3):
            for column, (des, act, unit, word) in enumerate(
                [(d, a, u, w) for _, d, a, u, w in _ERRORS] + [("tau", "", "N·m", "Applied torque")]
            ):
                ax = axes[j, column]
                for r in group:
                    y = scored(r, des)[:, j] - scored(r, act)[:, j] if act else scored(r, des)[:, j]
                    ax.plot(scored(r), y, color=color[r.scheme], lw=1.0, label=label(r))
                if act:
                    ax.axhline(0.0, color="k", lw=0.5)
                ax.grid(alpha=0.3)
                ax.set_ylabel(f"joint {j + 1}: {f'{des} − {act}' if act else 'τ'} ({unit})")
                if j == 0:
                    ax.set_title(f"{word} {'error' if act else ''}".strip())
        for ax in axes[-1]:
            ax.set_xlabel("time (s)")
        axes[0, 0].legend(loc="best", fontsize=8)
        fig.suptitle(f"The {law} schemes: tracking errors and applied torques, joints 1-3{traj}")
        save(fig, fname)

    return written


# --------------------------------------------------------------------------------------------------
# report.html
# --------------------------------------------------------------------------------------------------

_CAPTIONS = (
    (r"fig02_desired_joint2", "Figure 2: desired trajectory of joint 2 (q_d, v_d, a_d)"),
    (r"fig(\d+)_(position|velocity)_tracking_(\w+)", "Figure {0}: {1} tracking in {2}"),
    (r"(position|velocity)_tracking_(\w+)", "{0} tracking in {1}"),
    (r"fig(\d+)_pos_error_joint(\d)", "Figure {0}: position tracking errors of joint {1} (rad)"),
    (r"fig(\d+)_vel_error_joint(\d)", "Figure {0}: velocity tracking errors of joint {1} (rad/s)"),
    (r"fig(\d+)_torque_joint(\d)", "Figure {0}: applied torque of joint {1} (N·m)"),
    (r"fig(\d+)_torque_components_CT3_joint(\d)", "Figure {0}: torque components in CT3, joint {1} (N·m)"),
    (r"(u\d|other)_errors_and_torques", "the {0} schemes: tracking errors and applied torques, joints 1-3"),
)


def figure_caption(name: str, schemes: Sequence[str] = ()) -> str:
    """A caption for a figure file of :func:`write_figures` (its paper figure number, what it
    shows, its unit) and the schemes it draws."""
    import re

    stem = Path(name).stem
    text = stem.replace("_", " ")
    for pattern, template in _CAPTIONS:
        hit = re.fullmatch(pattern, stem)
        if hit:
            groups = [g.lstrip("0") or "0" if g.isdigit() else g for g in hit.groups()]
            text = template.format(*groups)
            break
    text = text[0].upper() + text[1:]
    # the schemes drawn, unless the caption names its one scheme (the desired trajectory: none)
    named = [] if stem.startswith("fig02") else [s for s in schemes if len(schemes) > 1 or s not in text]
    return f"{text} — {', '.join(named)}" if named else text


#: report.html's style sheet (no external resource)
_HTML_STYLE = (
    "<style>body{font-family:sans-serif;margin:1.5em auto;max-width:1200px;padding:0 1em}"
    "table{border-collapse:collapse;margin:.5em 0 1.2em}th,td{border:1px solid #bbb;padding:2px 8px}"
    "th{background:#eee}.r{text-align:right}.l{text-align:left}"
    ".figures{display:grid;grid-template-columns:repeat(auto-fill,minmax(520px,1fr));gap:1em}"
    "figure{margin:0}figure img{width:100%;height:auto;border:1px solid #ddd}"
    "figcaption{font-size:.9em;color:#333}pre{background:#f6f6f6;padding:.5em;overflow:auto}</style>"
)


def _html_table(header: Sequence[str] | None, rows: Sequence[Sequence[str]], align: str) -> str:
    """An HTML table of escaped cells; align: per column "l" or "r" (its cells' class)."""
    from html import escape

    def cells(tag: str, row: Sequence[str]) -> str:
        return "".join(
            f'<{tag} class="{"l" if a == "l" else "r"}">{escape(str(c))}</{tag}>'
            for c, a in zip(row, align, strict=True)
        )

    body = "".join(f"<tr>{cells('td', r)}</tr>" for r in rows)
    head = f"<thead><tr>{cells('th', header)}</tr></thead>" if header else ""
    return f"<table>{head}<tbody>{body}</tbody></table>"


def html_report(
    summary: dict[str, Any],
    provenance_record: dict[str, Any],
    figures: Sequence[str | Path] = (),
    plan: dict[str, list[str]] | None = None,
) -> str:
    """report.html of a run directory: one page with the run (what, when, which commit), the
    tables of :func:`format_table2` (ours per scheme and joint; the comparison with the paper's
    Table 2 on T1), per scheme its ticks, deadline misses and outcome where the run counted them,
    and every figure (files of figures/, referenced as figures/NAME, captioned with what they
    show and the schemes they draw: `plan`, from :func:`figure_plan`). No script, no external
    resource: it opens from the folder in any browser."""
    from html import escape

    entries = list(summary.get("schemes", []))
    trajectory = summary.get("trajectory") or next((e.get("trajectory") for e in entries), "")
    kind = summary.get("kind", "run")
    title = f"ddarm {kind}: {trajectory}, {', '.join(str(e.get('scheme')) for e in entries)}"
    facts = [
        ("kind", kind),
        ("trajectory", trajectory),
        ("outcome", summary.get("outcome", "completed")),
        ("wall time (s)", summary.get("wall_time_s", "")),
        ("git commit", provenance_record.get("git_commit", "")),
        ("created (UTC)", provenance_record.get("created_utc", "")),
        ("command", " ".join(map(str, provenance_record.get("argv", [])))),
    ]
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{escape(title)}</title>",
        _HTML_STYLE,
        "</head><body>",
        f"<h1>{escape(title)}</h1>",
        _html_table(None, [[k, str(v)] for k, v in facts if v != ""], "ll"),
    ]
    stop = summary.get("safe_stop")
    if isinstance(stop, dict) and stop.get("reason"):
        parts.append(f'<p class="stop"><b>Safe stop</b>: {escape(str(stop["reason"]))}</p>')
    parts += _html_tables(entries)
    parts += _html_figures(figures, plan or {})
    config = provenance_record.get("config")
    if config:
        parts.append("<details><summary>Configuration (provenance.json)</summary><pre>")
        parts.append(escape(json.dumps(config, indent=2, default=_jsonable)))
        parts.append("</pre></details>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def _html_tables(entries: list[dict[str, Any]]) -> list[str]:
    """report.html's tables: :func:`table2_sections` of the schemes' entries (the comparison
    with the paper's anchored as #table2), then ticks, deadline misses and outcome per scheme
    where the run counted them."""
    from html import escape

    heading, sections, saturation = table2_sections(entries)
    parts = [f"<h2>{escape(heading)}</h2>"]
    if not sections:
        parts.append("<p>(no scheme was scored)</p>")
    for name, header, rows, align in sections:
        comparison = name.startswith("Comparison")
        parts.append(f"<h3{' id=table2' if comparison else ''}>{escape(name)}</h3>")
        parts.append(_html_table(header, rows, align))
    if saturation:
        parts.append(f"<p>{escape(saturation)}</p>")
    counted = [e for e in entries if isinstance(e.get("deadline_misses"), dict)]
    if counted:
        rows = [
            [
                str(e["scheme"]),
                str(e.get("ticks", "")),
                str(e["deadline_misses"].get("total", "")),
                str(e.get("outcome", "completed")),
            ]
            for e in counted
        ]
        parts.append("<h3>Per scheme: ticks, deadline misses (joint fallbacks + late at the plant)</h3>")
        parts.append(_html_table(["scheme", "ticks", "deadline misses", "outcome"], rows, "lrrl"))
    return parts


def _html_figures(figures: Sequence[str | Path], plan: dict[str, list[str]]) -> list[str]:
    """report.html's figures: each as figures/NAME, linked, captioned by :func:`figure_caption`
    with the schemes `plan` says it draws; a line saying there are none if there are none."""
    from html import escape

    parts = ["<h2>Figures</h2>"]
    if not figures:
        return [*parts, "<p>No figures (the run was made with --no-figures).</p>"]
    parts.append('<div class="figures">')
    for path in figures:
        name = Path(path).name
        caption = figure_caption(name, plan.get(name, ()))
        parts.append(
            f'<figure><a href="figures/{escape(name)}"><img src="figures/{escape(name)}" '
            f'alt="{escape(caption)}"></a><figcaption>{escape(caption)}</figcaption></figure>'
        )
    parts.append("</div>")
    return parts
