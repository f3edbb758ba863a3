"""The training loop: tuples -> one batched forward -> triplet loss -> AdamW, with validation on
held-out segments of the training sequences and resumable checkpoints.

Validation differs from the reference on purpose. The reference validated every epoch on the
held-out TEST sequence and kept the checkpoint that scored best there, so its reported test
recall was selected on the test data (a leak). Here validation uses only the training
sequences: a fraction of each one's segments is held out (no cloud of them is trained on, see
:mod:`pr_model.train.data`) and recall@1 / recall@1% are measured on their loop queries against
the whole earlier sequence; for sequences given as one site, also the held-out scans of each
looked up among the scans of the others. ``best.pt`` is chosen by that validation recall@1; the test
sequence is touched only by the evaluation (:mod:`pr_model.eval.protocol`).

Modes. ``lazy`` is the paper's LazyTriplet: each tuple is an anchor, its closest positive and
``num_negatives`` (20) negatives, and only the hardest negative counts (2 + 20 forwards per
tuple). ``batch_hard`` is a cheaper variant: a step holds ``batch_size`` (anchor, positive) pairs
from one sequence (or site) and the hardest negative of each anchor is taken among the other clouds of the
step that are valid negatives (another segment and farther than ``neg_radius``): 2 forwards per
tuple, but the negatives are whatever else the batch holds, not 20 chosen per tuple.

Output folder: ``train_config.yaml`` (the full config), ``history.json`` (the validation recalls
of the initial model, then per epoch: loss, the validation recalls, seconds, tuples/s),
``training.png`` (the loss and validation recalls by epoch, :mod:`pr_model.train.curves`),
``last.pt`` (every ``checkpoint_every`` epochs and after the last, with the optimiser state, for
``resume=True``) and ``best.pt``; all written atomically.

Multi-GPU: under ``torchrun`` (``WORLD_SIZE`` > 1) the process group is initialised (NCCL on
CUDA, gloo on CPU), each rank trains on every ``world_size``-th batch (DDP averages the
gradients; ``batch_size`` is per rank), and only rank 0 validates and writes files.
BatchNorm normalises each rank's batch by its own statistics (no SyncBatchNorm); the running
statistics, which DDP broadcasts from rank 0 at each forward, are rank 0's.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pr_model.atomic import atomic_write_text
from pr_model.checkpoint import load_checkpoint, load_weights, save_checkpoint
from pr_model.device import resolve_device
from pr_model.errors import PRModelError
from pr_model.eval.protocol import evaluate_sequence, json_safe, write_json
from pr_model.train.config import TrainConfig

RESUMABLE = ("epochs", "device", "workers", "checkpoint_every")
"""Settings that may change when a run is resumed (to train longer or elsewhere)."""

Progress = Callable[[dict[str, Any]], None]


@dataclass
class TrainResult:
    out_dir: Path
    last_checkpoint: Path
    best_checkpoint: Path | None
    """``best.pt``, or None when there was no validation query (then use ``last_checkpoint``)."""
    epochs: int
    """Epochs completed, in total over all resumes."""
    best_recall: float | None
    history: dict[str, Any] = field(default_factory=dict)

    @property
    def checkpoint(self) -> Path:
        """The checkpoint to use: best by validation recall@1, else the last."""
        return self.best_checkpoint if self.best_checkpoint is not None else self.last_checkpoint


def init_backbone(model, path: str | Path) -> None:
    """Load the backbone (weights and BatchNorm statistics) of checkpoint ``path`` into ``model``'s."""
    if not isinstance(getattr(model, "backbone", None), torch.nn.Module):
        raise PRModelError(f"init_backbone: model {model.name!r} has no backbone")
    ckpt = load_checkpoint(path)
    state = {k.removeprefix("backbone."): v for k, v in ckpt["state_dict"].items() if k.startswith("backbone.")}
    if not state:
        raise PRModelError(f"{path}: init_backbone: the checkpoint's {ckpt['model']} model has no backbone")
    load_weights(model.backbone, {"state_dict": state}, f"{path} (its backbone)")


