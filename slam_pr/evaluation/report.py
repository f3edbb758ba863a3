"""The evaluation's files: ``evaluation.json`` (every number, the settings and the definitions),
``report.md`` (a short table and the figures) and two PNG figures beside it:

- ``top_view.png``: the reference, the odometry and the optimised trajectory, each moved by its
  own alignment (the one its metrics use), accepted loops (green: true, red: false against the
  reference, blue: not judged) and rejected candidates (thin grey) as lines between the two
  keyposes on the optimised trajectory, and the map's segments shaded (``segments.json`` is in
  the map frame; it is moved with the optimised trajectory's alignment).
- ``translation_error.png``: the ATE error of every paired pose against the reference path
  travelled, odometry and optimised.

Every file is written atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pr_model.atomic import atomic_path, atomic_write_json, atomic_write_text
from slam_pr.plots import _pyplot, draw_loops, draw_segments
from slam_pr.segments import Segment, Segments

TOP_VIEW = "top_view.png"
ERROR_PLOT = "translation_error.png"


def write_report(ev, out_dir: str | Path) -> dict[str, str]:
    """Write the figures, ``evaluation.json`` and ``report.md`` of the :class:`Evaluation` ``ev``
    into ``out_dir``; returns {name: path}."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {TOP_VIEW: str(out / TOP_VIEW), ERROR_PLOT: str(out / ERROR_PLOT),
             "evaluation.json": str(out / "evaluation.json"), "report.md": str(out / "report.md")}
    plot_top_view(out / TOP_VIEW, ev)
    plot_errors(out / ERROR_PLOT, ev)
    data = ev.to_dict() | {"files": files}
    atomic_write_json(out / "evaluation.json", data)
    atomic_write_text(out / "report.md", markdown(ev))
    return files


def transform_segments(segments: Segments, T: np.ndarray, frame: str) -> Segments:
    """``segments`` moved by the 4x4 ``T`` (their polygons taken at z = 0, projected back onto xy)."""
    moved = []
    for s in segments:
        xyz = np.column_stack([s.polygon, np.zeros(len(s.polygon))]) @ T[:3, :3].T + T[:3, 3]
        heading = None if s.heading is None else float(s.heading + np.arctan2(T[1, 0], T[0, 0]))
        moved.append(Segment(s.id, s.name, s.kind, xyz[:, :2], heading))
    return Segments(moved, frame=frame, meta=dict(segments.meta))


def plot_top_view(path: Path, ev) -> None:
    plt = _pyplot()
    ref = ev.reference
    # Sized to the site: rows are long and narrow, and a fixed figure would be mostly margin.
    span = np.ptp(ref.positions[:, :2], axis=0) + 10.0
    fig, ax = plt.subplots(figsize=(12, float(np.clip(9.0 * span[1] / span[0], 3.5, 10.0)) + 1.0), dpi=110)
    if ev.segments is not None and len(ev.segments):
        draw_segments(ax, transform_segments(ev.segments, ev.optimised.alignment, ref.frame))
    ax.plot(ref.positions[:, 0], ref.positions[:, 1], color="black", lw=1.6, alpha=0.55,
            label=f"reference ({ref.source})", zorder=2)
    if ev.odometry is not None:
        p = ev.odometry.aligned[:, :3, 3]
        ax.plot(p[:, 0], p[:, 1], color="tab:orange", lw=1.0, ls="--",
                label=f"odometry (ATE RMSE {ev.odometry.ate['rmse']:.3f} m)", zorder=3)
    p = ev.optimised.aligned[:, :3, 3]
    ax.plot(p[:, 0], p[:, 1], color="tab:blue", lw=1.2, label=f"optimised (ATE RMSE {ev.optimised.ate['rmse']:.3f} m)",
            zorder=4)
    ax.plot(*ref.positions[0, :2], "k^", ms=8, label="start", zorder=6)
    judged = {}
    if ev.loops is not None:
        for x in ev.loops.accepted_loops:
            judged[(int(x["query_scan"]), int(x["match_scan"]))] = x["false"]
    groups: dict[str, list] = {"true": [], "false": [], "unjudged": [], "rejected": []}
    n = len(p)
    for row in ev.loop_rows:
        q, m = int(row["query_scan"]), int(row["match_scan"])
        if not (0 <= q < n and 0 <= m < n):
            continue
        seg = [p[q, :2], p[m, :2]]
        if int(row["accepted"]) != 1:
            groups["rejected"].append(seg)
        else:
            verdict = judged.get((q, m))
            groups["unjudged" if verdict is None else ("false" if verdict else "true")].append(seg)
    draw_loops(ax, groups)
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel(f"x [m] ({ref.frame})")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{ev.map_dir.name}: top view, {ev.alignment} alignment onto the reference")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, framealpha=0.85)
    ax.grid(alpha=0.25)
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")  # equal aspect leaves margins: crop them
    plt.close(fig)


