"""Device settings (``auto``, ``cpu``, ``cuda``, ``cuda:N``) as torch devices, checked against
this machine, so that a bad setting is one clear error and not a failure deep inside torch."""

from __future__ import annotations

import torch

from pr_model.errors import PRModelError


def resolve_device(setting: str = "auto", local_rank: int | None = None) -> torch.device:
    """``auto``: CUDA when available, else CPU; under torchrun CUDA means the rank's own GPU.

    A :class:`PRModelError` for a setting that is not a CPU or CUDA device, for CUDA on a
    machine without it, and for a GPU index this machine does not have."""
    if setting == "auto":
        setting = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(setting)
    except (RuntimeError, TypeError):
        device = None
    if device is None or device.type not in ("cpu", "cuda"):
        raise PRModelError(f"device {setting!r} is not one of auto, cpu, cuda, cuda:N")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise PRModelError(f"device {setting!r} requested but CUDA is not available")
        if device.index is None:
            device = torch.device("cuda", local_rank or 0)
        if device.index >= torch.cuda.device_count():
            raise PRModelError(f"device {setting!r}: there is no GPU {device.index} "
                               f"(this machine has {torch.cuda.device_count()})")
    return device


__all__ = ["resolve_device"]
