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
