"""Make, and check, the default SPVSoAP3D (``pr_model/weights/spvsoap3d_default.pt``).

Three steps, each a subcommand, so that the shipped weights can be reproduced and their claim
re-checked on any machine:

    python scripts/default_model.py data    --root out/default_model      # simulate the sequences
    python scripts/default_model.py train   --root out/default_model      # pr-model train, committed config
    python scripts/default_model.py compare --root out/default_model      # recall on unseen sequences

``data`` makes the training sequences (all three worlds, VLP-32, OS-64 and OS-16, two laps each,
so every row is revisited in the other direction) and the test sequences (other seeds, hence other
worlds: other plant shapes, gaps and headland objects), each of the kind of cloud ``slam-pr map``
describes for its sensor. A dense sensor's sequence is ``slam-pr simulate --horto``: one deskewed
scan per true pose. An OS-16's is simulated, mapped and exported as ``slam-pr map BAG
--segments segments.json --export-horto horto --export-cloud merged``: ON23-style merged clouds
with the map's loop-closed trajectory as SLAM ground truth, as the authors made their OS-16 data
(ON23). The OS-16 worlds are small (two rows) to bound the disk: a merged cloud takes about nine
times a scan's. The bags are deleted (the HORTO folders are what training reads).

``train`` runs the project's own trainer in two stages, validating on held-out segments of the
training sequences only: ``pr_model/weights/spvsoap3d_backbone.train.yaml`` (the paper's model,
to train the backbone; into ``<out>/backbone``), then ``spvsoap3d_default.train.yaml`` starting
from that backbone (``init_backbone``; into ``<out>/default``). Seeds are in the configs.
``--install`` copies stage 2's best checkpoint to the package, and writes its history beside it
(``spvsoap3d_default.history.json``: stage 2's ``history.json`` with stage 1's validation and loss
by epoch under ``stage_1``), so that both files come from the run and none is edited by hand.

``compare`` evaluates, with the paper's protocol (``pr_model.eval.protocol``, r_th = 10 m, window
100 scans), the default model, Scan Context and the same network untrained (same config and seed)
on the test sequences, and writes ``compare.json`` and ``compare.md``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "pr_model" / "weights" / "spvsoap3d_default.train.yaml"
BACKBONE_CONFIG = ROOT / "pr_model" / "weights" / "spvsoap3d_backbone.train.yaml"
# (world, sensor, seed, more simulate flags: the world's size)
SMALL = {"orchard": ("--rows", "2", "--row-length", "30"), "polytunnel": ("--rows", "2", "--row-length", "20"),
         "greenhouse": ("--rows", "2", "--row-length", "30")}
TRAIN = [("orchard", "vlp32", 11, ()), ("polytunnel", "os64", 12, ()), ("greenhouse", "os64", 13, ()),
         ("orchard", "os16", 14, SMALL["orchard"]), ("polytunnel", "os16", 15, SMALL["polytunnel"]),
         ("greenhouse", "os16", 16, SMALL["greenhouse"])]
TEST = [("orchard", "vlp32", 21, ()), ("polytunnel", "os64", 22, ()), ("greenhouse", "os64", 23, ()),
        ("polytunnel", "vlp32", 24, ()), ("orchard", "os16", 25, SMALL["orchard"]),
        ("polytunnel", "os16", 26, SMALL["polytunnel"])]
MERGED = {"os16"}  # sensors whose sequences hold merged clouds, as slam-pr map describes them


def sequence_dir(root: Path, split: str, world: str, sensor: str, seed: int, size=()) -> Path:
    """The folder of a spec of TRAIN or TEST (its size flags do not name it)."""
    return root / split / f"{world}_{sensor}_s{seed}"


def horto_dirs(root: Path, split: str) -> list[Path]:
    specs = TRAIN if split == "train" else TEST
    return [sequence_dir(root, split, *spec) / "horto" for spec in specs]


def slam_pr(*argv: str) -> None:
    subprocess.run([sys.executable, "-m", "slam_pr.cli", *argv], check=True)


def make_sequence(out: Path, world: str, sensor: str, seed: int, size=(), keep_bags: bool = False) -> None:
    """Two laps of ``world`` into ``out/horto`` (``size``: more simulate flags), unless it is already
    complete: simulated with ``--horto`` for a dense sensor, simulated, mapped and exported as merged
    clouds for a sensor in ``MERGED``. The bag is deleted unless ``keep_bags`` (training and testing
    read the HORTO folder only)."""
    if (out / "horto" / "positions.txt").is_file():
        print(f"{out}: already there")
        return
    merged = sensor in MERGED
    slam_pr("simulate", "--world", world, "--sensor", sensor, "--seed", str(seed), "--laps", "2", *size,
            *(() if merged else ("--horto",)), "--out", str(out), "-q")
    bags = sorted(out.glob("*.bag"))
    if merged:
        slam_pr("map", str(bags[0]), "--out", str(out / "map"), "--segments", str(out / "segments.json"),
                "--export-horto", str(out / "horto"), "--export-cloud", "merged",
                "--overwrite", "-q")  # --overwrite: the map and export of an interrupted run
    if not keep_bags:
        for bag in bags:
            bag.unlink()


def cmd_data(args: argparse.Namespace) -> None:
    for split, specs in (("train", TRAIN), ("test", TEST)):
        for spec in specs:
            make_sequence(sequence_dir(args.root, split, *spec), *spec, keep_bags=args.keep_bags)


def train_stage(config: Path, extra: dict, data: list[Path], out: Path, resume: bool):
    from pr_model.train.config import TrainConfig, read_yaml
    from pr_model.train.trainer import train

    cfg = TrainConfig.parse({**read_yaml(config), **extra}, str(config))
    result = train(cfg, data, out, resume=resume and (out / "last.pt").is_file(), progress=True)
    print(f"{out.name}: best validation recall@1 {result.best_recall}; checkpoint {result.checkpoint}")
    return result


def installed_history(stage1: dict, stage2: dict) -> dict:
    """The history shipped beside the weights: stage 2's, with stage 1's run summarised under
    ``stage_1``."""
    epochs = stage1.get("epochs", [])
    return {**stage2, "stage_1": {
        "config": str(BACKBONE_CONFIG.relative_to(ROOT)),
        "validation_recall@1_initial": (stage1.get("initial") or {}).get("val", {}).get("recall@1"),
        "validation_recall@1_by_epoch": [e["val"]["recall@1"] for e in epochs if e.get("val")],
        "loss_by_epoch": [e["loss"] for e in epochs],
        "best": stage1.get("best"),
    }}


def install(stage1, stage2, dest: Path) -> Path:
    """Copy stage 2's checkpoint (``TrainResult``s of both stages) to ``dest`` and write the
    history beside it, both atomically; returns the history's path."""
    from pr_model.atomic import atomic_write_bytes, atomic_write_json

    history = dest.with_name(dest.stem + ".history.json")
    atomic_write_json(history, installed_history(stage1.history, stage2.history), indent=2)
    atomic_write_bytes(dest, stage2.checkpoint.read_bytes())
    return history


