"""Model registry: ``build_model(name, **config)`` for every model, learned or hand-crafted.

Baselines and ablations share one training and evaluation loop through this registry; a config
key a model does not take is an error, never silently ignored.
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from pr_model.errors import PRModelError

REGISTRY: dict[str, tuple[str, str]] = {
    "spvsoap3d": ("pr_model.models.spvsoap3d", "SPVSoAP3D"),
    "logg3d": ("pr_model.models.spvsoap3d", "LOGG3D"),
    "pointnetvlad": ("pr_model.models.pointnetvlad", "PointNetVLAD"),
    "overlap_transformer": ("pr_model.models.overlap_transformer", "OverlapTransformer"),
    "scancontext": ("pr_model.models.scancontext", "ScanContext"),
}


def model_class(name: str) -> type:
    try:
        module, cls = REGISTRY[name]
    except KeyError:
        raise PRModelError(f"unknown model {name!r}; available: {', '.join(sorted(REGISTRY))}") from None
    return getattr(importlib.import_module(module), cls)


def model_parameters(name: str) -> dict[str, Any]:
    """The settings model ``name`` takes, with their defaults."""
    sig = inspect.signature(model_class(name).__init__)
    return {k: p.default for k, p in sig.parameters.items() if k != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}


def build_model(name: str, **config: Any):
    """A new (untrained) model ``name`` with ``config`` overriding its defaults."""
    allowed = model_parameters(name)
    unknown = sorted(set(config) - set(allowed))
    if unknown:
        raise PRModelError(f"model {name!r} has no setting {', '.join(unknown)}; it takes: {', '.join(allowed)}")
    return model_class(name)(**config)


__all__ = ["REGISTRY", "build_model", "model_class", "model_parameters"]
