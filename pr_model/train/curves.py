"""``training.png``: a training run's curves, redrawn after every epoch from its ``history.json``.

Left, the triplet loss of each epoch. Right, the validation recall@1 and recall@1% on the held-out
segments, from the model training started from (epoch 0) on, with the epoch of ``best.pt``
marked. A run whose recall never rises above epoch 0 has not helped, whatever its loss did.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from pr_model.atomic import atomic_path


def _recall(val: dict | None, key: str) -> float:
    value = (val or {}).get(key)
    return math.nan if value is None else float(value)


def history_figure(history: dict[str, Any]):
    """A matplotlib Figure of ``history`` (the trainer's ``history.json``): loss, then recalls."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    epochs = history.get("epochs", [])
    numbers = [e["epoch"] for e in epochs]
    initial = history.get("initial", {}).get("val")
    fig = Figure(figsize=(10, 4), dpi=110)
    loss_ax, recall_ax = fig.subplots(1, 2)
    loss_ax.plot(numbers, [math.nan if e.get("loss") is None else e["loss"] for e in epochs], marker="o", markersize=3)
    loss_ax.set_xlabel("epoch")
    loss_ax.set_ylabel("triplet loss")
    loss_ax.set_title("training loss")
    for key in ("recall@1", "recall@1%"):
        x = ([0] if initial is not None else []) + numbers
        y = ([_recall(initial, key)] if initial is not None else []) + [_recall(e.get("val"), key) for e in epochs]
        recall_ax.plot(x, y, marker="o", markersize=3, label=key)
    best = history.get("best") or {}
    if best.get("epoch") is not None and best.get("recall@1") is not None:
        recall_ax.plot([best["epoch"]], [best["recall@1"]], marker="*", markersize=12, linestyle="none",
                       color="black", label=f"best.pt (epoch {best['epoch']})")
    recall_ax.set_xlabel("epoch (0: before training)")
    recall_ax.set_ylim(0, 1.02)
    recall_ax.set_title("validation (held-out segments)")
    recall_ax.legend(loc="best")
    for ax in (loss_ax, recall_ax):
        ax.grid(True, alpha=0.3)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    config = history.get("config", {})
    fig.suptitle(f"{config.get('model', '?')} ({config.get('mode', '?')} mode)")
    fig.tight_layout()
    return fig


def plot_history(history: dict[str, Any], path: str | Path) -> Path:
    """Draw ``history`` to the PNG ``path``, atomically."""
    path = Path(path)
    with atomic_path(path) as tmp:
        history_figure(history).savefig(tmp, format="png")
    return path


__all__ = ["history_figure", "plot_history"]
