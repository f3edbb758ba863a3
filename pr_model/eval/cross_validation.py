"""Leave-one-out cross-validation over sequences (the paper's Table III): each model trained on
all sequences but one and evaluated on that one, the table written as CSV and Markdown."""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pr_model.atomic import atomic_write_text
from pr_model.errors import PRModelError
from pr_model.eval.protocol import (
    check_protocol, describe_sequence, evaluate_sequence, json_safe, protocol_queries, write_json,
)
from pr_model.eval.range_sweep import plot_range_sweep, range_sweep, sweep_figure_paths
from pr_model.horto import read_sequence


def _fmt(v: Any) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.3f}"


def results_table(results: Mapping[str, Mapping[str, Mapping[str, Any]]], sequences: Sequence[str]) -> tuple[str, str]:
    """(CSV, Markdown) of Table III: a row per model, R@1 and R@1% per sequence, then their MEAN
    over the sequences evaluated. ``results[model][sequence]`` holds recall@1 and recall@1%. Under
    the Markdown table, a line for each sequence with queries whose only revisit is their own pass
    (:func:`~pr_model.eval.protocol.own_pass_queries`), saying how many."""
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
    notes = []
    for s in sequences:  # the queries are the sequence's, whichever model: the first that reports them
        ev = next((per_seq[s] for per_seq in results.values() if per_seq.get(s, {}).get("own_pass_queries")), None)
        if ev is not None:
            notes.append(f"- {s}: {ev['own_pass_queries']} of the {ev['queries']} queries have no revisit but their own "
                         f"pass (the window of {ev['window']} scans reaches back a median of "
                         f"{ev['window_reach_m']:.1f} m; r_th {ev['r_th']:g} m)")
    if notes:
        md += ["", *notes]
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
                if previous.get("settings") != json_safe(settings):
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
            results[name][held_name] = json_safe(evaluation)
    csv_text, md_text = results_table(results, names)
    atomic_write_text(out_dir / "results.csv", csv_text)
    atomic_write_text(out_dir / "results.md", md_text)
    write_json(out_dir / "results.json", {"sequences": names, "r_th": r_th, "window": window, "results": results})
    for held_name, path in figures.items():
        plot_range_sweep({name: results[name][held_name]["sweep"] for name in entries}, path, title=held_name)
    return {"sequences": names, "results": results, "csv": out_dir / "results.csv", "markdown": out_dir / "results.md",
            "figures": figures}


__all__ = ["cross_validate", "results_table"]
