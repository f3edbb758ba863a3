"""Checkpoints: the model's name and config with its weights, loaded with ``weights_only=True``.

A checkpoint is a dict ``{"format": 1, "model": name, "config": {...}, "state_dict": {...},
"optimizer": ..., "epoch": int, "meta": {...}}`` of plain types and tensors, so torch can load
it without unpickling arbitrary objects. ``load_pretrained()`` loads the default SPVSoAP3D that
ships with the package (no network access).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from pr_model.atomic import atomic_path
from pr_model.errors import DatasetError
from pr_model.models import build_model

FORMAT = 1
PRETRAINED = Path(__file__).resolve().parent / "weights" / "spvsoap3d_default.pt"


def save_checkpoint(path: str | Path, model, *, optimizer: torch.optim.Optimizer | None = None, epoch: int | None = None,
                    meta: dict[str, Any] | None = None, half: bool = False) -> None:
    """Write ``model`` (and optionally the optimiser state) atomically. ``half`` stores floating
    weights as float16 (half the size; for shipped weights, not for resuming training)."""
    state = {k: (v.half() if half and v.is_floating_point() else v).detach().cpu() for k, v in model.state_dict().items()}
    ckpt = {"format": FORMAT, "model": model.name, "config": dict(model.config), "state_dict": state,
            "epoch": epoch, "meta": dict(meta or {})}
    if optimizer is not None:
        ckpt["optimizer"] = optimizer.state_dict()
    with atomic_path(Path(path)) as tmp:
        torch.save(ckpt, tmp)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The checkpoint dict, loaded with ``weights_only=True``; a clear error for anything else."""
    path = Path(path)
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise DatasetError(f"{path}: no such checkpoint") from None
    except Exception as e:  # noqa: BLE001 - torch raises many types for a bad file
        raise DatasetError(f"{path}: not a loadable checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT or "model" not in ckpt or "state_dict" not in ckpt:
        raise DatasetError(f"{path}: not a pr_model checkpoint (format {FORMAT} with model and state_dict)")
    return ckpt


def load_model(path: str | Path, device: str | torch.device = "cpu"):
    """Rebuild the model of a checkpoint, with its weights, in eval mode on ``device``."""
    ckpt = load_checkpoint(path)
    model = build_model(ckpt["model"], **ckpt["config"])
    state = {k: v.float() if v.is_floating_point() else v for k, v in ckpt["state_dict"].items()}
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise DatasetError(f"{path}: weights do not fit model {ckpt['model']} ({e})") from e
    model.meta = ckpt.get("meta", {})
    return model.to(device).eval()


def load_pretrained(device: str | torch.device = "cpu"):
    """The default SPVSoAP3D shipped with pr_model (see its ``meta`` for how it was trained)."""
    if not PRETRAINED.is_file():
        raise DatasetError(f"{PRETRAINED}: the default weights are missing from this installation")
    return load_model(PRETRAINED, device)