def cmd_train(args: argparse.Namespace) -> None:
    data = horto_dirs(args.root, "train")
    backbone = train_stage(BACKBONE_CONFIG, {}, data, args.out / "backbone", args.resume)
    result = train_stage(CONFIG, {"init_backbone": str(backbone.checkpoint)}, data, args.out / "default", args.resume)
    if args.install:
        from pr_model.checkpoint import PRETRAINED

        history = install(backbone, result, PRETRAINED)
        print(f"installed {PRETRAINED} and {history}")


def cmd_compare(args: argparse.Namespace) -> None:
    import math

    import torch

    from pr_model.atomic import atomic_write_json, atomic_write_text
    from pr_model.checkpoint import load_model
    from pr_model.eval.protocol import describe_sequence, evaluate_sequence
    from pr_model.models import build_model

    models = {}
    trained = load_model(args.checkpoint) if {"default", "untrained"} & set(args.models) else None
    if "default" in args.models:
        models["default SPVSoAP3D"] = trained
    if "untrained" in args.models:
        torch.manual_seed(0)  # any initialisation is "untrained"; this one is reproducible
        models["untrained SPVSoAP3D"] = build_model(trained.name, **trained.config).eval()
    if "scancontext" in args.models:
        models["scancontext"] = build_model("scancontext")
    table: dict[str, dict[str, dict]] = {name: {} for name in models}
    args.out.mkdir(parents=True, exist_ok=True)
    for path in horto_dirs(args.root, "test"):
        seq = path.parent.name
        for name, model in models.items():
            desc = describe_sequence(model, path, progress=True)
            table[name][seq] = evaluate_sequence(model, path, descriptors=desc)
            print(f"{seq:28s} {name:22s} R@1 {table[name][seq]['recall@1']:.3f}  "
                  f"R@1% {table[name][seq]['recall@1%']:.3f}", flush=True)
    seqs = [p.parent.name for p in horto_dirs(args.root, "test")]
    previous = args.out / "compare.json"
    if previous.is_file():  # keep the models of an earlier run that this one did not evaluate
        table = json.loads(previous.read_text())["results"] | table
    lines = ["| model | " + " | ".join(seqs) + " | MEAN |", "|---" * (len(seqs) + 2) + "|"]
    for name, rows in table.items():
        r1 = [rows[s]["recall@1"] for s in seqs]
        mean = sum(r1) / len(r1) if all(not math.isnan(v) for v in r1) else math.nan
        lines.append(f"| {name} | " + " | ".join(f"{v:.3f}" for v in r1) + f" | **{mean:.3f}** |")
    md = "recall@1 (r_th 10 m, window 100 scans) on unseen simulated sequences\n\n" + "\n".join(lines) + "\n"
    atomic_write_json(args.out / "compare.json", {"checkpoint": str(args.checkpoint), "results": table})
    atomic_write_text(args.out / "compare.md", md)
    print(md)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="step", required=True)
    p = sub.add_parser("data", help="simulate the training and test sequences")
    p.add_argument("--root", type=Path, default=Path("out/default_model"))
    p.add_argument("--keep-bags", action="store_true")
    p = sub.add_parser("train", help="train with the committed config")
    p.add_argument("--root", type=Path, default=Path("out/default_model"))
    p.add_argument("--out", type=Path, default=Path("out/default_model/run"))
    p.add_argument("--resume", action="store_true")
    p.add_argument("--install", action="store_true", help="copy the best checkpoint to pr_model/weights/")
    p = sub.add_parser("compare", help="default model vs Scan Context vs untrained, on the test sequences")
    p.add_argument("--root", type=Path, default=Path("out/default_model"))
    p.add_argument("--checkpoint", type=Path, default=ROOT / "pr_model" / "weights" / "spvsoap3d_default.pt")
    p.add_argument("--out", type=Path, default=Path("out/default_model/compare"))
    p.add_argument("--models", nargs="+", default=["default", "untrained", "scancontext"],
                   choices=["default", "untrained", "scancontext"],
                   help="default: --checkpoint; untrained: its network at its initial weights (seed 0); models "
                        "left out keep their figures from an earlier compare.json in --out")
    args = parser.parse_args()
    {"data": cmd_data, "train": cmd_train, "compare": cmd_compare}[args.step](args)


if __name__ == "__main__":
    main()
