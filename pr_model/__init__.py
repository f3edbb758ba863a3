"""pr_model: LiDAR place recognition for horticulture (SPVSoAP3D and baselines).

A library in its own right: it takes point arrays and HORTO-3DLM-layout folders and never
imports ``slam_pr``. Heavy dependencies (torch) are imported by the modules that need them,
so ``import pr_model`` stays cheap.
"""

__version__ = "0.1.0"

__all__ = ["build_model", "load_pretrained"]


def build_model(name: str, **config):
    """A registered model by name (see :mod:`pr_model.models`)."""
    from pr_model.models import build_model as build

    return build(name, **config)


def load_pretrained(device="cpu"):
    """The default SPVSoAP3D shipped with the package, in eval mode (no network access)."""
    from pr_model.checkpoint import load_pretrained as load

    return load(device)
