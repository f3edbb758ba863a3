"""The paper's evaluation protocol: recall@1 and recall@1% per sequence (Table III), the range
sweep of Fig. 5, and leave-one-out cross-validation over sequences.

Queries, database and hits are those of :mod:`pr_model.eval.metrics`: the queries of a sequence
at threshold r_th are its scans with a same-segment scan within r_th (2-D) among the scans more
than ``window`` (100) earlier (:func:`pr_model.data.tuples.loop_ground_truth`), computed from
``positions.txt`` and ``point_row_labels.pkl`` (not read from ``eval/``, so that every r_th
of the sweep uses one definition). A sequence without labels is taken as one segment, and one
without queries cannot be evaluated (:func:`protocol_queries`).
Models with the default Euclidean ``distance`` are ranked by
:func:`~pr_model.eval.metrics.earlier_topk_euclidean`; others (Scan Context's yaw-shift
distance) through their own ``rank`` (:func:`~pr_model.eval.metrics.earlier_topk`).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pr_model.atomic import atomic_path, atomic_write_text
from pr_model.data.tuples import loop_ground_truth
from pr_model.errors import DatasetError, PRModelError
from pr_model.eval.metrics import earlier_topk, earlier_topk_euclidean, one_percent_k, recall_at, true_revisit
from pr_model.horto import HortoSequence, read_sequence

ProgressFn = Callable[[int, int], None]
"""progress(done, total) while describing a sequence."""


def _as_sequence(seq: HortoSequence | str | Path) -> HortoSequence:
    return seq if isinstance(seq, HortoSequence) else read_sequence(seq)


def sequence_labels(seq: HortoSequence) -> np.ndarray:
    """Segment labels, or one segment (0) for every scan when the sequence has none."""
    return seq.labels if seq.labels is not None else np.zeros(len(seq), np.int64)


def uses_euclidean(model) -> bool:
    """True when the model keeps the default Euclidean descriptor distance and ranking."""
    from pr_model.models.base import PlaceRecognitionModel

    cls = type(model)
    return cls.distance is PlaceRecognitionModel.distance and cls.rank is PlaceRecognitionModel.rank


def check_protocol(r_th: float, window: int) -> None:
    """A ValueError unless ``r_th`` is a finite distance > 0 m and ``window`` a count of scans >= 0."""
    if not (math.isfinite(r_th) and r_th > 0):
        raise ValueError(f"r_th must be a finite distance > 0 m, got {r_th}")
    if window < 0:
        raise ValueError(f"window must be >= 0 scans, got {window}")


def protocol_queries(seq: HortoSequence, r_th: float, window: int) -> np.ndarray:
    """The query scans of ``seq``: those with a true revisit among the scans more than ``window``
    earlier. None (no scans, or no revisit) is a :class:`DatasetError` naming the sequence's
    folder, since recall over no query is undefined."""
    check_protocol(r_th, window)
    queries = loop_ground_truth(seq.positions, sequence_labels(seq), r_th, window).anchors
    if len(queries) == 0:
        why = "it has no scans" if len(seq) == 0 else (
            f"none of its {len(seq)} scans has a scan of its segment within r_th = {r_th:g} m among the scans more "
            f"than window = {window} earlier")
        raise DatasetError(f"{seq.root}: no queries to evaluate: {why}")
    return queries


# --- descriptors ------------------------------------------------------------------------------


def describe_sequence(model, seq: HortoSequence | str | Path, batch_size: int = 16,
                      progress: bool | ProgressFn | None = None, *, indices: Sequence[int] | None = None) -> np.ndarray:
    """(N, d) float32 descriptors of every scan (or of ``indices``, in that order), in eval mode.

    A scan without a finite point is a :class:`DatasetError`, a descriptor that is not finite
    (NaN weights, say) a :class:`PRModelError`; both name the scan's file.
    ``progress``: True for a rich progress bar, or a callable(done, total)."""
    seq = _as_sequence(seq)
    idx = np.arange(len(seq)) if indices is None else np.asarray(indices, np.int64)
    out = []
    bar = _Bar(progress, f"describing {seq.root.name}", len(idx))
    with bar:
        for start in range(0, len(idx), batch_size):
            chunk = idx[start : start + batch_size]
            clouds = [_cloud(seq, int(i)) for i in chunk]
            try:
                desc = model.describe_batch(clouds, batch_size=len(chunk))
            except ValueError:
                for i, cloud in zip(chunk, clouds):  # which scan: describe them one by one
                    try:
                        model.describe_batch([cloud])
                    except ValueError as e:
                        raise DatasetError(f"{seq.scan_paths[i]}: {e}") from None
                raise
            bad = ~np.isfinite(desc).all(axis=1)
            if bad.any():
                raise PRModelError(f"{seq.scan_paths[chunk[np.argmax(bad)]]}: {model.name} gives a descriptor that "
                                   "is not finite (NaN or infinite weights?)")
            out.append(desc)
            bar.advance(len(chunk))
    if not out:
        return np.zeros((0, model.descriptor_dim), np.float32)
    return np.concatenate(out).astype(np.float32, copy=False)


def _cloud(seq: HortoSequence, index: int) -> np.ndarray:
    """Scan ``index`` as a cloud; a scan without a finite point is an error naming its file."""
    from pr_model.models.base import as_cloud

    try:
        return as_cloud(seq.read_scan(index))
    except ValueError as e:
        raise DatasetError(f"{seq.scan_paths[index]}: {e}") from None


class _Bar:
    """A rich progress bar, a callback, or nothing."""

    def __init__(self, progress: bool | ProgressFn | None, label: str, total: int) -> None:
        self.fn = progress if callable(progress) else None
        self.rich = None
        if progress is True:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            console = Console(stderr=True)
            if console.is_terminal:  # a live bar only where someone watches it
                self.rich = Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                                     transient=True, console=console)
        self.total, self.done = total, 0

    def __enter__(self) -> _Bar:
        if self.rich is not None:
            self.rich.start()
            self.task = self.rich.add_task("", total=self.total)
        return self

    def advance(self, n: int) -> None:
        self.done += n
        if self.rich is not None:
            self.rich.update(self.task, completed=self.done)
        if self.fn is not None:
            self.fn(self.done, self.total)

    def __exit__(self, *exc: Any) -> None:
        if self.rich is not None:
            self.rich.stop()


# --- one sequence -----------------------------------------------------------------------------


def _topk(model, desc: np.ndarray, rows: np.ndarray, n: int, k: int, window: int, queries: np.ndarray) -> np.ndarray:
    """(n, k) top-k database scans (original indices) for ``queries``; ``desc[r]`` is the
    descriptor of scan ``rows[r]``, and only described scans can be retrieved."""
    if uses_euclidean(model) and np.array_equal(rows, np.arange(len(rows))):
        # Scans 0 .. m-1 described: the database of every query is inside them.
        out = np.full((n, k), -1, np.int64)
        out[: len(rows)] = earlier_topk_euclidean(desc, k, window)
        return out
    row_of = np.full(n, -1, np.int64)
    row_of[rows] = np.arange(len(rows))

    def rank(q: int, end: int, kk: int) -> np.ndarray:
        db = rows[rows < end]
        if len(db) == 0:
            return np.zeros(0, np.int64)
        idx, _ = model.rank(desc[row_of[q]][None], desc[row_of[db]], kk)
        return db[idx[0]]

    return earlier_topk(rank, n, k, window, queries.tolist())


def evaluate_sequence(model, seq: HortoSequence | str | Path, r_th: float = 10.0, window: int = 100,
                      ks: Sequence[int] = (1, 5, 10), *, queries: Sequence[int] | None = None, stride: int = 1,
                      descriptors: np.ndarray | None = None, batch_size: int = 16,
                      progress: bool | ProgressFn | None = None) -> dict[str, Any]:
    """recall@1, recall@1% and recall@k for ``ks`` of ``model`` on one sequence.

    Args:
        r_th: m; a retrieved scan is a true revisit within r_th (2-D) in the query's segment.
        window: scans; the database of query q is the scans with index < q - window.
        queries: restrict the queries to these scans (they must also satisfy the definition).
        stride: describe only every ``stride``-th database scan (validation on a budget): a query
            is kept only if a true revisit remains among them, and its 1 % is of the described
            database. With 1 (the default) this is exactly :func:`~pr_model.eval.metrics.recall_at`.
        descriptors: (N, d) descriptors of every scan, if already computed.

    Returns a dict with ``recall@1``, ``recall@1%``, ``recall@<k>``, ``queries`` (count),
    ``scans``, ``r_th``, ``window``. A sequence without queries is a :class:`DatasetError`
    (:func:`protocol_queries`); ``queries`` or ``stride`` that leave none give NaN recalls.
    """
    seq = _as_sequence(seq)
    q_all = protocol_queries(seq, r_th, window)
    n = len(seq)
    labels, positions = sequence_labels(seq), seq.positions
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    q = q_all if queries is None else np.intersect1d(q_all, np.asarray(queries, np.int64))
    ks = sorted({int(k) for k in ks})
    result: dict[str, Any] = {"scans": n, "r_th": float(r_th), "window": int(window), "labels": seq.labels is not None}
    if len(q) == 0:
        result.update({**{f"recall@{k}": math.nan for k in ks}, "recall@1%": math.nan, "queries": 0})
        return result
    last_db = int(q.max()) - window
    if stride == 1:
        rows = np.arange(n if queries is None else int(q.max()) + 1)
    else:
        rows = np.union1d(np.arange(0, max(last_db, 0), stride), q)
    if descriptors is not None:
        desc = np.asarray(descriptors)[rows]
    else:
        desc = describe_sequence(model, seq, batch_size, progress, indices=rows)
    if stride == 1:
        k_max = max(max(ks), one_percent_k(n, window))
        topk = _topk(model, desc, rows, n, k_max, window, q)
        rec = recall_at(topk, q, positions, labels, r_th, ks, window)
    else:
        db_sizes = np.searchsorted(rows, q - window)  # described scans with index < q - window
        keep = np.array([true_revisit(positions, labels, int(qq), rows[:m], r_th).any() for qq, m in zip(q, db_sizes)])
        q, db_sizes = q[keep], db_sizes[keep]
        if len(q) == 0:
            result.update({**{f"recall@{k}": math.nan for k in ks}, "recall@1%": math.nan, "queries": 0})
            return result
        k1 = np.maximum(1, np.round(0.01 * db_sizes).astype(int))
        topk = _topk(model, desc, rows, n, max(max(ks), int(k1.max())), window, q)
        hits = {str(k): 0 for k in ks} | {"1%": 0}
        for qq, kk in zip(q, k1):
            ok = true_revisit(positions, labels, int(qq), topk[qq], r_th)
            first = int(np.argmax(ok)) if ok.any() else None
            for k in ks:
                hits[str(k)] += first is not None and first < k
            hits["1%"] += first is not None and first < kk
        rec = {key: v / len(q) for key, v in hits.items()}
    result.update({f"recall@{k}": float(v) for k, v in rec.items()})
    result["queries"] = int(len(q))
    result["stride"] = int(stride)
    return result


# --- range sweep (Fig. 5) ---------------------------------------------------------------------


def segment_length(positions: np.ndarray, labels: np.ndarray) -> float:
    """m; the longest segment extent: the largest 2-D bounding-box diagonal of a segment's scans."""
    xy = np.asarray(positions, dtype=np.float64)[:, :2]
    best = 0.0
    for s in np.unique(labels[labels >= 0]):
        pts = xy[labels == s]
        best = max(best, float(np.linalg.norm(pts.max(0) - pts.min(0))))
    return best


