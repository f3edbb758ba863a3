"""Every setting of ``slam-pr map`` in one pydantic model, saved as ``config.yaml`` with the
results. Each stage's section is defined beside the stage; ``slam-pr dump-config`` prints the
defaults."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from slam_pr.config_io import StrictModel
from slam_pr.mapping.candidates import CandidateParams
from slam_pr.mapping.descriptors import DescriptorParams
from slam_pr.mapping.odometry import OdometryParams
from slam_pr.mapping.pose_graph import GraphParams
from slam_pr.mapping.refinement import RefineParams
from slam_pr.mapping.row_segmenter import RowSegmenterParams
from slam_pr.mapping.segment_source import GnssParams
from slam_pr.mapping.submaps import SubmapParams
from slam_pr.mapping.verification import VerificationParams


# output.smoothing_s "auto" with KISS-ICP: keeps the simulated robot's rocking (0.4-1.6 Hz) to 1.4 mm
# and takes 11-20 % off the loop-closed ATE of the simulated sequences (docs/mapping.md, stage 8)
AUTO_SMOOTHING_S = 0.3


class OutputParams(StrictModel):
    map_voxel: float = Field(0.25, gt=0.01, le=5.0, description="m, voxel of map.ply")
    smoothing_s: Literal["auto"] | Annotated[float, Field(ge=0.0, le=2.0)] = Field(
        "auto", description="s, half-width of the local quadratic fit in time of trajectory.tum's poses: a motion "
        f"prior that takes out KISS-ICP's jitter from one scan to the next (0: off; auto: {AUTO_SMOOTHING_S} s with "
        "KISS-ICP, off with --odometry, whose poses are taken as they are)")

    def smoothing_for(self, kiss_icp: bool) -> float:
        """The half-width (s) to smooth with: ``smoothing_s``, or what "auto" means."""
        if self.smoothing_s == "auto":
            return AUTO_SMOOTHING_S if kiss_icp else 0.0
        return float(self.smoothing_s)


class MapConfig(StrictModel):
    """``graph.gnss_lever_arm_m`` of configs written before 2026-12-22 (a map's ``config.yaml``)
    is read as ``gnss.lever_arm_m``, where the setting now lives."""

    odometry: OdometryParams = OdometryParams()
    submaps: SubmapParams = SubmapParams()
    descriptor: DescriptorParams = DescriptorParams()
    segments: RowSegmenterParams = RowSegmenterParams()
    candidates: CandidateParams = CandidateParams()
    verification: VerificationParams = VerificationParams()
    graph: GraphParams = GraphParams()
    gnss: GnssParams = GnssParams()
    refine: RefineParams = RefineParams()
    output: OutputParams = OutputParams()
    query_delay: int = Field(2, ge=0, le=100, description="sub-maps to wait before querying one (its segment settles)")

    @model_validator(mode="before")
    @classmethod
    def _moved_settings(cls, data):
        graph = data.get("graph") if isinstance(data, dict) else None
        if isinstance(graph, dict) and "gnss_lever_arm_m" in graph:
            graph = dict(graph)
            lever = graph.pop("gnss_lever_arm_m")
            gnss = dict(data.get("gnss") or {})
            if "lever_arm_m" in gnss:
                raise ValueError("graph.gnss_lever_arm_m is the old name of gnss.lever_arm_m: give only gnss.lever_arm_m")
            data = {**data, "graph": graph, "gnss": {**gnss, "lever_arm_m": lever}}
        return data
