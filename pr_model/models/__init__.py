"""Model registry: ``build_model(name, **config)`` for every model, learned or hand-crafted.

Baselines and ablations share one training and evaluation loop through this registry; a config
key a model does not take is an error, never silently ignored.
"""

from __future__ import annotations

import importlib
import inspect
import reprlib
import typing
from typing import Any

from pydantic import TypeAdapter, ValidationError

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
    """A new (untrained) model ``name`` with ``config`` overriding its defaults.

    Each setting is validated (pydantic's lax mode) against the type its model declares, so a
    wrong value is one error naming the setting, not a failure inside the model."""
    allowed = model_parameters(name)
    unknown = sorted(set(config) - set(allowed))
    if unknown:
        raise PRModelError(f"model {name!r} has no setting {', '.join(unknown)}; it takes: {', '.join(allowed)}")
    hints = typing.get_type_hints(model_class(name).__init__)
    checked = {}
    for key, value in config.items():
        try:
            checked[key] = TypeAdapter(hints.get(key, Any)).validate_python(value)
        except ValidationError as e:
            reason = e.errors()[0]["msg"]
            raise PRModelError(f"model {name!r}: setting {key} = {reprlib.repr(value)}: {reason}") from None
    return model_class(name)(**checked)


__all__ = ["REGISTRY", "build_model", "model_class", "model_parameters"]
