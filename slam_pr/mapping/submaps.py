"""Stage 2: sub-maps. Consecutive deskewed scans are grouped into sub-maps of a few metres of
path; each is one node of the pose graph and one place to recognise.

A sub-map keeps:
- its keypose: the odometry pose of its first scan;
- the indices of its scans and their poses relative to the keypose (for spreading the
  optimised correction over every scan);
- ``cloud``: its scans, one every ``cloud_spacing`` metres of path (consecutive scans overlap
  almost entirely), merged in the keypose frame, cropped to ``radius`` and downsampled to
  ``voxel`` metres (the cloud loops are verified on, and ``map.ply`` is made of; float32). It
  holds only the points the odometry registered: not the mixed pixels it leaves out
  (``odometry.py``), whose fog would inflate a loop's RMSE;
- ``descriptor_cloud``: what the place-recognition model describes (see below).

What the model describes (``descriptor_input``):
- ``scan``: the keyframe scan alone, deskewed. Dense sensors (32 beams and more) see enough in
  one sweep, and SPVSoAP3D is trained on single scans of them.
- ``merged``: ON23-style: the sub-map's scans merged in the keypose frame until about
  ``merge_points`` points, cropped to ``radius`` around the keypose. A 16-beam scan holds too
  few points (~15k) to be recognised alone.
- ``auto``: ``merged`` when the first scan has fewer than ``sparse_scan_points`` points, else
  ``scan``.

Odometry failures: a scan whose pose departs from the constant-velocity prediction by more than
``max_jump`` (m) or ``max_jump_deg`` marks its sub-map unreliable: its cloud does not fit its
keypose (KISS-ICP jumped mid sub-map), so it takes part in no loop. The sub-map before it is
withdrawn from loops as well (``on_withdrawn(submap)``, as it has finished): a jump is often
KISS-ICP catching up with motion it under-registered over the scans before, sliding along a row
that looks the same for metres, so that sub-map's cloud holds the lag. Measured on a small
simulated polytunnel (OS-16, two 15 m rows, two laps, seed 1, 2026-12-23): the odometry fell
0.5 m behind over the first sub-map, as the robot moved off, and caught up in a jump of 0.57 m in
the next; the four loops accepted onto that first sub-map were all 0.8-0.9 m off. Withdrawn, it
took none: 12 loops, none false, against 17 with 4 false (docs/benchmarks.md). That slide came
from the ground rings, which the odometry now thins for a sparse sensor (``ground.py``), but a
jump still says the odometry lost track for a while before it. Normal driving
departs by a few centimetres and tenths of a degree; the jumps seen in the simulated greenhouse
were 0.7-1.5 m and 25-34 degrees in one scan, and gave false loops when they were used. Each jump is
kept (``jumps``: scan, metres, degrees) for the run's report, and added to ``jump_m`` and
``jump_deg`` of the sub-map that held the scan before it: the odometry from that keypose to the
next one has it, so the pose graph loosens that factor and verification allows a loop across it
the correction it needs (the odometry may be that much off).

Gaps: a scan that follows missing ones (``gap_s`` > 0, see ``scan_clock.py``) is skipped by the
jump test (constant velocity over one period does not predict it). After a gap of
``split_gap_s`` or more it starts a new sub-map, which records the gap, so that no cloud spans
a long bridge and the pose graph can loosen the odometry across it. That sub-map ends after
``gap_settle_scans`` scans and takes part in no loop (``settling``): the odometry settles over
the first scans after a long bridge (on the simulated orchard with 2 s gaps, a bridged scan 4.6
degrees off, back within 1 degree five scans later), and a loop on a keypose that is still off
would put its error into the loop. The next sub-map starts at a settled scan. A scan or two
dropped here and there (a recorder under load) is bridged as well as no gap: such short gaps
stay inside the sub-map (``gaps_inside_s``), and loosen the odometry to the next keypose by
their length.

Only finished sub-maps hold clouds, so memory grows with the number of sub-maps (tens of kB
each at 0.2 m voxels), not with the number of scans.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np
from pydantic import Field

from slam_pr.config_io import StrictModel
from slam_pr.geometry import invert, rotation_angle_deg
from slam_pr.scan import SPARSE_SCAN_POINTS


class SubmapParams(StrictModel):
    distance: float = Field(3.0, gt=0.1, le=100.0, description="m of path per sub-map")
    max_scans: int = Field(100, ge=1, le=10000, description="a sub-map also ends after this many scans (robot standing)")
    voxel: float = Field(0.2, gt=0.01, le=2.0, description="m, voxel of the verification cloud")
    cloud_spacing: float = Field(0.5, ge=0.0, le=100.0, description="m of path between scans merged into the verification cloud")
    radius: float = Field(40.0, gt=1.0, le=500.0, description="m around the keypose kept in the clouds")
    descriptor_input: Literal["auto", "scan", "merged"] = Field("auto", description="what the model describes (see docs)")
    merge_points: int = Field(100_000, ge=1000, le=10_000_000, description="points of a merged descriptor cloud (ON23: ~100k)")
    sparse_scan_points: int = Field(SPARSE_SCAN_POINTS, ge=0, description="auto: scans with fewer points are merged")
    max_jump: float = Field(0.3, gt=0.0, description="m a scan's pose may depart from constant velocity before its sub-map is unreliable")
    max_jump_deg: float = Field(5.0, gt=0.0, description="deg, the same for rotation")
    split_gap_s: float = Field(0.5, gt=0.0, description="s; a gap this long or longer ends the sub-map, and the odometry settles after it")
    gap_settle_scans: int = Field(5, ge=1, le=1000, description="after such a gap, this many scans make a sub-map that takes part in no loop")

    def described_cloud(self, first_scan_points: int) -> Literal["scan", "merged"]:
        """What the model describes in a sequence whose first scan has ``first_scan_points``
        points: ``descriptor_input``, where ``auto`` merges the scans of a sparse sensor."""
        if self.descriptor_input != "auto":
            return self.descriptor_input
        return "merged" if first_scan_points < self.sparse_scan_points else "scan"


class Jump(NamedTuple):
    """A scan whose odometry pose departed from the constant-velocity prediction."""

    scan: int  # global scan index
    translation_m: float
    rotation_deg: float


@dataclass
class Submap:
    index: int
    keypose: np.ndarray  # (4, 4) odometry pose of the first scan
    scans: list[int] = field(default_factory=list)  # global scan indices
    relative_poses: list[np.ndarray] = field(default_factory=list)  # scan pose in the keypose frame
    path_start: float = 0.0  # m of path travelled at the keypose
    path_length: float = 0.0  # m of path inside the sub-map
    cloud: np.ndarray | None = None  # (M, 3) float32, keypose frame, voxel-downsampled
    reliable: bool = True  # False when the odometry jumped inside it or in the next sub-map
    descriptor_cloud: np.ndarray | None = None  # (P, 4) float32 x y z intensity, keypose frame
    gap_before_s: float = 0.0  # s of scans missing just before the keypose
    gaps_inside_s: float = 0.0  # s of scans missing between its scans (short gaps, bridged inside)
    settling: bool = False  # starts at a long gap: holds the scans the odometry settles over, takes no loop
    jump_m: float = 0.0  # odometry jumps between this keypose and the next (summed)
    jump_deg: float = 0.0

    @property
    def finished(self) -> bool:
        return self.cloud is not None

    @property
    def loop_ready(self) -> bool:
        """Whether it takes part in loops: no odometry jump inside it or in the next sub-map (its
        cloud fits its keypose), and not the settling sub-map after a long gap (its keypose may
        still be off)."""
        return self.reliable and not self.settling


class SubmapBuilder:
    """Feed ``add(index, pose, points[, gap_s])`` per scan; ``on_finished(submap)`` fires when a sub-map
    closes (and from ``flush`` for the last one), ``on_withdrawn(submap)`` when a jump in the next
    one withdraws a finished sub-map from loops."""

    def __init__(self, params: SubmapParams, on_finished: Callable[[Submap], None],
                 on_withdrawn: Callable[[Submap], None] | None = None) -> None:
        self.params = params
        self.on_finished = on_finished
        self.on_withdrawn = on_withdrawn
        self.submaps: list[Submap] = []
        self.path = 0.0
        self._last_position: np.ndarray | None = None
        self._parts: list[np.ndarray] = []
        self._merged: list[np.ndarray] = []
        self._merged_points = 0
        self._cloud_path = 0.0
        self._history: list[np.ndarray] = []
        self.jumps: list[Jump] = []
        self._merge: bool | None = None if params.descriptor_input == "auto" else params.descriptor_input == "merged"

    @property
    def descriptor_input(self) -> Literal["scan", "merged"] | None:
        """What the model describes: ``descriptor_input``, or what ``auto`` chose at the first
        scan (None before it)."""
        return None if self._merge is None else ("merged" if self._merge else "scan")

    @property
    def current(self) -> Submap | None:
        return self.submaps[-1] if self.submaps and not self.submaps[-1].finished else None

    def add(self, index: int, pose: np.ndarray, points: np.ndarray, gap_s: float = 0.0,
            registered: np.ndarray | None = None) -> None:
        """One registered scan: global index, odometry pose, deskewed (M, 4) x y z intensity,
        the seconds of scans missing before it, and which points the odometry registered ((M,)
        bool; None: all). Only those go into the verification cloud."""
        from kiss_icp.voxelization import voxel_down_sample

        if gap_s > 0.0:
            self._history = []
        jump = self._jump(index, pose)
        sub = self.current
        if jump is not None:
            self.jumps.append(jump)
            if sub is not None:  # the motion from its last scan to this one jumped
                sub.jump_m += jump.translation_m
                sub.jump_deg += jump.rotation_deg
        if self._last_position is not None:
            self.path += float(np.linalg.norm(pose[:3, 3] - self._last_position))
        self._last_position = pose[:3, 3].copy()
        split = gap_s >= self.params.split_gap_s
        if sub is not None and (split or self.path - sub.path_start >= self.params.distance
                                or len(sub.scans) >= self.params.max_scans
                                or (sub.settling and len(sub.scans) >= self.params.gap_settle_scans)):
            self._finish(sub)
            sub = None
        if sub is None:
            sub = Submap(index=len(self.submaps), keypose=pose.copy(), path_start=self.path, gap_before_s=gap_s,
                         settling=split)
            self.submaps.append(sub)
            if self._merge is None:
                self._merge = self.params.described_cloud(len(points)) == "merged"
        else:
            sub.gaps_inside_s += gap_s
        rel = invert(sub.keypose) @ pose
        if jump is not None:
            sub.reliable = False
            before = self.submaps[sub.index - 1] if sub.index else None
            if before is not None and before.reliable:  # it may hold the lag the jump caught up with
                before.reliable = False
                if self.on_withdrawn is not None:
                    self.on_withdrawn(before)
        sub.scans.append(index)
        sub.relative_poses.append(rel)
        sub.path_length = self.path - sub.path_start
        first = len(sub.scans) == 1
        into_cloud = first or self.path - self._cloud_path >= self.params.cloud_spacing
        describe = (first and not self._merge) or (self._merge and self._merged_points < self.params.merge_points)
        if len(points) == 0 or not (into_cloud or describe):
            return
        xyz = points[:, :3] @ rel[:3, :3].T + rel[:3, 3]
        near = np.linalg.norm(xyz[:, :2], axis=1) <= self.params.radius
        if into_cloud:
            self._cloud_path = self.path
            kept = near if registered is None else near & registered
            self._parts.append(voxel_down_sample(np.ascontiguousarray(xyz[kept]), self.params.voxel))
        if describe:
            in_key = np.column_stack([xyz[near], points[near, 3]]).astype(np.float32)
            if self._merge:
                self._merged.append(in_key)
                self._merged_points += len(in_key)
            else:
                sub.descriptor_cloud = in_key

    def _jump(self, index: int, pose: np.ndarray) -> Jump | None:
        """The jump of scan ``index`` if ``pose`` departs from the constant-velocity prediction
        of the last two, else None."""
        history, self._history = self._history, (self._history + [pose])[-2:]
        if len(history) < 2:
            return None
        deviation = invert(history[1] @ invert(history[0]) @ history[1]) @ pose
        jump = Jump(index, float(np.linalg.norm(deviation[:3, 3])), rotation_angle_deg(deviation[:3, :3]))
        if jump.translation_m <= self.params.max_jump and jump.rotation_deg <= self.params.max_jump_deg:
            return None
        return jump

    def flush(self) -> None:
        """Close the sub-map in progress (end of the sequence)."""
        if self.current is not None:
            self._finish(self.current)

    def _finish(self, sub: Submap) -> None:
        from kiss_icp.voxelization import voxel_down_sample

        parts = [p for p in self._parts if len(p)]
        cloud = voxel_down_sample(np.concatenate(parts), self.params.voxel) if parts else np.zeros((0, 3))
        sub.cloud = np.asarray(cloud, dtype=np.float32)
        if self._merge:
            merged = np.concatenate(self._merged) if self._merged else np.zeros((0, 4), np.float32)
            sub.descriptor_cloud = merged[: self.params.merge_points]
        elif sub.descriptor_cloud is None:
            sub.descriptor_cloud = np.zeros((0, 4), np.float32)
        self._parts, self._merged, self._merged_points = [], [], 0
        self.on_finished(sub)
