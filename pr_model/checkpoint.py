"""Checkpoints: the model's name and config with its weights, loaded with ``weights_only=True``.

A checkpoint is a dict ``{"format": 1, "model": name, "config": {...}, "state_dict": {...},
"optimizer": ..., "epoch": int, "meta": {...}}`` of plain types and tensors, so torch can load
it without unpickling arbitrary objects. ``load_pretrained()`` loads the default SPVSoAP3D that
ships with the package (no network access).
"""

from __future__ import annotations

import pickle
import re
import warnings
from pathlib import Path
from typing import Any

import torch

from pr_model.atomic import atomic_path
from pr_model.device import resolve_device
from pr_model.errors import DatasetError, PRModelError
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
        with warnings.catch_warnings():  # a foreign pickle's protocol is no news once it is refused
            warnings.filterwarnings("ignore", "Detected pickle protocol", UserWarning)
            ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise DatasetError(f"{path}: no such checkpoint") from None
    except Exception as e:  # noqa: BLE001 - torch raises many types for a bad file
        found = re.search(r"GLOBAL ([\w.]+)", str(e)) if isinstance(e, pickle.UnpicklingError) else None
        if found:
            raise DatasetError(f"{path}: refused: it holds {found[1]}, and a checkpoint may hold only tensors and "
                               "plain types") from None
        reason = e.strerror if isinstance(e, OSError) and e.filename else "empty, truncated or not a torch file"
        raise DatasetError(f"{path}: not a loadable checkpoint ({reason})") from None
    problem = _problem(ckpt)
    if problem:
        raise DatasetError(f"{path}: {problem}")
    return ckpt


def _problem(ckpt: Any) -> str | None:
    """What keeps ``ckpt`` from being a pr_model checkpoint, or None."""
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        return f"not a pr_model checkpoint (format {FORMAT} with model, config and state_dict)"
    missing = [k for k in ("model", "config", "state_dict") if k not in ckpt]
    if missing:
        return f"not a pr_model checkpoint: it has no {' and no '.join(missing)}"
    if not isinstance(ckpt["model"], str):
        return f"'model' is a {type(ckpt['model']).__name__}, not a model name"
    if not isinstance(ckpt["config"], dict) or not all(isinstance(k, str) for k in ckpt["config"]):
        return f"'config' is a {type(ckpt['config']).__name__}, not a mapping of settings"
    if not isinstance(ckpt.get("meta", {}), dict):
        return f"'meta' is a {type(ckpt['meta']).__name__}, not a mapping"
    state = ckpt["state_dict"]
    if not isinstance(state, dict):
        return f"'state_dict' is a {type(state).__name__}, not a mapping of names to tensors"
    bad = [k for k, v in state.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        return f"state_dict entry {bad[0]!r} is a {type(state[bad[0]]).__name__}, not a tensor"
    return None


def load_weights(model, ckpt: dict[str, Any], source: str | Path) -> None:
    """Load ``ckpt``'s weights into ``model`` (float16 ones as float32); a :class:`DatasetError`
    naming ``source`` with the missing, unexpected and misshapen names when they do not fit."""
    state = {k: v.float() if v.is_floating_point() else v for k, v in ckpt["state_dict"].items()}
    expected = model.state_dict()
    problems = []
    shape = [k for k in expected if k in state and state[k].shape != expected[k].shape]
    for what, names in (("missing", [k for k in expected if k not in state]),
                        ("unexpected", [k for k in state if k not in expected]), ("of another shape", shape)):
        if names:
            problems.append(f"{len(names)} {what}: {', '.join(names[:3])}{', ...' if len(names) > 3 else ''}")
    if problems:
        raise DatasetError(f"{source}: weights do not fit model {getattr(model, 'name', type(model).__name__)} "
                           f"({'; '.join(problems)})")
    model.load_state_dict(state)


def load_model(path: str | Path, device: str | torch.device = "cpu"):
    """Rebuild the model of a checkpoint, with its weights, in eval mode on ``device``."""
    device = resolve_device(device)
    ckpt = load_checkpoint(path)
    try:
        model = build_model(ckpt["model"], **ckpt["config"])
    except (PRModelError, ValueError) as e:
        raise DatasetError(f"{path}: {e}") from None
    load_weights(model, ckpt, path)
    model.meta = ckpt.get("meta", {})
    return model.to(device).eval()


def load_pretrained(device: str | torch.device = "cpu"):
    """The default SPVSoAP3D shipped with pr_model (see its ``meta`` for how it was trained)."""
    if not PRETRAINED.is_file():
        raise DatasetError(f"{PRETRAINED}: the default weights are missing from this installation")
    return load_model(PRETRAINED, device)
