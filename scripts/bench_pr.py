"""Place-recognition speed on CPU (a benchmark, not a timed test).

    python scripts/bench_pr.py [--repeats 10] [--threads 2] [--scans DIR] [--out out/bench_pr] [--quick]

What it measures, all in one run and with ``torch.set_num_threads(--threads)``:

1. **Descriptor extraction** for one scan of ``--points`` (10 000) points: the median over
   ``--repeats`` runs after ``--warmup`` runs, for SPVSoAP3D at cr = 0.64 (the paper's model),
   the default model (``pr_model.load_pretrained()``; skipped with a note when its weights are
   not installed) and the other registered models (LOGG3D, PointNetVLAD, OverlapTransformer,
   Scan Context) for context. The models take turns scan by scan, so a change in the machine's
   load hits all of them alike. Goal: <= 100 ms per scan (``TARGET_MS``).
2. **spconv side by side**: the SPVCNN backbone of the same SPVSoAP3D, forward on CPU, ours
   against the same layers (weights copied) run by spconv 2.x, alternating on the same scans,
   when ``spconv`` is importable (it is optional and not a dependency). Point-voxel fusion
   (voxelize / devoxelize) has no spconv op and is ours on both sides; the spconv side takes
   its input as a SparseTensor and converts it inside the timed region.
3. **Training throughput and peak memory**: a few AdamW steps of the default SPVSoAP3D in both
   training modes, ``lazy`` (tuples of 1 anchor + 1 positive + 20 negatives, the hardest negative
   counts) and ``batch_hard``, with the project's own pieces (``TupleDataset``,
   ``TupleBatchSampler``, ``TupleCollate``, ``lazy_triplet`` / ``batch_hard_triplet``,
   ``negative_mask``, ``TrainConfig``'s lr / weight decay / margin), one fresh process per mode
   so that its peak RSS (``resource.getrusage``) is its own. tuples/s counts data loading and
   preprocessing, as the trainer's ``tuples_per_s`` does.

Input: ``--scans DIR`` reads a HORTO-3DLM sequence (``pr_model.horto.read_sequence``); by default a
small orchard is simulated with ``slam_pr.sim`` (VLP-32) and ``--num-scans`` sweeps spread over the
drive are written as a temporary HORTO-3DLM sequence with their segment labels. Each scan is cut
to ``--points`` points (a seeded random subset) before it is described.

OpenMP keeps its default wait policy, as under ``pr-model`` (slam-pr sets PASSIVE, and describes
on one torch thread for that reason: see ``slam_pr.mapping.descriptors``).

Every timing is wall-clock (median) and also process CPU time, which the load of other processes
hardly changes: on a shared machine it is the steadier of the two.

Output: a table on the console, and ``bench_pr.json`` + ``bench_pr.md`` in ``--out``.
``--quick`` shrinks everything (tiny models, few points, one training step) for the test suite.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import platform
import resource
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from datetime import datetime, timezone
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

TARGET_MS = 100.0
PAPER = {"cr": 0.64}
MODELS = ("spvsoap3d", "logg3d", "pointnetvlad", "overlap_transformer", "scancontext")

# Tiny settings for --quick (the test): the same code paths, a fraction of the work.
QUICK_CONFIGS: dict[str, dict[str, Any]] = {
    "spvsoap3d": {"cr": 0.16, "num_points": 1000, "d": 64},
    "logg3d": {"cr": 0.16, "num_points": 1000},
    "pointnetvlad": {"num_points": 256, "clusters": 8, "feature_dim": 128},
    "overlap_transformer": {"image_size": 64, "column_channels": (8, 16, 16, 32, 32, 32, 32), "d_model": 32,
                            "heads": 4, "feedforward_dim": 64, "local_dim": 64, "clusters": 8},
    "scancontext": {},
}


def rss_mb() -> float:
    """Peak resident set size of this process so far (Linux: ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def current_rss_mb() -> float:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:  # not Linux
        return math.nan


def machine() -> dict[str, Any]:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__,
            "load_before": list(os.getloadavg())}


