"""Refinement: every scan registered again against the loop-closed map of the scans around it,
for SLAM ground truth (``refine.rounds`` in the config; off by default).

What the loops leave is not drift but an error that changes from one scan to the next: the
odometry's deskew follows the robot's rocking late, and each scan registered against a local
map made of scans with the same lag follows them (docs/mapping.md, "Refinement"). A pose graph
that fixes a keypose every few metres cannot touch it. Each round:

1. every scan is deskewed along the current trajectory smoothed over ``deskew_smoothing_s``
   (a local quadratic fit of the poses, :func:`slam_pr.trajectory.smoothed`: the scan-to-scan
   jitter of the poses would otherwise skew the sweep with it), downsampled to ``voxel``, with
   its covariances;
2. for each block of ``block_scans`` consecutive scans, a Gaussian voxel map is made of up to
   ``max_target_scans`` other scans, spread evenly among those within ``radius_m`` of the
   block's middle scan and at least ``min_gap_s`` from it in time, each placed with its current
   pose;
3. each scan of the block is registered to it (small_gicp VGICP) from its current pose. A
   registration that moves a scan more than ``max_correction_m`` or turns it more than
   ``max_correction_deg``, or whose inliers are fewer than ``min_inlier_ratio`` of its points,
   is not trusted: the scan keeps its pose. So does a scan with fewer than ``min_target_scans``
   such neighbours.

All scans of a round are registered against the poses the round started from (a Jacobi
update), so the order of the scans does not matter.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np
import small_gicp
from pydantic import Field

from slam_pr.config_io import StrictModel
from slam_pr.geometry import invert, rotation_angle_deg
from slam_pr.scan import Scan
from slam_pr.trajectory import PoseInterpolator, deskew_scan, smoothed


COVARIANCE_NEIGHBOURS = 20


class RefineParams(StrictModel):
    rounds: int = Field(0, ge=0, le=10, description="rounds of registering every scan again against the "
                        "loop-closed map around it, for SLAM ground truth (0: off; 2 is the tested setting)")
    voxel: float = Field(0.2, gt=0.02, le=2.0, description="m, downsampling of each scan and voxel of the map")
    radius_m: float = Field(12.0, gt=0.0, description="m, the map of a block: scans within this of its middle scan")
    min_gap_s: float = Field(1.0, ge=0.0, description="s, scans closer in time than this are left out of a block's map")
    max_target_scans: int = Field(20, ge=1, le=1000, description="scans in a block's map at most (spread evenly)")
    min_target_scans: int = Field(5, ge=1, description="fewer neighbours than this: the block keeps its poses")
    block_scans: int = Field(20, ge=1, le=1000, description="consecutive scans that share one map")
    deskew_smoothing_s: float = Field(0.3, ge=0.0, le=5.0, description="s, half-width of the local quadratic "
                                      "fit of the poses the scans are deskewed along (0: the poses as they are)")
    max_range: float = Field(40.0, gt=0.0, description="m, returns further than this are left out")
    max_correspondence_m: float = Field(1.0, gt=0.0, description="m, VGICP correspondence distance")
    max_correction_m: float = Field(0.5, gt=0.0, description="m, a larger move is not trusted")
    max_correction_deg: float = Field(2.0, gt=0.0, description="deg, a larger turn is not trusted")
    min_inlier_ratio: float = Field(0.3, ge=0.0, le=1.0, description="a registration with fewer inliers "
                                    "(of the scan's downsampled points) is not trusted")
    num_threads: int = Field(2, ge=1, le=256)


@dataclass
class RefineRound:
    refined: int = 0  # scans given a new pose
    isolated: int = 0  # scans with too few neighbours to make a map of
    untrusted: int = 0  # registrations rejected (too large a correction, too few inliers)
    corrections_m: list[float] = field(default_factory=list)
    corrections_deg: list[float] = field(default_factory=list)
    seconds: float = 0.0

    def to_dict(self) -> dict:
        m, d = np.array(self.corrections_m), np.array(self.corrections_deg)
        return {"refined": self.refined, "isolated": self.isolated, "untrusted": self.untrusted,
                "median_correction_m": round(float(np.median(m)), 4) if len(m) else 0.0,
                "median_correction_deg": round(float(np.median(d)), 4) if len(d) else 0.0,
                "seconds": round(self.seconds, 2)}


@dataclass
class Refinement:
    poses: np.ndarray  # (N, 4, 4)
    rounds: list[RefineRound]


# (i, the slam_pr.scan.Scan whose pose is poses[i])
ScanSource = Callable[[], Iterable[tuple[int, Scan]]]


def refine(scans: ScanSource, stamps_ns: np.ndarray, poses: np.ndarray, params: RefineParams,
           progress: Callable[[int, int, str], None] | None = None) -> Refinement:
    """``params.rounds`` rounds of refinement (module docstring) of ``poses`` ((N, 4, 4), one per
    stamp). ``scans()`` yields ``(index, scan)`` for the scans to refine, once per
    round (a bag is read again each time); a scan it does not yield keeps its pose."""
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    poses = np.asarray(poses, dtype=np.float64).copy()
    rounds = []
    for r in range(params.rounds):
        start = time.perf_counter()
        clouds = _clouds(scans, stamps_ns, poses, params)
        poses, stats = _round(clouds, stamps_ns, poses, params,
                              None if progress is None else lambda i, n, r=r: progress(i, n, f"round {r + 1}"))
        stats.seconds = time.perf_counter() - start
        rounds.append(stats)
    return Refinement(poses, rounds)


def _clouds(scans: ScanSource, stamps_ns: np.ndarray, poses: np.ndarray,
            params: RefineParams) -> dict[int, np.ndarray]:
    """Each scan deskewed along the smoothed trajectory and downsampled: float32 (M, 3)."""
    along = smoothed(stamps_ns, poses, params.deskew_smoothing_s)
    trajectory = PoseInterpolator(stamps_ns, along)
    clouds = {}
    for i, scan in scans():
        xyz = deskew_scan(scan, along[i], trajectory)[:, :3].astype(np.float64)
        xyz = xyz[np.linalg.norm(xyz, axis=1) <= params.max_range]
        if len(xyz):
            down = small_gicp.voxelgrid_sampling(xyz, params.voxel, params.num_threads)
            clouds[i] = down.points()[:, :3].astype(np.float32)
    return clouds


class _Gaussians:
    """Each scan's downsampled cloud with its covariances, made when first asked for and kept
    for the ``keep`` scans asked for last: consecutive blocks share most of their neighbours."""

    def __init__(self, clouds: dict[int, np.ndarray], params: RefineParams, keep: int) -> None:
        self.clouds, self.params, self.keep = clouds, params, keep
        self.cache: OrderedDict[int, small_gicp.PointCloud] = OrderedDict()

    def __getitem__(self, i: int) -> small_gicp.PointCloud:
        if i in self.cache:
            self.cache.move_to_end(i)
            return self.cache[i]
        cloud = small_gicp.PointCloud(self.clouds[i].astype(np.float64))
        tree = small_gicp.KdTree(cloud, self.params.num_threads)
        small_gicp.estimate_covariances(cloud, tree, COVARIANCE_NEIGHBOURS, self.params.num_threads)
        self.cache[i] = cloud
        if len(self.cache) > self.keep:
            self.cache.popitem(last=False)
        return cloud


def _round(clouds: dict[int, np.ndarray], stamps_ns: np.ndarray, poses: np.ndarray, params: RefineParams,
           progress: Callable[[int, int], None] | None) -> tuple[np.ndarray, RefineRound]:
    stats = RefineRound()
    gaussians = _Gaussians(clouds, params, keep=4 * params.max_target_scans + params.block_scans)
    indices = np.array(sorted(clouds), dtype=np.int64)
    positions = poses[indices, :3, 3]
    seconds = stamps_ns[indices] * 1e-9
    out = poses.copy()
    for b in range(0, len(indices), params.block_scans):
        block = indices[b:b + params.block_scans]
        mid = b + len(block) // 2
        near = np.flatnonzero((np.linalg.norm(positions - positions[mid], axis=1) <= params.radius_m)
                              & (np.abs(seconds - seconds[mid]) >= params.min_gap_s))
        if len(near) < params.min_target_scans:
            stats.isolated += len(block)
            continue
        if len(near) > params.max_target_scans:
            near = near[np.linspace(0, len(near) - 1, params.max_target_scans).round().astype(int)]
        target = small_gicp.GaussianVoxelMap(params.voxel)
        for j in indices[near]:
            target.insert(gaussians[j], poses[j])
        for k in block:
            source = gaussians[k]
            result = small_gicp.align(target, source, poses[k], max_correspondence_distance=params.max_correspondence_m,
                                      num_threads=params.num_threads)
            change = invert(poses[k]) @ result.T_target_source
            moved, turned = float(np.linalg.norm(change[:3, 3])), rotation_angle_deg(change[:3, :3])
            if (not result.converged or moved > params.max_correction_m or turned > params.max_correction_deg
                    or result.num_inliers < params.min_inlier_ratio * source.size()):
                stats.untrusted += 1
                continue
            out[k] = result.T_target_source
            stats.refined += 1
            stats.corrections_m.append(moved)
            stats.corrections_deg.append(turned)
        if progress is not None:
            progress(b + len(block), len(indices))
    return out, stats
