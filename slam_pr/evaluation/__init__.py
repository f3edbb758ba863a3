"""Evaluation of a ``slam-pr map`` run against a reference (``slam-pr evaluate``).

- :mod:`~slam_pr.evaluation.reference`: the reference, from a TUM file or a bag (Odometry or GNSS).
- :mod:`~slam_pr.evaluation.metrics`: association, alignment, ATE, RPE, KITTI-style drift.
- :mod:`~slam_pr.evaluation.loops`: loop precision and recall.
- :mod:`~slam_pr.evaluation.report`: ``evaluation.json``, ``report.md`` and the figures.
- :mod:`~slam_pr.evaluation.evaluate`: :func:`evaluate_run`, the whole of it as one call.
"""

from slam_pr.evaluation.evaluate import DEFINITIONS, Evaluation, evaluate_run
from slam_pr.evaluation.reference import Reference, load_reference

__all__ = ["DEFINITIONS", "Evaluation", "Reference", "evaluate_run", "load_reference"]