def median(xs: list[float]) -> float:
    return statistics.median(xs) if xs else math.nan


# --- input scans ---------------------------------------------------------------------------------


def simulate_scans(root: Path, num_scans: int, quick: bool, seed: int) -> Path:
    """A small simulated orchard: ``num_scans`` deskewed VLP-32 sweeps spread over one lap,
    written as a HORTO-3DLM sequence (poses, stamps, segment labels) at ``root``."""
    from pr_model.horto import write_sequence
    from slam_pr.sim.config import SimConfig, TrajectoryParams, WorldParams
    from slam_pr.sim.sequence import Simulation

    rows, length = (2, 12.0) if quick else (3, 30.0)
    world = WorldParams(kind="orchard", rows=rows, row_length=length)
    sim = Simulation(SimConfig(world=world, trajectory=TrajectoryParams(laps=1), seed=seed))
    # Skip the start (the robot at rest) and spread the scans over the rest of the drive.
    first = min(sim.num_scans - 1, 30)
    idx = np.unique(np.linspace(first, sim.num_scans - 1, num_scans).round().astype(int))
    sweeps = (sim.lidar.sweep(sim.trajectory, int(k), 0).deskewed() for k in idx)
    poses = sim.poses[idx]
    labels = sim.world.segments.label(poses[:, :2, 3])
    write_sequence(root, sweeps, poses, timestamps=sim.stamps_ns[idx], labels=labels, overwrite=True)
    return root


def pick(n_total: int, n: int) -> np.ndarray:
    return np.unique(np.linspace(0, n_total - 1, min(n, n_total)).round().astype(int))


def subsample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return points if len(points) <= n else points[np.sort(rng.choice(len(points), n, replace=False))]


# --- descriptor extraction -------------------------------------------------------------------------


def describe_timed(model, cloud: np.ndarray) -> tuple[float, float, float, float, np.ndarray]:
    """(total, preprocess, forward, CPU) seconds and the descriptor of one cloud, following
    ``PlaceRecognitionModel.describe`` step by step (Scan Context: ``describe`` as a whole).

    CPU is the process's CPU time (all threads) over the call: unlike the wall time it hardly
    grows when other processes share the cores, so it shows what a quiet machine would give
    (there the wall time lies between CPU / threads and CPU)."""
    import torch

    from pr_model.models.base import as_cloud

    c0, t0 = time.process_time(), time.perf_counter()
    if not model.trainable:
        d = model.describe(cloud)
        t = time.perf_counter() - t0
        return t, math.nan, math.nan, time.process_time() - c0, d
    with torch.no_grad():
        item = model.preprocess(as_cloud(cloud))
        t1 = time.perf_counter()
        d = model(model.collate([item])).float().cpu().numpy()[0]
    t2 = time.perf_counter()
    return t2 - t0, t1 - t0, t2 - t1, time.process_time() - c0, d


def bench_describe(models: dict[str, Any], clouds: list[np.ndarray], warmup: int, repeats: int) -> dict[str, dict]:
    """Round robin over the models, one scan per turn; medians after ``warmup`` turns."""
    times: dict[str, dict[str, list[float]]] = {k: {"total": [], "pre": [], "fwd": [], "cpu": []} for k in models}
    for name, model in models.items():  # the step-by-step path must give what describe() gives
        ref = model.describe(clouds[0])
        d = describe_timed(model, clouds[0])[-1]
        if not np.allclose(ref, d, atol=1e-5):
            raise RuntimeError(f"{name}: timed path differs from describe()")
    for r in range(warmup + repeats):
        cloud = clouds[r % len(clouds)]
        for name, model in models.items():
            total, pre, fwd, cpu, _ = describe_timed(model, cloud)
            if r >= warmup:
                for key, value in (("total", total), ("pre", pre), ("fwd", fwd), ("cpu", cpu)):
                    times[name][key].append(value)
    out = {}
    for name, model in models.items():
        t = times[name]
        out[name] = {
            "median_ms": 1000 * median(t["total"]), "min_ms": 1000 * min(t["total"]), "max_ms": 1000 * max(t["total"]),
            "preprocess_ms": 1000 * median(t["pre"]), "forward_ms": 1000 * median(t["fwd"]),
            "cpu_ms": 1000 * median(t["cpu"]), "repeats": len(t["total"]),
            "parameters": int(sum(p.numel() for p in model.parameters())), "descriptor_dim": int(model.descriptor_dim),
        }
    return out


