"""pr_model: LiDAR place recognition for horticulture (SPVSoAP3D and baselines).

A library in its own right: it takes point arrays and HORTO-3DLM-layout folders and never
imports ``slam_pr``. Heavy dependencies (torch) are imported by the modules that need them,
so ``import pr_model`` stays cheap.
"""

__version__ = "0.1.0"