def plot_errors(path: Path, ev) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 4.2), dpi=110)
    for tm, color, label in ((ev.odometry, "tab:orange", "odometry (before)"),
                             (ev.optimised, "tab:blue", "optimised (after)")):
        if tm is None:
            continue
        ax.plot(tm.distance, tm.errors, color=color, lw=1.1,
                label=f"{label}: RMSE {tm.ate['rmse']:.3f} m, max {tm.ate['max']:.3f} m")
    ax.set_xlabel("distance travelled along the reference [m]")
    ax.set_ylabel("translation error after alignment [m]")
    ax.set_ylim(bottom=0.0)
    ax.set_title("ATE along the path")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def _weights_of_false(lp) -> str:
    """The pose graph's robust weights of the false accepted loops, after their count."""
    return f" (robust weights {lp.false_weights_text})" if lp.false_weights else ""


def _f(x, fmt="{:.3f}") -> str:
    return "-" if x is None else fmt.format(x)


def markdown(ev) -> str:
    ref = ev.reference
    lines = [
        f"# Evaluation of `{ev.map_dir}`",
        "",
        f"Reference: `{ref.path}`{f' topic `{ref.topic}`' if ref.topic else ''}: {ref.source}, {len(ref)} records "
        f"({'full poses' if ref.has_orientation else 'positions only'}). Alignment: **{ev.alignment}** "
        "(Umeyama rigid fit of positions, no scale). "
        f"Poses paired by stamp within {ev.settings['tolerance_s']} s: "
        f"{len(ev.optimised.association)} of {ev.optimised.association.estimate_records} "
        f"optimised poses.",
        "",
        *[f"**Warning:** {w}\n" for w in ev.warnings],
        "| metric | odometry | optimised |",
        "|---|---|---|",
    ]
    rows = [("ATE RMSE m", lambda t: _f(t.ate["rmse"])), ("ATE mean m", lambda t: _f(t.ate["mean"])),
            ("ATE max m", lambda t: _f(t.ate["max"])),
            ("scale error ppm (Sim(3) fit)", lambda t: _f(t.scale["error_ppm"], "{:+.0f}")),
            ("ATE RMSE m, scale fitted", lambda t: _f(t.scale["ate_rmse_m"]))]
    for key in ev.optimised.rpe:
        rows.append((f"RPE {key} RMSE m", lambda t, k=key: _f(t.rpe[k]["rmse"], "{:.4f}")))
    rows += [("drift translation %", lambda t: _f(t.drift["translation_pct"], "{:.2f}")),
             ("drift rotation deg/m", lambda t: _f(t.drift["rotation_deg_per_m"], "{:.4f}")),
             ("poses paired", lambda t: f"{len(t.association)} / {t.association.estimate_records}")]
    for name, fn in rows:
        lines.append(f"| {name} | {fn(ev.odometry) if ev.odometry is not None else '-'} | {fn(ev.optimised)} |")
    d = ev.optimised.drift
    lines += ["", f"Drift over {', '.join(f'{x:g}' for x in d['lengths_m'])} m of reference path "
              f"({d['segments']} segments"
              + (f"; skipped as longer than the {d['reference_path_m']:.0f} m path: "
                 f"{', '.join(f'{x:g}' for x in d['skipped_lengths'])} m" if d["skipped_lengths"] else "") + ")."]
    lines += ["", "| loops | |", "|---|---|"]
    lp = ev.loops
    if lp is None:
        lines.append("| judged | no (see notes) |")
    else:
        lines += [f"| verified | {lp.verified} |", f"| accepted | {lp.accepted} |", f"| true | {lp.true_accepted} |",
                  f"| false | {lp.false_accepted}{_weights_of_false(lp)} |", f"| precision | {_f(lp.precision, '{:.3f}')} |",
                  f"| recall | {_f(lp.recall, '{:.3f}')} ({_f(lp.revisit_queries_found, '{}')} of "
                  f"{_f(lp.revisit_queries, '{}')} revisit queries) |"]
    lines += ["", f"![top view]({TOP_VIEW})", "", f"![translation error]({ERROR_PLOT})", "", "## Definitions", ""]
    from slam_pr.evaluation.evaluate import DEFINITIONS

    lines += [f"- **{k}**: {v}." for k, v in DEFINITIONS.items()]
    if ev.notes or (lp is not None and lp.notes):
        lines += ["", "## Notes", ""] + [f"- {n}" for n in ev.notes + (lp.notes if lp is not None else [])]
    return "\n".join(lines) + "\n"