# --- spconv side by side -----------------------------------------------------------------------------


def spconv_version() -> str | None:
    if importlib.util.find_spec("spconv") is None:
        return None
    try:
        import spconv
        import spconv.pytorch  # noqa: F401
    except Exception:  # noqa: BLE001 - a broken install counts as absent
        return None
    return str(getattr(spconv, "__version__", "?"))


class SpconvSPVCNN:
    """The layers of one of our ``SPVCNN`` run by spconv 2.x (forward only, eval mode).

    Every sparse convolution becomes its spconv counterpart with our weights copied
    (submanifold k3 -> ``SubMConv3d``, strided k2/s2 -> ``SparseConv3d``, transposed ->
    ``SparseInverseConv3d`` on the matching ``indice_key``); BatchNorm, the 1x1 shortcuts,
    the point MLPs and the head are our own modules applied to spconv's feature rows, and the
    point-voxel fusion is our ``voxelize`` / ``devoxelize`` on spconv's voxels.
    """

    def __init__(self, net) -> None:
        from pr_model.sparse.spconv_backend import _load_weight, _spconv
        from pr_model.models.spvcnn import ConvBNReLU, DecoderStage, ResidualBlock

        sp = _spconv()
        self.sp, self.net = sp, net
        algo = {"algo": sp.ConvAlgo.Native} if hasattr(sp, "ConvAlgo") else {}
        self.layers: dict[int, Any] = {}

        def add(ours, key: str, kind: str) -> None:
            k, cin, cout = ours.kernel_size, ours.in_channels, ours.out_channels
            if kind == "subm":
                theirs = sp.SubMConv3d(cin, cout, k, padding=(k - 1) // 2, bias=False, indice_key=key, **algo)
            elif kind == "down":
                theirs = sp.SparseConv3d(cin, cout, k, stride=ours.stride, padding=0, bias=False, indice_key=key, **algo)
            else:
                theirs = sp.SparseInverseConv3d(cin, cout, k, indice_key=key, bias=False, **algo)
            _load_weight(theirs, ours)
            self.layers[id(ours)] = theirs.eval()

        def block(m, stride: int) -> None:
            if isinstance(m, ConvBNReLU):
                add(m.conv, f"subm{stride}", "subm")
            elif isinstance(m, ResidualBlock):
                add(m.conv1, f"subm{stride}", "subm")
                add(m.conv2, f"subm{stride}", "subm")

        for m in net.stem:
            block(m, 1)
        for level, stage in enumerate((net.stage1, net.stage2, net.stage3, net.stage4), start=1):
            add(stage[0].conv, f"down{level}", "down")
            for m in list(stage)[1:]:
                block(m, 2**level)
        for level, stage in zip((4, 3, 2, 1), (net.up1, net.up2, net.up3, net.up4)):
            assert isinstance(stage, DecoderStage)
            add(stage.up.conv, f"down{level}", "inverse")
            for m in stage.blocks:
                block(m, 2 ** (level - 1))

    # -- the network, as SPVCNN.forward ---------------------------------------------------------
    def _cbr(self, m, x):
        import torch

        y = self.layers[id(m.conv)](x)
        return y.replace_feature(torch.relu(m.bn(y.features)))

    def _res(self, m, x):
        import torch

        h = self.layers[id(m.conv1)](x)
        h = self.layers[id(m.conv2)](h.replace_feature(torch.relu(m.bn1(h.features))))
        skip = x.features if m.shortcut is None else m.shortcut(x.features)
        return h.replace_feature(torch.relu(m.bn2(h.features) + skip))

    def _seq(self, blocks, x):
        from pr_model.models.spvcnn import ConvBNReLU

        for m in blocks:
            x = self._cbr(m, x) if isinstance(m, ConvBNReLU) else self._res(m, x)
        return x

    def _up(self, stage, x, skip):
        import torch

        y = self._cbr(stage.up, x)  # rows on the voxels (and in the order) of ``skip``
        return self._seq(stage.blocks, y.replace_feature(torch.cat([y.features, skip.features], dim=1)))

    @staticmethod
    def _ours(t, stride: int):
        """spconv's tensor as our SparseTensor (same rows), for the point-voxel transfers."""
        import torch

        from pr_model.sparse import SparseTensor

        idx = t.indices.long()
        return SparseTensor(torch.cat([idx[:, :1], idx[:, 1:] * stride], dim=1), t.features, stride)

    def __call__(self, x):
        """``x``: our SparseTensor at stride 1 -> (F (N, c), batch index), rows in the order of ``x``."""
        from pr_model.sparse import devoxelize, voxel_centres, voxelize
        from pr_model.sparse.spconv_backend import to_spconv

        net = self.net
        st = to_spconv(x)
        x0 = self._seq(net.stem, st)
        z0 = voxel_centres(x.replace(x0.features))
        x1 = self._seq(net.stage1, x0)
        x2 = self._seq(net.stage2, x1)
        x3 = self._seq(net.stage3, x2)
        x4 = self._seq(net.stage4, x3)
        o4 = self._ours(x4, 16)
        z1 = z0.replace(devoxelize(o4, z0) + net.point_transforms[0](z0.feats))
        y1 = x4.replace_feature(net.dropout(voxelize(z1, o4).feats))
        y1 = self._up(net.up1, y1, x3)
        y2 = self._up(net.up2, y1, x2)
        o2 = self._ours(y2, 4)
        z2 = z1.replace(devoxelize(o2, z1) + net.point_transforms[1](z1.feats))
        y3 = y2.replace_feature(net.dropout(voxelize(z2, o2).feats))
        y3 = self._up(net.up3, y3, x1)
        y4 = self._up(net.up4, y3, x0)  # on x0's voxels in x0's order: devoxelize is the identity
        z3 = z2.replace(y4.features + net.point_transforms[2](z2.feats))
        return net.head(z3.feats), z3.batch


def bench_spconv(model, clouds: list[np.ndarray], warmup: int, repeats: int) -> dict[str, Any]:
    """Backbone forward, ours vs spconv, alternating on the same preprocessed scans."""
    import torch

    version = spconv_version()
    if version is None:
        return {"available": False, "note": "spconv is absent (optional; pip install spconv for the CPU build)"}
    from pr_model.models.base import as_cloud

    model.eval()
    theirs = SpconvSPVCNN(model.backbone)
    items = [model.preprocess(as_cloud(c)) for c in clouds]
    with torch.no_grad():
        a, _ = model.backbone(model.collate([items[0]]))
        b, _ = theirs(model.collate([items[0]]))
    diff = float((a - b).abs().max())
    wall: tuple[list[float], list[float]] = ([], [])
    cpu: tuple[list[float], list[float]] = ([], [])
    with torch.no_grad():
        for r in range(warmup + repeats):
            item = items[r % len(items)]
            for side in ((0, 1) if r % 2 == 0 else (1, 0)):
                batch = model.collate([item])  # a fresh tensor: no kernel map carried over
                c0, t0 = time.process_time(), time.perf_counter()
                (model.backbone if side == 0 else theirs)(batch)
                if r >= warmup:
                    wall[side].append(time.perf_counter() - t0)
                    cpu[side].append(time.process_time() - c0)
    ours_ms, their_ms = 1000 * median(wall[0]), 1000 * median(wall[1])
    ours_cpu, their_cpu = 1000 * median(cpu[0]), 1000 * median(cpu[1])
    return {"available": True, "version": version, "ours_ms": ours_ms, "spconv_ms": their_ms,
            "ratio": ours_ms / their_ms, "ours_cpu_ms": ours_cpu, "spconv_cpu_ms": their_cpu,
            "cpu_ratio": ours_cpu / their_cpu, "max_abs_diff": diff, "repeats": len(wall[0]),
            "voxels": int(np.median([len(c) for c, _ in items]))}


# --- training throughput (one fresh process per mode) ----------------------------------------------


def train_worker(job: dict[str, Any]) -> dict[str, Any]:
    """A few optimiser steps of ``job['mode']``; runs in its own process (see ``bench_train``)."""
    import torch
    from torch.utils.data import DataLoader

    from pr_model.horto import Triplets, read_sequence
    from pr_model.train.config import TrainConfig
    from pr_model.train.data import (
        TrainingData, TrainingSequence, TrainTuple, TupleBatchSampler, TupleCollate, TupleDataset, negative_mask,
    )
    from pr_model.train.loss import batch_hard_triplet, lazy_triplet

    torch.set_num_threads(job["threads"])
    cfg = TrainConfig(model="spvsoap3d", model_config=job["model_config"], mode=job["mode"],
                      batch_size=job["batch_size"], num_negatives=job["negatives"], seed=0)
    seq = read_sequence(job["sequence"])
    scans = np.asarray(job["scans"], np.int64)  # the benchmark's scans of the sequence
    labels = seq.labels if seq.labels is not None else np.zeros(len(seq), np.int64)
    xy = seq.positions[:, :2]
    # Tuples: each of ``scans`` in turn as the anchor, its nearest other scan (same segment where
    # there is one) as the positive, the scans of other segments (else all others) as its negatives.
    count = (job["warmup"] + job["steps"]) * cfg.batch_size
    tuples, anchors, positives, negatives = [], [], [], []
    for i in range(count):
        a = int(scans[i % len(scans)])
        others = scans[scans != a] if len(scans) > 1 else scans
        same = others[labels[others] == labels[a]]
        cand = same if len(same) else others
        p = int(cand[np.argmin(np.linalg.norm(xy[cand] - xy[a], axis=1))])
        neg = others[labels[others] != labels[a]]
        neg = neg if len(neg) else others
        tuples.append(TrainTuple(0, a, p, neg))
        anchors.append(a)
        positives.append(np.array([p]))
        negatives.append(neg)
    ts = TrainingSequence("bench", seq, labels, Triplets(np.array(anchors), positives, negatives), "bench",
                          np.zeros(0, np.int64), np.zeros(0, np.int64), tuples)
    data = TrainingData([ts])

    torch.manual_seed(cfg.seed)
    model = cfg.build_model()
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    lazy = cfg.mode == "lazy"
    dataset = TupleDataset(data, model, lazy=lazy, num_negatives=cfg.num_negatives,
                           augment_rotation=cfg.augment_rotation, seed=cfg.seed)
    sampler = TupleBatchSampler(data.tuple_frames, cfg.batch_size, seed=cfg.seed)
    loader = DataLoader(dataset, batch_sampler=sampler, collate_fn=TupleCollate(model), num_workers=0)
    model.train()
    baseline = current_rss_mb()
    step_s, cpu_s, measured, losses, voxels = [], [], 0, [], []
    t_start = time.perf_counter()
    t_prev, c_prev = t_start, time.process_time()
    for k, batch in enumerate(loader):
        if k == job["warmup"]:
            t_start = t_prev  # throughput over the measured steps, data loading included
        clouds = batch["clouds"]
        voxels.append(len(clouds) / (len(batch["labels"])))
        desc = model(clouds)
        b = batch["size"]
        if lazy:
            loss = lazy_triplet(desc[:b], desc[b : 2 * b], desc[2 * b :].reshape(b, batch["negatives"], -1), cfg.margin)
        else:
            loss = batch_hard_triplet(desc[:b], desc[b : 2 * b], negative_mask(batch, cfg.neg_radius), cfg.margin)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
        now, c_now = time.perf_counter(), time.process_time()
        step_s.append(now - t_prev)
        cpu_s.append(c_now - c_prev)
        t_prev, c_prev = now, c_now
        if k >= job["warmup"]:
            measured += b
    seconds = t_prev - t_start
    clouds_per_tuple = 2 + (cfg.num_negatives if lazy else 0)
    return {
        "mode": cfg.mode, "batch_size": cfg.batch_size, "clouds_per_tuple": clouds_per_tuple,
        "clouds_per_step": cfg.batch_size * clouds_per_tuple, "warmup_steps": job["warmup"], "steps": job["steps"],
        "step_s": step_s, "step_s_median": median(step_s[job["warmup"]:]),
        "cpu_s": cpu_s, "cpu_s_median": median(cpu_s[job["warmup"]:]), "tuples": measured, "seconds": seconds,
        "tuples_per_s": measured / seconds, "clouds_per_s": measured * clouds_per_tuple / seconds,
        "voxels_per_cloud": float(np.mean(voxels)), "loss": losses, "baseline_rss_mb": baseline, "peak_rss_mb": rss_mb(),
    }


def bench_train(sequence: Path, scans: np.ndarray, args, model_config: dict[str, Any]) -> list[dict[str, Any]]:
    rows = []
    for mode, batch in (("lazy", args.lazy_batch), ("batch_hard", args.hard_batch)):
        job = {"mode": mode, "batch_size": batch, "negatives": args.negatives, "steps": args.train_steps,
               "warmup": args.train_warmup, "threads": args.threads, "sequence": str(sequence),
               "scans": [int(i) for i in scans], "model_config": model_config}
        print(f"training: {mode}, {batch} tuple(s)/step, {args.train_warmup} + {args.train_steps} steps ...", flush=True)
        try:
            with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
                rows.append(pool.submit(train_worker, job).result())
        except BrokenProcessPool:
            rows.append({"mode": mode, "batch_size": batch, "error": "the training process died (out of memory?)"})
    return rows


# --- report --------------------------------------------------------------------------------------------


def fmt(x: float | None, digits: int | None = None) -> str:
    """A number for the tables; by default whole numbers from 10 up, one decimal below."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if digits is None:
        digits = 0 if abs(x) >= 10 else 1
    return f"{x:,.{digits}f}".replace(",", " ")


def markdown(res: dict[str, Any]) -> str:
    m, inp = res["machine"], res["input"]
    lines = [
        f"Place recognition speed, {res['date'][:10]}, {m['cpu']} ({m['cores']} cores, load "
        f"{m['load_before'][0]:.1f} -> {m['load_after'][0]:.1f}), torch {m['torch']}, {res['settings']['threads']} threads; "
        f"input: {inp['source']}, {inp['scans']} scans of {inp['points']} points "
        f"(median {inp['raw_points_median']:.0f} in the scan). Median of {res['settings']['repeats']} after "
        f"{res['settings']['warmup']} warm-up. Goal: <= {TARGET_MS:.0f} ms per scan. CPU ms: the process's CPU "
        f"time per scan (all threads), which hardly grows with the load of other processes; on an idle machine the "
        f"wall time lies between CPU / threads and CPU.",
        "",
        "| model | settings | median ms | min ms | preprocess ms | network ms | CPU ms | goal |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in res["describe"]:
        if r.get("skipped"):
            lines.append(f"| {r['label']} | | {r['skipped']} | | | | | |")
            continue
        lines.append(f"| {r['label']} | {r['settings']} | {fmt(r['median_ms'])} | {fmt(r['min_ms'])} | "
                     f"{fmt(r['preprocess_ms'])} | {fmt(r['forward_ms'])} | {fmt(r['cpu_ms'])} | {'pass' if r['pass'] else 'FAIL'} "
                     f"({r['median_ms'] / TARGET_MS:.1f}x) |")
    s = res["spconv"]
    lines.append("")
    if s["available"]:
        lines.append(f"SPVCNN backbone forward of the spvsoap3d above, {s['voxels']} voxels, the two taking turns: "
                     f"ours {fmt(s['ours_ms'])} ms, spconv {s['version']} {fmt(s['spconv_ms'])} ms, "
                     f"**ours/spconv = {s['ratio']:.2f}** (CPU time {fmt(s['ours_cpu_ms'])} / {fmt(s['spconv_cpu_ms'])} ms "
                     f"= {s['cpu_ratio']:.2f}; outputs agree to {s['max_abs_diff']:.1e}).")
    else:
        lines.append(f"spconv: {s['note']}.")
    lines += ["", "| training mode | tuples/step | clouds/step | steps | s/step | CPU s/step | tuples/s | clouds/s "
              "| peak RSS MB |", "|---|---|---|---|---|---|---|---|---|"]
    for t in res["training"]:
        if "error" in t:
            lines.append(f"| {t['mode']} | {t['batch_size']} | | | {t['error']} | | | | |")
            continue
        lines.append(f"| {t['mode']} | {t['batch_size']} | {t['clouds_per_step']} | {t['steps']} (+{t['warmup_steps']}) | "
                     f"{fmt(t['step_s_median'], 1)} | {fmt(t['cpu_s_median'], 1)} | {fmt(t['tuples_per_s'], 3)} | {fmt(t['clouds_per_s'], 2)} | "
                     f"{fmt(t['peak_rss_mb'])} |")
    return "\n".join(lines) + "\n"


# --- main ------------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", type=Path, help="a HORTO-3DLM sequence folder (default: simulate an orchard)")
    ap.add_argument("--num-scans", type=int, default=24, help="scans to use (spread over the sequence)")
    ap.add_argument("--points", type=int, default=10_000, help="points per scan given to the models")
    ap.add_argument("--repeats", type=int, default=10, help="timed runs per model (median)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed runs per model first")
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    ap.add_argument("--train-steps", type=int, default=2, help="timed optimiser steps per training mode")
    ap.add_argument("--train-warmup", type=int, default=1, help="untimed optimiser steps first")
    ap.add_argument("--lazy-batch", type=int, default=1,
                    help="tuples per step in lazy mode (22 clouds each, about 0.2 GB a cloud in training: "
                    "the trainer's default of 8 would need ~36 GB)")
    ap.add_argument("--hard-batch", type=int, default=8,
                    help="tuples per step in batch_hard mode (the trainer's default)")
    ap.add_argument("--negatives", type=int, default=20, help="negatives per lazy tuple")
    ap.add_argument("--no-train", action="store_true", help="skip the training measurement")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("out/bench_pr"))
    ap.add_argument("--quick", action="store_true", help="tiny models and settings (for the test suite)")
    args = ap.parse_args(argv)
    if args.quick:
        args.num_scans, args.points, args.repeats, args.warmup = min(args.num_scans, 6), min(args.points, 2000), 2, 1
        args.train_steps, args.train_warmup, args.hard_batch = 1, 0, min(args.hard_batch, 2)
        args.negatives = min(args.negatives, 4)

    import torch

    torch.set_num_threads(args.threads)
    from pr_model.checkpoint import PRETRAINED, load_pretrained
    from pr_model.horto import read_sequence
    from pr_model.models import build_model

    info = machine()
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_pr_") as tmp:
        if args.scans is not None:
            seq_dir = args.scans
            source = f"HORTO-3DLM sequence {args.scans}"
        else:
            print(f"simulating {args.num_scans} scans ...", flush=True)
            seq_dir = simulate_scans(Path(tmp) / "sim", args.num_scans, args.quick, args.seed)
            source = "simulated orchard (VLP-32)" + (", tiny" if args.quick else ", 3 rows of 30 m")
        seq = read_sequence(seq_dir)
        chosen = pick(len(seq), args.num_scans)
        rng = np.random.default_rng(args.seed)
        raw = [seq.read_scan(int(i)) for i in chosen]
        clouds = [subsample(c, args.points, rng) for c in raw]

        def cfg(name: str) -> dict[str, Any]:
            return dict(QUICK_CONFIGS[name]) if args.quick else ({**PAPER} if name == "spvsoap3d" else {})

        models: dict[str, Any] = {}
        labels: dict[str, tuple[str, str]] = {}
        torch.manual_seed(args.seed)
        for name in MODELS:
            models[name] = build_model(name, **cfg(name)).eval()
            labels[name] = (name, ", ".join(f"{k}={v}" for k, v in cfg(name).items()) or "defaults")
        default_row: dict[str, Any] = {"label": "default model (load_pretrained)", "model": "default"}
        if PRETRAINED.is_file():
            models["default"] = load_pretrained()
            labels["default"] = (models["default"].name, f"{PRETRAINED.name}")
        else:
            default_row["skipped"] = "default weights not present"
            print(f"default weights not present ({PRETRAINED}): skipping that row", flush=True)

        print(f"describing: {len(models)} models x ({args.warmup} + {args.repeats}) scans ...", flush=True)
        timed = bench_describe(models, clouds, args.warmup, args.repeats)
        rows = []
        for key, t in timed.items():
            name, settings = labels[key]
            rows.append({"label": key if key != "default" else default_row["label"], "model": name, "settings": settings,
                         **t, "pass": t["median_ms"] <= TARGET_MS})
        if "skipped" in default_row:
            rows.insert(1, default_row)
        elif "default" in timed:  # keep the default model second
            rows.insert(1, rows.pop())

        print("spconv side by side ...", flush=True)
        spconv_res = bench_spconv(models["spvsoap3d"], clouds, args.warmup, args.repeats)
        if not spconv_res["available"]:
            print(spconv_res["note"], flush=True)
        del models

        training = [] if args.no_train else bench_train(Path(seq_dir), chosen, args, cfg("spvsoap3d"))

    info["load_after"] = list(os.getloadavg())
    res = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": info,
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "target_ms": TARGET_MS,
        "input": {"source": source, "scans": len(clouds), "points": args.points,
                  "raw_points_median": float(np.median([len(c) for c in raw]))},
        "describe": rows,
        "spconv": spconv_res,
        "training": training,
        "wall_s": time.perf_counter() - t_all,
    }
    from pr_model.atomic import atomic_write_text

    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "bench_pr.json", json.dumps(res, indent=2, default=float) + "\n")
    atomic_write_text(args.out / "bench_pr.md", markdown(res))
    print()
    print(markdown(res))
    for r in rows[:2]:  # the paper's model and the default one
        if r.get("skipped"):
            print(f"{r['label']}: {r['skipped']}")
        else:
            print(f"{r['label']} ({r['settings']}): {r['median_ms']:.0f} ms per scan -> "
                  f"{'PASS' if r['pass'] else 'FAIL'} against the {TARGET_MS:.0f} ms goal")
    print(f"wrote {args.out / 'bench_pr.json'} and {args.out / 'bench_pr.md'}")
    return res


if __name__ == "__main__":
    main()
    sys.exit(0)
