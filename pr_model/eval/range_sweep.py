"""The range sweep of the paper's Fig. 5: recall@1 and recall@10 as r_th goes from 1 m to the
segment length, from one description and one ranking of a sequence, and its figure."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pr_model.atomic import atomic_path
from pr_model.data.tuples import loop_ground_truth
from pr_model.errors import PRModelError
from pr_model.eval.metrics import one_percent_k, recall_at
from pr_model.eval.protocol import (
    ProgressFn, _as_sequence, _topk, check_protocol, describe_sequence, sequence_labels, window_reach,
)
from pr_model.horto import HortoSequence


def segment_length(positions: np.ndarray, labels: np.ndarray) -> float:
    """m; the longest segment extent: the largest 2-D bounding-box diagonal of a segment's scans."""
    xy = np.asarray(positions, dtype=np.float64)[:, :2]
    best = 0.0
    for s in np.unique(labels[labels >= 0]):
        pts = xy[labels == s]
        best = max(best, float(np.linalg.norm(pts.max(0) - pts.min(0))))
    return best


def range_sweep(model, seq: HortoSequence | str | Path, r_ths: Sequence[float] | None = None, window: int = 100, *,
                steps: int = 20, descriptors: np.ndarray | None = None, batch_size: int = 16,
                progress: bool | ProgressFn | None = None) -> dict[str, Any]:
    """recall@1 and recall@10 as r_th goes from 1 m to the segment length (``steps`` values),
    from one description and one ranking of the sequence. The query set grows with r_th, and
    past ``window_reach_m`` (:func:`window_reach`) it takes in scans of the query's own pass:
    recall then falls although the model is the same."""
    seq = _as_sequence(seq)
    n = len(seq)
    labels, positions = sequence_labels(seq), seq.positions
    length = segment_length(positions, labels)
    if r_ths is None:
        r_ths = np.unique(np.round(np.linspace(1.0, max(1.0, length), steps), 2))
    r_ths = [float(r) for r in r_ths]
    for r in r_ths:
        check_protocol(r, window)
    desc = describe_sequence(model, seq, batch_size, progress) if descriptors is None else np.asarray(descriptors)
    k = max(10, one_percent_k(n, window))
    q_max = loop_ground_truth(positions, labels, max(r_ths), window).anchors
    topk = _topk(model, desc, np.arange(n), n, k, window, q_max)
    out: dict[str, Any] = {"r_th": r_ths, "recall@1": [], "recall@10": [], "queries": [], "segment_length": length,
                           "window": int(window), "window_reach_m": window_reach(positions, labels, window)}
    for r in r_ths:
        q = loop_ground_truth(positions, labels, r, window).anchors
        rec = recall_at(topk, q, positions, labels, r, (1, 10), window)
        out["recall@1"].append(float(rec["1"]))
        out["recall@10"].append(float(rec["10"]))
        out["queries"].append(int(len(q)))
    return out


def sweep_figure_paths(out_dir: str | Path, names: Sequence[str]) -> dict[str, Path]:
    """OUT/range_sweep_<name>.png for each sequence's report name, flat in OUT: ``a/horto`` (two
    sequences called horto) draws range_sweep_a_horto.png. Two names that give one file are an error."""
    figures: dict[str, Path] = {}
    for name in names:
        path = Path(out_dir) / f"range_sweep_{name.replace('/', '_')}.png"
        clash = next((other for other, p in figures.items() if p == path), None)
        if clash is not None:
            raise PRModelError(f"range sweep: sequences {clash} and {name} would both draw {path}; "
                               "rename one of their folders")
        figures[name] = path
    return figures


def plot_range_sweep(results: Mapping[str, Mapping[str, Any]], path: str | Path, title: str | None = None) -> Path:
    """PNG of recall@1 and recall@10 against r_th (paper Fig. 5), one line per model, sweeps of one
    sequence. The number of queries at each r_th is drawn too (grey, right axis), and the
    window's reach (:func:`window_reach`), past which a query's own pass counts as a revisit."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    first = next(iter(results.values()))
    reach = first.get("window_reach_m", float("nan"))
    fig = Figure(figsize=(10, 4), dpi=120)
    axes = fig.subplots(1, 2, sharey=True)
    for ax, key in zip(axes, ("recall@1", "recall@10")):
        for name, sweep in results.items():
            ax.plot(sweep["r_th"], sweep[key], marker="o", markersize=3, label=name)
        if reach is not None and math.isfinite(reach) and reach <= max(first["r_th"]):
            ax.axvline(reach, color="grey", linestyle=":", label=f"window reach {reach:.1f} m: own pass counts past it")
        counts = ax.twinx()
        counts.plot(first["r_th"], first["queries"], color="grey", linestyle="--", linewidth=1, label="queries (right axis)")
        counts.set_ylim(0, 1.02 * max(1, max(first["queries"])))
        counts.tick_params(axis="y", colors="grey")
        ax.set_xlabel("r_th (m)")
        ax.set_title(key)
        ax.set_ylim(0, 1.02)
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("recall")
    counts.set_ylabel("queries", color="grey")
    lines = [h for a in (axes[1], counts) for h in a.get_legend_handles_labels()[0]]
    axes[1].legend(lines, [h.get_label() for h in lines], loc="lower right", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


__all__ = ["plot_range_sweep", "range_sweep", "segment_length", "sweep_figure_paths"]