@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")
    owned: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_setting: str) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist(device=resolve_device(device_setting))
    import torch.distributed as dist

    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(device_setting, local_rank)
    owned = not dist.is_initialized()
    if owned:
        if device.type == "cuda":
            torch.cuda.set_device(device)
        # Rank 0 validates while the others wait at a barrier: allow long validations.
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo", timeout=timedelta(hours=2))
    return _Dist(dist.get_rank(), dist.get_world_size(), device, owned)


def _check_resume(config: TrainConfig, saved: dict[str, Any], source: Path) -> None:
    now, before = config.to_dict(), dict(saved)
    diff = sorted(k for k in set(now) | set(before) if k not in RESUMABLE and now.get(k) != before.get(k))
    if diff:
        detail = ", ".join(f"{k}: {before.get(k)!r} -> {now.get(k)!r}" for k in diff)
        raise PRModelError(f"{source}: cannot resume with a different config ({detail}); only "
                           f"{', '.join(RESUMABLE)} may change")


class _Display:
    """Rich progress bar (``progress=True``), callback, or nothing; only on rank 0."""

    def __init__(self, progress: bool | Progress | None, enabled: bool) -> None:
        self.fn = progress if (callable(progress) and enabled) else None
        self.bar = self.console = None
        self.task = None
        if progress is True and enabled:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self.console = Console(stderr=True)
            if self.console.is_terminal:  # a live bar only where someone watches it; epoch lines always
                self.bar = Progress(
                    TextColumn("epoch {task.fields[epoch]}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("loss {task.fields[loss]}"), TextColumn("val R@1 {task.fields[val]}"),
                    TimeElapsedColumn(), console=self.console,
                )
        self.val = "-"

    def __enter__(self) -> _Display:
        if self.bar is not None:
            self.bar.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.bar is not None:
            self.bar.stop()

    def epoch_start(self, epoch: int, epochs: int, steps: int) -> None:
        if self.bar is not None:
            if self.task is not None:
                self.bar.remove_task(self.task)
            self.task = self.bar.add_task("", total=steps, epoch=f"{epoch}/{epochs}", loss="-", val=self.val)

    def step(self, epoch: int, step: int, steps: int, loss: float) -> None:
        if self.bar is not None:
            self.bar.update(self.task, completed=step, loss=f"{loss:.4f}")
        if self.fn is not None:
            self.fn({"event": "step", "epoch": epoch, "step": step, "steps": steps, "loss": loss})

    def initial(self, val: dict[str, Any]) -> None:
        r1 = val.get("recall@1")
        if self.console is not None and r1 is not None and math.isfinite(r1):
            self.console.print(f"before training: val R@1 {r1:.3f}{_across(val)}", highlight=False)
        if self.fn is not None:
            self.fn({"event": "initial", "val": val})

    def epoch_end(self, entry: dict[str, Any]) -> None:
        r1 = entry.get("val", {}).get("recall@1")
        self.val = "-" if r1 is None or not math.isfinite(r1) else f"{r1:.3f}"
        if self.bar is not None:
            self.bar.update(self.task, val=self.val)
        if self.console is not None:
            self.console.print(
                f"epoch {entry['epoch']}: loss {entry['loss']:.4f}, val R@1 {self.val}{_across(entry.get('val', {}))}, "
                f"{entry['tuples_per_s']:.1f} tuples/s", highlight=False)
        if self.fn is not None:
            self.fn({"event": "epoch", **entry})


def _across(val: dict[str, Any]) -> str:
    r = val.get("across_recall@1")
    return "" if r is None or not math.isfinite(r) else f" (across recordings {r:.3f})"


def validate(model, data, config: TrainConfig, batch_size: int) -> dict[str, Any]:
    """Validation recall@1 and recall@1% pooled over the held-out queries of all sequences, and
    over those looked up in another recording of their site (``across``, keyed "QUERIES in DB")."""
    from pr_model.eval.across import evaluate_across

    per_seq, across, hits1, hits1p, total = {}, {}, 0.0, 0.0, 0

    def add(r: dict[str, Any]) -> dict[str, Any]:
        nonlocal hits1, hits1p, total
        if r["queries"]:
            hits1 += r["recall@1"] * r["queries"]
            hits1p += r["recall@1%"] * r["queries"]
            total += r["queries"]
        return {"recall@1": r["recall@1"], "recall@1%": r["recall@1%"], "queries": r["queries"]}

    for s in data.sequences:
        if len(s.val_queries):
            per_seq[s.name] = add(evaluate_sequence(model, s.seq, config.val_r_th, config.revisit_gap, (1,),
                                                    queries=s.val_queries, stride=config.val_stride,
                                                    batch_size=batch_size))
    for a, b in data.site_pairs():
        held = np.flatnonzero(np.isin(a.labels, a.val_segments))
        if len(held):
            across[f"{a.name} in {b.name}"] = add(evaluate_across(
                model, a.seq, b.seq, config.val_r_th, (1,), stride=config.val_stride, subset=held,
                database_stride=config.val_stride, batch_size=batch_size))
    out: dict[str, Any] = {"recall@1": math.nan, "recall@1%": math.nan, "queries": 0}
    if total:
        out = {"recall@1": hits1 / total, "recall@1%": hits1p / total, "queries": total}
    out["sequences"] = per_seq
    if across:
        out["across"] = across
        n = sum(r["queries"] for r in across.values())
        out["across_recall@1"] = (sum(r["recall@1"] * r["queries"] for r in across.values() if r["queries"]) / n
                                  if n else math.nan)
    return out


def train(config: TrainConfig | dict[str, Any], data_dirs: Sequence[str | Path], out_dir: str | Path, *,
          sites: Sequence[Sequence[int]] = (), resume: bool = False,
          progress: bool | Progress | None = None) -> TrainResult:
    """Train ``config.model`` on the sequences in ``data_dirs``; results in ``out_dir``.

    ``sites``: groups of indices into ``data_dirs`` that record one site in one frame with one
    segment numbering; their tuples also pair a scan of one with a scan of another
    (:mod:`pr_model.train.data`, "Sites").

    ``resume=True`` continues from ``out_dir/last.pt`` (same config except :data:`RESUMABLE`;
    raising ``epochs`` trains longer). Without it an ``out_dir`` that already holds a run is an
    error. ``progress``: True for a rich progress bar, or a callable receiving
    ``{"event": "initial"|"step"|"epoch", ...}`` dicts.
    """
    from torch.utils.data import DataLoader

    from pr_model.models import model_class
    from pr_model.train.curves import plot_history
    from pr_model.train.data import TupleBatchSampler, TupleCollate, TupleDataset, load_training_data, negative_mask
    from pr_model.train.loss import batch_hard_triplet, lazy_triplet

    config = config if isinstance(config, TrainConfig) else TrainConfig.parse(config)
    if not model_class(config.model).trainable:
        raise PRModelError(f"model {config.model!r} is hand-crafted (trainable=False): there is nothing to train; "
                           "evaluate it directly")
    if not data_dirs:
        raise PRModelError("no training sequences given")
    out_dir = Path(out_dir)
    last_path, best_path, history_path = out_dir / "last.pt", out_dir / "best.pt", out_dir / "history.json"

    ckpt = None
    if resume:
        if not last_path.is_file():
            raise PRModelError(f"{out_dir}: nothing to resume (no last.pt)")
        ckpt = load_checkpoint(last_path)
        _check_resume(config, ckpt.get("meta", {}).get("train_config", {}), last_path)
    elif last_path.exists():  # a run stopped before its first last.pt has nothing to keep: start again
        raise PRModelError(f"{out_dir}: already holds a training run; resume it or choose another output folder")

    ctx = _init_distributed(config.device)
    try:
        device = ctx.device
        data = load_training_data(data_dirs, config.tuple_params(), val_fraction=config.val_fraction,
                                  val_r_th=config.val_r_th, seed=config.seed, sites=sites)
        tuples = data.tuples
        site_names = data.site_names()
        if ckpt is not None:
            before = ckpt.get("meta", {}).get("sequences")
            now = [s.name for s in data.sequences]
            if before is not None and list(before) != now:
                raise PRModelError(f"{last_path}: was trained on {', '.join(before)}, not {', '.join(now)}; "
                                   "resume with the same sequences, or start a new run")
            if ckpt.get("meta", {}).get("sites", []) != site_names:
                raise PRModelError(f"{last_path}: was trained with sites {ckpt['meta'].get('sites', [])}, not "
                                   f"{site_names}; resume with the same sites, or start a new run")
        if not tuples:
            raise PRModelError("no training tuples: the sequences have no revisit within pos_radius in the same "
                               "segment with a negative outside the held-out segments")

        torch.manual_seed(config.seed)
        model = config.build_model()
        if config.init_backbone is not None and ckpt is None:
            init_backbone(model, config.init_backbone)
        model = model.to(device)
        if config.freeze_backbone:
            if not isinstance(getattr(model, "backbone", None), torch.nn.Module):
                raise PRModelError(f"freeze_backbone: model {config.model!r} has no backbone to freeze")
            model.backbone.requires_grad_(False)
        trained = [p for p in model.parameters() if p.requires_grad]
        optimizer = torch.optim.AdamW(trained, lr=config.lr, weight_decay=config.weight_decay)
        start = 0
        history: dict[str, Any] = {"epochs": []}
        best, best_epoch = -math.inf, None
        if ckpt is not None:
            load_weights(model, ckpt, last_path)
            if "optimizer" in ckpt:
                optimizer.load_state_dict(ckpt["optimizer"])
            start = int(ckpt.get("epoch") or 0)
            if history_path.is_file():
                import json

                history = json.loads(history_path.read_text(encoding="utf-8"))
                history["epochs"] = [e for e in history.get("epochs", []) if e["epoch"] <= start]
            recalls = [(e["val"]["recall@1"], e["epoch"]) for e in history["epochs"]
                       if e.get("val", {}).get("recall@1") is not None]
            if best_path.is_file():  # it may come from an epoch after last.pt (checkpoint_every > 1)
                saved = load_checkpoint(best_path)
                recalls.append((saved.get("meta", {}).get("val", {}).get("recall@1"), saved.get("epoch")))
            recalls = [r for r in recalls if r[0] is not None]
            if recalls:
                best, best_epoch = max(recalls, key=lambda r: r[0])
        history["config"] = config.to_dict()
        history["data"] = data.summary()

        lazy = config.mode == "lazy"
        clouds_per_tuple = 2 + (config.num_negatives if lazy else 0)
        dataset = TupleDataset(data, model, lazy=lazy, num_negatives=config.num_negatives,
                               augment_rotation=config.augment_rotation, seed=config.seed)
        sampler = TupleBatchSampler(data.tuple_frames, config.batch_size, seed=config.seed,
                                    max_tuples=config.max_tuples_per_epoch, rank=ctx.rank, world_size=ctx.world)
        loader = DataLoader(dataset, batch_sampler=sampler, collate_fn=TupleCollate(model),
                            num_workers=config.workers, pin_memory=device.type == "cuda")
        net = model
        if ctx.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)

        if ctx.main:
            atomic_write_text(out_dir / "train_config.yaml", config.to_yaml())
        describe_batch = config.batch_size * clouds_per_tuple
        if ctx.main and start == 0:
            # What training starts from: a run that never beats it has not helped.
            t1 = time.perf_counter()
            history["initial"] = {"val": validate(model, data, config, describe_batch),
                                  "val_seconds": time.perf_counter() - t1}
            write_json(history_path, history)
        with _Display(progress, ctx.main) as display:
            if "initial" in history and start == 0:
                display.initial(history["initial"]["val"])
            for epoch in range(start, config.epochs):
                torch.manual_seed(config.seed * 1_000_003 + epoch)  # dropout: same after a resume
                sampler.set_epoch(epoch)
                dataset.set_epoch(epoch)
                steps = len(sampler)
                display.epoch_start(epoch + 1, config.epochs, steps)
                model.train()
                if config.freeze_backbone:
                    model.backbone.eval()  # its BatchNorm statistics stay as they are
                t0 = time.perf_counter()
                loss_sum, count = 0.0, 0
                for step, batch in enumerate(loader, start=1):
                    try:
                        desc = net(model.to_device(batch["clouds"], device))
                        b = batch["size"]
                        if lazy:
                            negs = desc[2 * b :].reshape(b, batch["negatives"], -1)
                            loss = lazy_triplet(desc[:b], desc[b : 2 * b], negs, config.margin)
                        else:
                            mask = negative_mask(batch, config.neg_radius).to(device)
                            loss = batch_hard_triplet(desc[:b], desc[b : 2 * b], mask, config.margin)
                    except torch.linalg.LinAlgError:  # eigh did not converge (a non-finite F-bar gives NaN)
                        loss = torch.tensor(math.nan)
                    if not torch.isfinite(loss):
                        raise PRModelError(f"the loss is {float(loss.detach())} at epoch {epoch + 1}, step {step}: "
                                           f"training diverged; lower lr (now {config.lr}); {last_path.name} holds "
                                           "the last finished epoch, if any")
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    optimizer.step()
                    loss_sum += float(loss.detach()) * b
                    count += b
                    display.step(epoch + 1, step, steps, loss_sum / count)
                seconds = time.perf_counter() - t0
                if ctx.world > 1:
                    import torch.distributed as dist

                    totals = torch.tensor([loss_sum, float(count)], dtype=torch.float64, device=device)
                    dist.all_reduce(totals)
                    loss_sum, count = float(totals[0]), int(totals[1])
                entry: dict[str, Any] = {
                    "epoch": epoch + 1, "loss": loss_sum / max(count, 1), "tuples": count, "seconds": seconds,
                    "tuples_per_s": count / seconds if seconds > 0 else math.nan,
                    "clouds_per_s": count * clouds_per_tuple / seconds if seconds > 0 else math.nan,
                    "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                }
                if ctx.main:
                    t1 = time.perf_counter()
                    val = validate(model, data, config, describe_batch)
                    entry["val"] = val
                    entry["val_seconds"] = time.perf_counter() - t1
                    meta = {"train_config": config.to_dict(), "val": json_safe(val),
                            "sequences": [s.name for s in data.sequences], "sites": site_names}
                    improved = math.isfinite(val["recall@1"]) and val["recall@1"] > best
                    if improved:
                        best, best_epoch = val["recall@1"], epoch + 1
                        save_checkpoint(best_path, model, epoch=epoch + 1, meta=meta)
                    # an epoch re-run after a resume whose best.pt it made is still the best one
                    entry["best"] = improved or best_epoch == epoch + 1
                    history["epochs"].append(entry)
                    history["best"] = {"epoch": best_epoch, "recall@1": best if math.isfinite(best) else None}
                    if (epoch + 1) % config.checkpoint_every == 0 or epoch + 1 == config.epochs:
                        save_checkpoint(last_path, model, optimizer=optimizer, epoch=epoch + 1, meta=meta)
                    write_json(history_path, history)
                    plot_history(history, out_dir / "training.png")
                    display.epoch_end(entry)
                if ctx.world > 1:
                    import torch.distributed as dist

                    dist.barrier()
        done = max(start, config.epochs)
        return TrainResult(out_dir, last_path, best_path if best_path.is_file() else None, done,
                           best if math.isfinite(best) else None, history)
    finally:
        if ctx.owned:
            import torch.distributed as dist

            dist.destroy_process_group()


__all__ = ["RESUMABLE", "TrainResult", "train", "validate"]
