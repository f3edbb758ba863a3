"""The paper's experiment (Table III): SPVSoAP3D's ablation rows against LOGG3D-Net, PointNetVLAD,
OverlapTransformer and Scan Context, leave-one-out over four simulated sequences.

    python scripts/loo_ablation.py data --root out/loo_ablation   # simulate the four sequences
    python scripts/loo_ablation.py run  --root out/loo_ablation   # train and test every fold

``data`` simulates four small sequences (two driven rows of 30 m, two laps, so every row is
revisited the other way), one per world and two sensors, in HORTO-3DLM layout. ``run`` is
``pr-model cross-validate`` with ``scripts/loo_ablation.yaml`` (the models and their common
training budget): each learned model is trained on three sequences and tested on the fourth,
and ``results.md`` / ``results.csv`` hold the table (R@1 / R@1% per held-out sequence, MEAN).
A finished fold is reused when the run is repeated, so an interrupted run continues.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from default_model import make_sequence  # noqa: E402 -- the same simulate-and-convert step

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "scripts" / "loo_ablation.yaml"
SEQUENCES = [("orchard", "vlp32", 31), ("polytunnel", "os64", 32), ("greenhouse", "os64", 33), ("orchard", "os64", 34)]
SIZE = ("--rows", "2", "--row-length", "30")  # two laps, as every make_sequence sequence


def horto_dirs(root: Path) -> list[Path]:
    return [root / f"{world}_{sensor}_s{seed}" / "horto" for world, sensor, seed in SEQUENCES]


def cmd_data(args: argparse.Namespace) -> None:
    for (world, sensor, seed), horto in zip(SEQUENCES, horto_dirs(args.root)):
        make_sequence(horto.parent, world, sensor, seed, SIZE, keep_bags=args.keep_bags)


def cmd_run(args: argparse.Namespace) -> None:
    from pr_model.eval.cross_validation import cross_validate
    from pr_model.train.config import CrossValidationConfig

    cfg = CrossValidationConfig.from_yaml(CONFIG)
    missing = [str(d) for d in horto_dirs(args.root) if not (d / "positions.txt").is_file()]
    if missing:
        sys.exit(f"missing sequences (run `python scripts/loo_ablation.py data --root {args.root}` first): {missing}")
    out = cross_validate(cfg.models, horto_dirs(args.root), args.out or args.root / "results", r_th=cfg.r_th,
                         window=cfg.window, sweep=args.sweep, progress=True)
    print(Path(out["markdown"]).read_text(encoding="utf-8"))
    print(f"table: {out['markdown']} and {out['csv']}")
    for path in out["figures"].values():
        print(f"range sweep: {path}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("data", help="simulate the four sequences")
    p.add_argument("--root", type=Path, default=Path("out/loo_ablation"))
    p.add_argument("--keep-bags", action="store_true")
    p.set_defaults(func=cmd_data)
    p = sub.add_parser("run", help="leave-one-out training and testing")
    p.add_argument("--root", type=Path, default=Path("out/loo_ablation"))
    p.add_argument("--out", type=Path, default=None, help="results folder (default ROOT/results)")
    p.add_argument("--sweep", action="store_true", help="also sweep r_th: each sequence's Fig. 5, every model in it")
    p.set_defaults(func=cmd_run)
    args = parser.parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main()