def window_reach(positions: np.ndarray, labels: np.ndarray, window: int) -> float:
    """m; how far back (2-D) the recent-frame window reaches: the median distance between a scan
    and the latest scan of its database (``window`` + 1 scans earlier), over the scans that share
    a segment with it. Past this r_th a scan's own pass counts as a true revisit of it, so the
    query set takes in scans that were never revisited. NaN where no such pair exists."""
    xy = np.asarray(positions, dtype=np.float64)[:, :2]
    labels = np.asarray(labels)
    q = np.arange(window + 1, len(xy))
    last = q - window - 1
    same = (labels[q] == labels[last]) & (labels[q] >= 0)
    d = np.linalg.norm(xy[q] - xy[last], axis=1)[same]
    return float(np.median(d)) if len(d) else float("nan")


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


# --- leave-one-out cross-validation (Table III) -----------------------------------------------


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (np.integer, np.floating)):
        return _json_safe(value.item())
    return value


def write_json(path: str | Path, data: Any) -> None:
    """Atomic, standard JSON (NaN written as null)."""
    atomic_write_text(path, json.dumps(_json_safe(data), indent=2) + "\n")


def _fmt(v: Any) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.3f}"


def results_table(results: Mapping[str, Mapping[str, Mapping[str, Any]]], sequences: Sequence[str]) -> tuple[str, str]:
    """(CSV, Markdown) of Table III: a row per model, R@1 and R@1% per sequence, then their MEAN
    over the sequences evaluated. ``results[model][sequence]`` holds recall@1 and recall@1%."""
    header = ["model"] + [f"{s} {m}" for s in [*sequences, "MEAN"] for m in ("R@1", "R@1%")]
    rows = []
    for model, per_seq in results.items():
        vals = [(per_seq.get(s, {}).get("recall@1"), per_seq.get(s, {}).get("recall@1%")) for s in sequences]
        means = []
        for j in (0, 1):
            xs = [v[j] for v in vals if v[j] is not None and math.isfinite(v[j])]
            means.append(float(np.mean(xs)) if xs else None)
        rows.append((model, [*vals, tuple(means)]))
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    for model, vals in rows:
        writer.writerow([model] + ["" if x is None or not math.isfinite(x) else f"{x:.4f}" for v in vals for x in v])
    md = ["| Model | " + " | ".join(f"{s} R@1 / R@1%" for s in [*sequences, "MEAN"]) + " |",
          "|---|" + "---|" * (len(sequences) + 1)]
    for model, vals in rows:
        md.append(f"| {model} | " + " | ".join(f"{_fmt(a)} / {_fmt(b)}" for a, b in vals) + " |")
    return buf.getvalue(), "\n".join(md) + "\n"


