"""The ``pr-model`` command line: train, evaluate, cross-validate and describe HORTO-3DLM sequences.

Heavy imports (torch, the models) live inside the commands, so ``--help`` is instant. Errors in
the input (bad folders, files, settings, clouds) print one red line and exit with status 1;
``--debug`` shows the full traceback instead. Multi-GPU training:
``torchrun --nproc_per_node 4 -m pr_model.cli train DATA... --out DIR``.
"""

from __future__ import annotations

import os
import sys
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(
    name="pr-model",
    help="LiDAR place recognition (SPVSoAP3D and baselines) on HORTO-3DLM-layout sequences.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)
_state = {"debug": False}


class Mode(str, Enum):
    lazy = "lazy"
    batch_hard = "batch_hard"


def _main_rank() -> bool:
    return int(os.environ.get("RANK", "0")) == 0


def _echo(text: str) -> None:
    if _main_rank():
        from rich.console import Console

        Console().print(text, highlight=False, soft_wrap=True)


def _version(value: bool) -> None:
    if value:
        from pr_model import __version__

        typer.echo(f"pr-model {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks on errors."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    _state["debug"] = debug


@app.command()
def train(
    data: list[Path] = typer.Argument(..., help="Training sequence folders (HORTO-3DLM layout)."),
    out: Path = typer.Option(..., "--out", "-o", help="Run folder: checkpoints, history.json, train_config.yaml."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="TrainConfig YAML (see dump-config)."),
    model: Optional[str] = typer.Option(None, "--model", "-m", help="Model name (spvsoap3d, logg3d, pointnetvlad, ...)."),
    assignments: list[str] = typer.Option([], "--set", "-s", help="key=value override; model_config.cr=0.32 reaches the model."),
    epochs: Optional[int] = typer.Option(None, "--epochs", "-e", min=1, help="Number of epochs."),
    mode: Optional[Mode] = typer.Option(None, "--mode", help="lazy (the paper's tuples) or batch_hard (in-batch negatives)."),
    resume: bool = typer.Option(False, "--resume", "-r", help="Continue from OUT/last.pt (same config; --epochs may grow)."),
    site: list[str] = typer.Option([], "--site", help="DIR,DIR[,...]: training sequences that record one site in one "
                                   "frame with one segment numbering (another day, another season); their tuples also "
                                   "pair scans across them. Repeat for each site."),
) -> None:
    """Train a model; validation on held-out segments of the training sequences."""
    from pr_model.train.config import TrainConfig, apply_assignments, read_yaml

    if config is None and resume and (out / "train_config.yaml").is_file():
        config = out / "train_config.yaml"
    base = read_yaml(config) if config is not None else None
    if base is None:
        base = {}
    elif not isinstance(base, dict):
        raise _error(f"{config}: expected a mapping of settings, got {type(base).__name__}")
    elif isinstance(base.get("init_backbone"), str):  # relative to the YAML's folder, as in cv.yaml
        base["init_backbone"] = str((config.parent / base["init_backbone"]).resolve())
    if model is not None:
        base["model"] = model
    base = apply_assignments(base, list(assignments))
    if epochs is not None:
        base["epochs"] = epochs
    if mode is not None:
        base["mode"] = mode.value
    cfg = TrainConfig.parse(base, str(config) if config else "settings")
    sites = [_site(value, data) for value in site]

    from pr_model.train.trainer import train as run

    result = run(cfg, data, out, sites=sites, resume=resume, progress=True)
    best = "-" if result.best_recall is None else f"{result.best_recall:.3f}"
    _echo(f"trained {cfg.model} for {result.epochs} epochs; best validation recall@1 {best}; checkpoint {result.checkpoint}")


def _site(value: str, data: list[Path]) -> list[int]:
    """``--site DIR,DIR``: the indices of those folders among the training sequences."""
    resolved = [p.resolve() for p in data]
    members = []
    for part in (v.strip() for v in value.split(",")):
        path = Path(part).resolve()
        if path not in resolved:
            raise _error(f"--site {value}: {part} is not one of the training sequences given")
        members.append(resolved.index(path))
    return members


PRETRAINED_HELP = "The default SPVSoAP3D shipped with pr_model (pr_model.load_pretrained())."


def _load(checkpoint: Optional[Path], model: Optional[str], pretrained: bool, device: str):
    from pr_model.device import resolve_device
    from pr_model.models import build_model, model_class

    if (checkpoint is not None) + (model is not None) + pretrained != 1:
        raise _error("give exactly one of --checkpoint CKPT, --pretrained or --model NAME")
    target = resolve_device(device)  # checked even for a hand-crafted model, which runs on the CPU
    if pretrained:
        from pr_model.checkpoint import load_pretrained

        return load_pretrained(target)
    if checkpoint is not None:
        from pr_model.checkpoint import load_model

        return load_model(checkpoint, target)
    if model_class(model).trainable:
        raise _error(f"model {model!r} is learned: give a trained --checkpoint, or --pretrained for the shipped "
                     "SPVSoAP3D (only hand-crafted models run untrained)")
    return build_model(model)


def _error(message: str):
    from pr_model.errors import PRModelError

    return PRModelError(message)


@app.command()
def evaluate(
    ctx: typer.Context,
    data: list[Path] = typer.Argument(..., help="Sequence folders to evaluate on."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder for evaluation.json and the sweep PNGs."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", "-k", help="A trained checkpoint (.pt)."),
    pretrained: bool = typer.Option(False, "--pretrained", help=PRETRAINED_HELP),
    model: Optional[str] = typer.Option(None, "--model", "-m", help="A hand-crafted model instead (scancontext)."),
    r_th: float = typer.Option(10.0, "--r-th", help="m; a retrieved scan within r_th in the same segment is a hit."),
    window: int = typer.Option(100, "--window", help="scans; the database of query q is scans < q - window."),
    sweep: bool = typer.Option(False, "--sweep", help="Also sweep r_th from 1 m to the segment length (Fig. 5)."),
    batch_size: int = typer.Option(16, "--batch-size", "-b", min=1, help="Clouds per forward pass."),
    device: str = typer.Option("auto", "--device", help="auto, cpu, cuda, cuda:1, ..."),
    database: Optional[Path] = typer.Option(
        None, "--database", help="Look each sequence's scans up in all of this sequence instead: another day or "
        "season of the same site, in the same frame and segment numbering (not the paper's protocol; no --window)."),
) -> None:
    """Recall@1, @5, @10 and @1% per sequence (paper Table III); --sweep adds Fig. 5."""
    from pr_model.eval.protocol import check_protocol, describe_sequence, evaluate_sequence, protocol_queries, write_json
    from pr_model.eval.range_sweep import plot_range_sweep, range_sweep, sweep_figure_paths
    from pr_model.horto import read_sequence
    from pr_model.train.data import sequence_names

    check_protocol(r_th, window)
    if database is not None and sweep:
        raise _error("--sweep is the paper's Fig. 5, within each sequence; it does not combine with --database")
    if database is not None and ctx.get_parameter_source("window").name != "DEFAULT":
        raise _error("--window is the paper's recent-frame window, within a sequence; with --database every scan "
                     "of the database is searched")
    net = _load(checkpoint, model, pretrained, device)
    names = sequence_names([*data, database] if database is not None else data)  # distinct from the database's
    db_name = names.pop() if database is not None else None
    figures = sweep_figure_paths(out, names) if sweep else {}
    sequences = [read_sequence(path) for path in data]
    if pretrained:  # reported as the checkpoint it is
        from pr_model.checkpoint import PRETRAINED

        checkpoint = PRETRAINED
    report = {"model": net.name, "config": net.config, "checkpoint": str(checkpoint) if checkpoint else None,
              "r_th": r_th, "window": window, "sequences": {}}
    if database is not None:
        _evaluate_across(net, sequences, names, read_sequence(database), db_name, report, r_th, batch_size)
        write_json(out / "evaluation.json", report)
        _echo(f"wrote {out / 'evaluation.json'}")
        return
    for seq in sequences:  # a sequence without queries fails before any is described
        protocol_queries(seq, r_th, window)
    label = net.name if checkpoint is None else f"{net.name} ({checkpoint.name})"
    for seq, name in zip(sequences, names):
        desc = describe_sequence(net, seq, batch_size, progress=True)
        res = evaluate_sequence(net, seq, r_th, window, descriptors=desc)
        if sweep:
            res["sweep"] = range_sweep(net, seq, window=window, descriptors=desc)
            res["sweep_png"] = str(figures[name])
        report["sequences"][name] = res
        _echo(f"{name}: recall@1 {res['recall@1']:.3f}  recall@1% {res['recall@1%']:.3f}  ({res['queries']} queries)")
        if res.get("own_pass_queries"):
            rest = res["revisits_only"]
            _echo(f"[yellow]warning[/yellow]: {name}: {res['own_pass_queries']} of the {res['queries']} queries have no "
                  f"revisit but their own pass, where the window of {window} scans reaches back less than r_th = "
                  f"{r_th:g} m (a median of {res['window_reach_m']:.1f} m here). The paper's protocol counts them; "
                  f"a larger --window leaves them out. Over the {rest['queries']} true revisits alone: recall@1 "
                  f"{rest['recall@1']:.3f}  recall@1% {rest['recall@1%']:.3f}")
    if sweep:  # the figures, like the report, only once every sequence is done
        for name, res in report["sequences"].items():
            plot_range_sweep({label: res["sweep"]}, res["sweep_png"], title=name)
    write_json(out / "evaluation.json", report)
    _echo(f"wrote {out / 'evaluation.json'}")


def _evaluate_across(net, sequences, names, db, db_name: str, report: dict, r_th: float, batch_size: int) -> None:
    """``pr-model evaluate --database``: each sequence's scans looked up in all of ``db``."""
    from pr_model.eval.across import across_queries, evaluate_across
    from pr_model.eval.protocol import describe_sequence

    report.update({"protocol": "across sequences (pr_model.eval.across)", "database": str(db.root), "database_name": db_name,
                   "window": None})
    for seq in sequences:  # a sequence without queries fails before any is described
        across_queries(seq, db, r_th)
    db_desc = describe_sequence(net, db, batch_size, progress=True)
    for seq, name in zip(sequences, names):
        res = evaluate_across(net, seq, db, r_th, database_descriptors=db_desc, batch_size=batch_size, progress=True)
        report["sequences"][name] = res
        _echo(f"{name} in {db_name}: recall@1 {res['recall@1']:.3f}  recall@1% {res['recall@1%']:.3f}  "
              f"({res['queries']} queries, {res['database_scans']} database scans)")


@app.command("cross-validate")
def cross_validate(
    data: list[Path] = typer.Argument(..., help="All sequence folders; each is held out once."),
    config: Path = typer.Option(..., "--config", "-c", help="YAML with 'models' (name: TrainConfig or {checkpoint: "
                                "PATH}), r_th, window; its relative paths are read from its folder."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder for folds/, results.csv, results.md."),
    batch_size: int = typer.Option(16, "--batch-size", "-b", min=1, help="Clouds per forward pass when describing."),
    sweep: bool = typer.Option(False, "--sweep", help="Also sweep r_th on each held-out sequence: every model's "
                               "curves in OUT/range_sweep_<sequence>.png (Fig. 5)."),
) -> None:
    """Leave-one-out cross-validation (paper Table III); reruns skip the folds already done."""
    from pr_model.eval.cross_validation import cross_validate as run
    from pr_model.train.config import CrossValidationConfig

    cv = CrossValidationConfig.from_yaml(config)
    result = run(dict(cv.models), data, out, r_th=cv.r_th, window=cv.window, batch_size=batch_size, sweep=sweep,
                 progress=True)
    if _main_rank():
        typer.echo(result["markdown"].read_text(encoding="utf-8"))
        for path in result["figures"].values():
            typer.echo(f"wrote {path}")


@app.command()
def describe(
    data: Path = typer.Argument(..., help="One sequence folder."),
    out: Path = typer.Option(..., "--out", "-o", help="Output .npy: (N, d) float32, one row per scan."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", "-k", help="A trained checkpoint (.pt)."),
    pretrained: bool = typer.Option(False, "--pretrained", help=PRETRAINED_HELP),
    model: Optional[str] = typer.Option(None, "--model", "-m", help="A hand-crafted model instead (scancontext)."),
    batch_size: int = typer.Option(16, "--batch-size", "-b", min=1, help="Clouds per forward pass."),
    device: str = typer.Option("auto", "--device", help="auto, cpu, cuda, cuda:1, ..."),
) -> None:
    """Descriptors of every scan of a sequence, as a .npy array."""
    import numpy as np

    from pr_model.atomic import atomic_path
    from pr_model.eval.protocol import describe_sequence

    net = _load(checkpoint, model, pretrained, device)
    desc = describe_sequence(net, data, batch_size, progress=True)
    with atomic_path(out) as tmp, open(tmp, "wb") as f:
        np.save(f, desc)
    _echo(f"wrote {out}: {desc.shape[0]} x {desc.shape[1]} descriptors")


@app.command("dump-config")
def dump_config(model: str = typer.Option("spvsoap3d", "--model", "-m", help="Model whose defaults to include.")) -> None:
    """Print a complete training config (YAML) with the model's default settings."""
    from pr_model.models import model_parameters
    from pr_model.train.config import TrainConfig

    cfg = TrainConfig.parse({"model": model, "model_config": model_parameters(model)})
    typer.echo(cfg.to_yaml(), nl=False)


def main() -> None:
    """Console entry point: known errors become one red line on stderr and exit status 1."""
    try:
        app()
    except Exception as e:  # noqa: BLE001 - filtered just below
        from pr_model.errors import PRModelError, print_error

        if _state["debug"] or not isinstance(e, (PRModelError, ValueError, OSError)):
            raise
        print_error(e)
        sys.exit(1)


if __name__ == "__main__":
    main()
