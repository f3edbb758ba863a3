"""Figures a person would rather look at than read. matplotlib is imported lazily (Agg)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pr_model.atomic import atomic_path
from slam_pr.segments import Segments


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_segments(ax, segments: Segments) -> None:
    """Shade each segment (rows blue, headlands orange) and write its name in it."""
    from matplotlib.patches import Polygon

    for s in segments:
        color = "tab:blue" if s.kind == "row" else "tab:orange"
        ax.add_patch(Polygon(s.polygon, closed=True, facecolor=color, alpha=0.12, edgecolor=color, lw=0.8))
        cx, cy = s.polygon.mean(axis=0)
        ax.text(cx, cy, s.name, ha="center", va="center", fontsize=7, color=color, alpha=0.9)


def plot_site(
    path: str | Path,
    segments: Segments,
    trajectory_xy: np.ndarray,
    *,
    foliage_xy: np.ndarray | None = None,
    solids: np.ndarray | None = None,
    gnss_xy: np.ndarray | None = None,
    title: str = "",
) -> None:
    """Top view: foliage (green dots), solid structure as (T, 3, 2) triangles (grey), segments,
    the drive coloured by time, and GNSS fixes."""
    from matplotlib.collections import PolyCollection

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(11, 6.5), dpi=110)
    if foliage_xy is not None and len(foliage_xy):
        ax.scatter(foliage_xy[:, 0], foliage_xy[:, 1], s=0.05, c="tab:green", alpha=0.5, rasterized=True, label="foliage")
    if solids is not None and len(solids):
        ax.add_collection(PolyCollection(solids, facecolors="0.3", edgecolors="0.3", linewidths=0.2, rasterized=True))
    draw_segments(ax, segments)
    t = np.linspace(0, 1, len(trajectory_xy))
    sc = ax.scatter(trajectory_xy[:, 0], trajectory_xy[:, 1], c=t, cmap="viridis", s=1.5, zorder=3, label="sensor path")
    ax.plot(*trajectory_xy[0], "k^", ms=8, label="start")
    if gnss_xy is not None and len(gnss_xy):
        ax.scatter(gnss_xy[:, 0], gnss_xy[:, 1], s=0.5, c="tab:red", alpha=0.4, zorder=1, label="GNSS fixes")
    fig.colorbar(sc, ax=ax, shrink=0.6, label="fraction of the sequence")
    ax.set_aspect("equal")
    ax.set_xlabel(f"x [m] ({segments.frame} frame)")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    legend = ax.legend(loc="upper right", fontsize=7)
    for handle in legend.legend_handles:
        if hasattr(handle, "set_sizes"):
            handle.set_sizes([12])
    fig.tight_layout()
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


#: how each kind of loop is drawn: colour, line width, legend label
LOOP_STYLES = {"rejected": ("0.55", 0.7, "rejected candidates"), "unjudged": ("tab:cyan", 2.0, "accepted loops"),
               "true": ("tab:green", 2.2, "accepted loops, true"), "false": ("tab:red", 2.2, "accepted loops, FALSE")}


def draw_loops(ax, groups: dict[str, list]) -> None:
    """Each loop as a line between its two keyposes' positions, ``groups`` keyed as
    :data:`LOOP_STYLES` (lists of ``[xy_a, xy_b]``), with its count in the legend."""
    from matplotlib.collections import LineCollection

    for key, (color, lw, label) in LOOP_STYLES.items():
        if groups.get(key):
            ax.add_collection(LineCollection(groups[key], colors=color, linewidths=lw, zorder=5,
                                             label=f"{label} ({len(groups[key])})"))
            ends = np.array(groups[key]).reshape(-1, 2)
            ax.plot(ends[:, 0], ends[:, 1], "o", color=color, ms=2.5 if key == "rejected" else 3.5, zorder=5)


MAP_POINTS = 200_000  # drawn at most; a top view needs no more


def plot_map(path: str | Path, points: np.ndarray, odometry_xy: np.ndarray, trajectory_xy: np.ndarray,
             loops: dict[str, list], segments: Segments | None = None, title: str = "") -> None:
    """Top view of a mapped run in the map frame: the map's points coloured by height, the
    segments, the odometry and the loop-closed trajectory, and the loops."""
    plt = _pyplot()
    xy = trajectory_xy if len(trajectory_xy) else np.zeros((1, 2))
    span = np.ptp(xy, axis=0) + 20.0
    fig, ax = plt.subplots(figsize=(12, float(np.clip(9.0 * span[1] / span[0], 3.5, 10.0)) + 1.0), dpi=110)
    if len(points):
        shown = points[np.random.default_rng(0).permutation(len(points))[:MAP_POINTS]]
        lo, hi = np.percentile(shown[:, 2], [2, 98])
        ax.scatter(shown[:, 0], shown[:, 1], c=np.clip(shown[:, 2], lo, hi), cmap="Greys", s=0.08, alpha=0.6,
                   rasterized=True, zorder=1)
    if segments is not None and len(segments):
        draw_segments(ax, segments)
    ax.plot(odometry_xy[:, 0], odometry_xy[:, 1], color="tab:orange", lw=1.0, ls="--", label="odometry", zorder=3)
    ax.plot(trajectory_xy[:, 0], trajectory_xy[:, 1], color="tab:blue", lw=1.2, label="loop-closed trajectory",
            zorder=4)
    ax.plot(*xy[0], "k^", ms=8, label="start", zorder=6)
    draw_loops(ax, loops)
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x [m] (map frame: the first scan's)")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, framealpha=0.85)
    ax.grid(alpha=0.25)
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")  # equal aspect leaves margins: crop them
    plt.close(fig)