def cross_validate(models: Mapping[str, Any], sequences: Sequence[str | Path], out_dir: str | Path, *,
                   r_th: float = 10.0, window: int = 100, batch_size: int = 16, sweep: bool = False,
                   progress: bool | Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Leave-one-out over ``sequences``: each trainable model is trained (:func:`~pr_model.train.trainer.train`)
    on all sequences but one and evaluated on that one; hand-crafted models (``trainable=False``,
    e.g. Scan Context) and checkpoints are evaluated on every sequence as they are.

    ``models`` maps a row name to a :class:`~pr_model.train.config.TrainConfig`, a
    :class:`~pr_model.train.config.CheckpointEntry` or a checkpoint path. Writes, in ``out_dir``:
    ``folds/<sequence>/<model>/`` (the training run and ``evaluation.json``, after each fold), and
    ``results.csv``, ``results.md``, ``results.json`` (Table III, rows = models, R@1 / R@1% per
    held-out sequence and their MEAN) once every fold is done, so that a failed run leaves no
    table that looks complete; all atomically. Model and sequence names must be usable as folder
    names. A fold whose ``evaluation.json`` exists for the same settings is not recomputed; an
    interrupted training run is resumed from its ``last.pt``.

    With ``sweep``, each fold also sweeps r_th (:func:`range_sweep`, in its ``evaluation.json``),
    and ``range_sweep_<sequence>.png`` draws every model's curves on that held-out sequence (the
    paper's Fig. 5). A fold done before without its sweep keeps its training and evaluation: its
    model describes the sequence again for the sweep alone.
    """
    from pr_model.checkpoint import load_model
    from pr_model.models import model_class
    from pr_model.train.config import CheckpointEntry, TrainConfig, check_folder_name
    from pr_model.train.data import sequence_names
    from pr_model.train.trainer import train

    check_protocol(r_th, window)
    if not models:
        raise PRModelError("no models to cross-validate")
    out_dir = Path(out_dir)
    paths = [Path(s) for s in sequences]
    names = sequence_names(paths)
    for name in names:
        check_folder_name(name, "sequence name", nested=True)  # a/horto where two are called horto
    if len(paths) < 2 and any(isinstance(m, TrainConfig) and model_class(m.model).trainable for m in models.values()):
        raise PRModelError("leave-one-out training needs at least two sequences")
    entries: dict[str, Any] = {}
    for name, m in models.items():
        check_folder_name(name, "model name")
        entries[name] = CheckpointEntry(checkpoint=Path(m)) if isinstance(m, (str, Path)) else m
    for path in paths:  # before any fold: each sequence is the test set of one
        protocol_queries(read_sequence(path), r_th, window)
    figures = sweep_figure_paths(out_dir, names) if sweep else {}
    results: dict[str, dict[str, Any]] = {name: {} for name in entries}
    verbs = {"cached": "reusing", "fold": "running", "sweep": "sweeping r_th (the fold's result reused)"}

    def notify(**event: Any) -> None:
        if callable(progress):
            progress(event)
        elif progress is True:
            from rich.console import Console

            Console(stderr=True).print(f"fold {event['sequence']} / {event['model']}: {verbs[event['event']]}",
                                       highlight=False)

    def fold_model(entry: Any, checkpoint: str | Path | None):
        if isinstance(entry, CheckpointEntry):
            return load_model(entry.checkpoint, "auto")
        if not model_class(entry.model).trainable:
            return entry.build_model()
        return load_model(checkpoint, entry.device)

    for held, held_name in zip(paths, names):
        train_on = [p for p in paths if p != held]
        for name, entry in entries.items():
            fold = out_dir / "folds" / held_name / name
            settings = {"entry": entry.model_dump(mode="json", by_alias=True), "train_on": [str(p) for p in train_on],
                        "r_th": r_th, "window": window}
            cached = fold / "evaluation.json"
            bar = True if progress is True else None
            if cached.is_file():
                previous = json.loads(cached.read_text(encoding="utf-8"))
                if previous.get("settings") != _json_safe(settings):
                    raise PRModelError(f"{fold}: holds a result of other settings; use another output folder")
                evaluation = previous["evaluation"]
                if not sweep or "sweep" in evaluation:
                    results[name][held_name] = evaluation
                    notify(event="cached", model=name, sequence=held_name)
                    continue
                notify(event="sweep", model=name, sequence=held_name)
                model = fold_model(entry, evaluation.get("checkpoint"))
                desc = describe_sequence(model, held, batch_size, bar)
            else:
                notify(event="fold", model=name, sequence=held_name)
                checkpoint = None
                if isinstance(entry, TrainConfig) and model_class(entry.model).trainable:
                    run = fold / "train"
                    checkpoint = train(entry, train_on, run, resume=(run / "last.pt").is_file(), progress=progress).checkpoint
                model = fold_model(entry, checkpoint)
                desc = describe_sequence(model, held, batch_size, bar)
                evaluation = evaluate_sequence(model, held, r_th, window, descriptors=desc)
                if checkpoint is not None:
                    evaluation["checkpoint"] = str(checkpoint)
            if sweep:
                evaluation["sweep"] = range_sweep(model, held, window=window, descriptors=desc)
            write_json(cached, {"settings": settings, "evaluation": evaluation})
            results[name][held_name] = _json_safe(evaluation)
    csv_text, md_text = results_table(results, names)
    atomic_write_text(out_dir / "results.csv", csv_text)
    atomic_write_text(out_dir / "results.md", md_text)
    write_json(out_dir / "results.json", {"sequences": names, "r_th": r_th, "window": window, "results": results})
    for held_name, path in figures.items():
        plot_range_sweep({name: results[name][held_name]["sweep"] for name in entries}, path, title=held_name)
    return {"sequences": names, "results": results, "csv": out_dir / "results.csv", "markdown": out_dir / "results.md",
            "figures": figures}


__all__ = [
    "check_protocol", "cross_validate", "describe_sequence", "evaluate_sequence", "plot_range_sweep",
    "protocol_queries", "range_sweep", "results_table", "segment_length", "sweep_figure_paths", "uses_euclidean",
    "window_reach", "write_json",
]
