"""The loop-closure plugin as a Python object: feed it scans (or poses from another odometry),
read back loops and optimised poses. ``slam-pr map`` is a thin loop around it.

    lc = LoopClosure(MapConfig())
    for scan in scans:
        lc.process_scan(scan.points, scan.times, scan.stamp_ns)   # KISS-ICP inside
        # or: lc.add_pose(pose, deskewed_points, stamp_ns)         # your odometry
    result = lc.finish()
    result.poses            # (N, 4, 4) optimised pose per scan
    lc.loops                # every candidate verified, accepted or not, and why

Per finished sub-map: its keypose joins the pose graph (odometry factor), its descriptor the
retrieval index and its keypose the segment labels. ``query_delay`` sub-maps later (so that the
segment of a keypose at a row end is settled) it is queried: the top-k descriptor matches in its
own segment, away from recent path, are verified by registration from the current graph
estimate; accepted loops become robust factors and iSAM2 updates. ``finish`` closes the last
sub-map, queries what is left, runs a final batch optimisation and spreads each keypose's
correction over its scans.
"""

from __future__ import annotations

import bisect
import time
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from slam_pr.errors import ConfigError
from slam_pr.geometry import invert
from slam_pr.io.pointcloud2 import MAX_SWEEP_S
from slam_pr.mapping.candidates import CandidateIndex
from slam_pr.mapping.config import MapConfig
from slam_pr.mapping.descriptors import Describer
from slam_pr.mapping.gnss_calibration import GnssCheck, check_gnss
from slam_pr.mapping.odometry import Odometry
from slam_pr.mapping.pose_graph import OUTLIER_WEIGHT, PoseGraph, spread_corrections
from slam_pr.mapping.scan_clock import ScanClock, Step
from slam_pr.mapping.segment_source import FileSegments, GnssSegments, TrajectorySegments
from slam_pr.mapping.submaps import Submap, SubmapBuilder
from slam_pr.mapping.verification import TESTS, VerificationParams, prepare, verify
from slam_pr.segments import Segments
from slam_pr.trajectory import PoseInterpolator


@dataclass
class Loop:
    """One verified candidate (a row of ``loops.csv``)."""

    query: int  # sub-map indices
    match: int
    query_scan: int  # scan index of each keypose
    match_scan: int
    rank: int
    descriptor_distance: float
    query_segment: int
    match_segment: int
    accepted: bool
    reason: str  # "accepted", or what each failed test found
    fitness: float
    overlap: float
    rmse: float
    degeneracy: float
    T_match_query: np.ndarray  # 4x4, the registered relative pose
    weight: float = float("nan")  # robust kernel weight after the final optimisation
    failed: tuple[str, ...] = ()  # the verification tests it failed (``verification.TESTS``), in the order of ``reason``


@dataclass
class MapResult:
    stamps_ns: np.ndarray  # (N,) int64
    odometry: np.ndarray  # (N, 4, 4)
    poses: np.ndarray  # (N, 4, 4) optimised
    keyposes: np.ndarray  # (K, 4, 4) optimised
    timings: dict[str, float]
    counts: dict[str, int]
    rejected_by: dict[str, int] = field(default_factory=dict)  # loops failing each verification test (TESTS)
    gnss_check: GnssCheck | None = None  # the fixes against the odometry (clock, lever arm), where fixes were used
    # the odometry's rotation sigma of the final pass (deg per sqrt(m)): the configured one, or
    # the one the loops measured (graph.odom_rot_sigma_from_loops), and from how many loops
    odometry_rot_sigma: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)  # what looks wrong, though the result is complete
    gnss_warnings: list[str] = field(default_factory=list)  # the same, of the GNSS fixes


@dataclass
class _Timer:
    """Seconds per stage, each counted once: ``add(stage, since, nested_since)`` leaves out the
    seconds that stages timed inside it took (a scan that finishes a sub-map runs the graph,
    descriptor, candidate and verification stages inside the ``submaps`` stage)."""

    seconds: dict[str, float] = field(default_factory=lambda: defaultdict(float))

    def total(self) -> float:
        return sum(self.seconds.values())

    def add(self, stage: str, since: float, nested_since: float | None = None) -> float:
        """``nested_since``: ``total()`` when the stage began; what the others gained since is theirs."""
        now = time.perf_counter()
        nested = 0.0 if nested_since is None else self.total() - nested_since
        self.seconds[stage] += now - since - nested
        return now


#: Loops rejected for their turn alone, at least, before :func:`turn_warning` speaks.
TURN_WARNING_LOOPS = 3


def turn_warning(loops: list[Loop], params: VerificationParams) -> str | None:
    """A warning where more loops were rejected for their turn alone than were accepted (at
    least ``TURN_WARNING_LOOPS``): the odometry's heading then likely drifts more than
    ``rotation_drift`` allows, and loop closure gave up where it was needed most (on the tests'
    orchard drifting 0.3 deg/m in heading, every loop was rejected so, all of them right)."""
    turned = sum(loop.failed == ("turn",) for loop in loops)
    accepted = sum(loop.accepted for loop in loops)
    if turned < TURN_WARNING_LOOPS or turned <= accepted:
        return None
    return (f"{turned} loops were rejected only because they turned the odometry's heading further than it may "
            f"drift ({params.rotation_floor:g} deg + verification.rotation_drift {params.rotation_drift:g} deg/m "
            f"of path between the keyposes), against {accepted} accepted: if this odometry drifts more in heading, "
            "raise verification.rotation_drift and map again")


class LoopClosure:
    """Segment-constrained place-recognition loop closure over a LiDAR sequence.

    Args:
        config: every setting (:class:`MapConfig`).
        segments: :class:`Segments` in the ``map`` frame, or in ``enu`` (placed by the fixes given
            to :meth:`add_gnss`, with the config's ``gnss`` section); a :class:`FileSegments`
            (another frame, moved into the map) or :class:`GnssSegments`; None derives rows and
            headlands from the trajectory.
        describer: a ready :class:`Describer` (to share one model between runs); None builds
            the one the config names.
    """

    def __init__(
        self,
        config: MapConfig | None = None,
        segments: Segments | FileSegments | GnssSegments | None = None,
        describer: Describer | None = None,
    ) -> None:
        self.config = config or MapConfig()
        cfg = self.config
        self.describer = describer or Describer(cfg.descriptor)
        self.segments = _segment_source(segments, cfg)
        self._gnss_segments = isinstance(self.segments, GnssSegments)
        self.graph = PoseGraph(cfg.graph, cfg.gnss.lever_arm_m)
        self.index = CandidateIndex()
        # faiss searches Euclidean descriptors only; other models use their own distance.
        self._candidate_params = (
            cfg.candidates if self.describer.euclidean else cfg.candidates.model_copy(update={"backend": "exact"})
        )
        self.builder = SubmapBuilder(cfg.submaps, self._on_submap, self._on_withdrawn)
        self._odometry: Odometry | None = None
        self.clock = ScanClock()
        self.loops: list[Loop] = []
        self.stamps_ns: list[int] = []
        self.scan_poses: list[np.ndarray] = []  # odometry pose per scan
        self.scan_submap: list[int] = []
        self._pending: list[int] = []
        self.timer = _Timer()
        self.counts: dict[str, int] = defaultdict(int)
        self.rejected_by: dict[str, int] = dict.fromkeys(TESTS, 0)  # a loop may fail several tests
        self._finished = False
        self._input: str | None = None  # "process_scan" or "add_pose": one odometry per run
        self._fixes: list[tuple[int, np.ndarray, np.ndarray]] = []  # GNSS fixes that may be a keypose's nearest
        self._keyposes_fixed = 0  # finished keyposes given their nearest fix (or found to have none)
        self._fix_log: list[tuple[int, np.ndarray]] = []  # every fix used: stamp (GNSS clock), ENU xy
        self._gnss_check: GnssCheck | None = None  # made by the first finish()

    # -- input ---------------------------------------------------------------------------
    def process_scan(self, points: np.ndarray, timestamps: np.ndarray | None, stamp_ns: int,
                     intensity: np.ndarray | None = None) -> np.ndarray:
        """Register a raw sweep with KISS-ICP and map it; returns its odometry pose.

        ``points`` (N, 3) in the sensor frame, ``timestamps`` (N,) seconds relative to
        ``stamp_ns`` (``header.stamp``, integer nanoseconds) for deskewing, or None; times of
        more than :data:`~slam_pr.io.pointcloud2.MAX_SWEEP_S` from the stamp are an error (absolute
        times, or nanoseconds: :func:`slam_pr.io.pointcloud2.decode` converts those). Non-finite
        points are dropped. ``intensity`` (N,) is optional."""
        self._check_input("process_scan")
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {points.shape}")
        finite = np.isfinite(points).all(axis=1)
        if timestamps is not None:
            timestamps = np.asarray(timestamps, dtype=np.float64)
            if timestamps.shape != (len(points),):
                raise ValueError(f"{len(points)} points but timestamps of shape {timestamps.shape}")
            finite &= np.isfinite(timestamps)
            timestamps = timestamps[finite]
            if len(timestamps) and float(np.abs(timestamps).max()) > MAX_SWEEP_S:
                raise ValueError(f"timestamps must be seconds relative to stamp_ns, within {MAX_SWEEP_S} s of it "
                                 f"(a sweep lasts about 0.1 s); got up to {float(np.abs(timestamps).max()):.6g}: "
                                 "absolute times, or nanoseconds?")
        if intensity is not None:
            intensity = np.asarray(intensity)
            if intensity.shape != (len(points),):
                raise ValueError(f"{len(points)} points but intensity of shape {intensity.shape}")
            intensity = intensity[finite]
        step = self._step(stamp_ns)
        if self._odometry is None:
            self._odometry = Odometry(self.config.odometry)
        t = time.perf_counter()
        pose, deskewed, registered = self._odometry.register(points[finite], timestamps, intensity, step.periods)
        self.timer.add("odometry", t)
        self._add(pose, deskewed, stamp_ns, step.gap_s, registered)
        return pose

    def add_pose(self, pose: np.ndarray, points: np.ndarray, stamp_ns: int) -> None:
        """Map a scan whose pose comes from another odometry: ``pose`` (4, 4) sensor pose in
        the odometry frame at ``stamp_ns`` (integer nanoseconds), ``points`` (N, 3|4) deskewed, in
        the sensor frame (the 4th column is intensity)."""
        self._check_input("add_pose")
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise ValueError("pose must be a finite 4x4 matrix")
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] not in (3, 4):
            raise ValueError(f"points must be (N, 3) or (N, 4), got {points.shape}")
        points = points[np.isfinite(points).all(axis=1)]
        if points.shape[1] == 3:
            points = np.column_stack([points, np.zeros(len(points))])
        self._add(pose, points, stamp_ns, self._step(stamp_ns).gap_s)

    def add_gnss(self, stamp_ns: int, enu: np.ndarray, covariance: np.ndarray | None) -> None:
        """A GNSS fix (antenna position in a local ENU frame, metres, and its 3x3 covariance, or
        None where unknown), ``stamp_ns`` on the GNSS clock (``gnss.time_offset_s`` takes it to
        the scans'). The fix nearest a keypose, if within ``gnss.max_fix_gap_s`` of it, is that
        keypose's: with ``graph.gnss`` it becomes a factor on it (if it has a covariance), and with
        :class:`GnssSegments` (``enu`` polygons, in the same ENU frame) it places the keypose in its
        segment. Otherwise fixes are unused. Fixes come in time order, and may come before or
        after the scans around them."""
        if self._finished:
            raise RuntimeError("finish() was called; start a new LoopClosure")
        if self.config.graph.gnss or self._gnss_segments:
            cov = None if covariance is None else np.asarray(covariance, np.float64)
            self._fix_log.append((int(stamp_ns), np.asarray(enu, np.float64)[:2].copy()))
            stamp = int(stamp_ns) - round(self.config.gnss.time_offset_s * 1e9)
            self._fixes.append((stamp, np.asarray(enu, np.float64), cov))
            self._attach_fixes()

    def _attach_fixes(self, final: bool = False) -> None:
        """Give each finished keypose the fix nearest it (scan clock), where that is within
        ``gnss.max_fix_gap_s``: one fix, however fast the receiver. A keypose waits until a fix
        beyond that gap after it has come (fixes come in time order), or for ``final``."""
        done = [s for s in self.submaps if s.finished]
        if not self._fixes or self._keyposes_fixed == len(done):
            return
        self._fixes.sort(key=lambda f: f[0])
        fix_ns = np.array([f[0] for f in self._fixes], dtype=np.int64)
        max_gap_ns = round(self.config.gnss.max_fix_gap_s * 1e9)
        k = self._keyposes_fixed
        while k < len(done):
            stamp = self.stamps_ns[done[k].scans[0]]
            if not final and fix_ns[-1] <= stamp + max_gap_ns:
                break  # a nearer fix may still come
            j = int(np.argmin(np.abs(fix_ns - stamp)))
            if abs(int(fix_ns[j]) - stamp) <= max_gap_ns:
                _, enu, cov = self._fixes[j]
                if self._gnss_segments:
                    self.segments.add_fix(k, enu, cov)
                if self.config.graph.gnss and cov is not None:
                    self.graph.add_gnss(k, enu, cov, self._odometry_motion(done[k].scans[0], int(fix_ns[j])))
                    self.counts["gnss_factors"] += 1
            k += 1
        self._keyposes_fixed = k
        # later keyposes lie after this one: fixes more than the gap before it are no one's
        after_ns = self.stamps_ns[done[min(k, len(done) - 1)].scans[0]] - max_gap_ns
        self._fixes = [f for f in self._fixes if f[0] >= after_ns]

    def _odometry_motion(self, scan: int, stamp_ns: int) -> np.ndarray:
        """(4, 4) the odometry's pose at ``stamp_ns`` in the frame of scan ``scan``'s pose:
        interpolated between the two scans around ``stamp_ns`` (slerp and lerp), or extrapolated
        from the two nearest at either end of the scans so far."""
        stamps = self.stamps_ns  # ascending (process_scan / add_pose refuse others); not copied per fix
        if len(stamps) < 2 or stamp_ns == stamps[scan]:
            return np.eye(4)
        hi = min(max(bisect.bisect_left(stamps, stamp_ns), 1), len(stamps) - 1)
        pair = PoseInterpolator(np.array(stamps[hi - 1:hi + 1], dtype=np.int64),
                                np.array(self.scan_poses[hi - 1:hi + 1]))
        return invert(self.scan_poses[scan]) @ pair.at_stamp(stamp_ns)

    def _check_input(self, kind: str) -> None:
        """One run takes raw scans (KISS-ICP inside) or poses from another odometry, not both:
        KISS-ICP would carry on from a map and motion that the other odometry's scans never reached."""
        if self._finished:
            raise RuntimeError("finish() was called; start a new LoopClosure")
        if self._input is None:
            self._input = kind
        elif self._input != kind:
            raise ValueError(f"this LoopClosure was fed with {self._input}(); {kind}() cannot be mixed with it "
                             "(one odometry per run): start a new LoopClosure")

    def _step(self, stamp_ns: int) -> Step:
        """Check the next scan's stamp; the gap before it, if any (:class:`ScanClock`)."""
        if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer)):
            raise TypeError(f"stamp_ns must be an integer number of nanoseconds (header.stamp: sec * 10**9 + "
                            f"nanosec), got {type(stamp_ns).__name__} {stamp_ns!r}")
        stamp_ns = int(stamp_ns)
        if self.stamps_ns and stamp_ns <= self.stamps_ns[-1]:
            raise ValueError(f"scan stamp {stamp_ns} ns is not after the previous one ({self.stamps_ns[-1]} ns)")
        return self.clock.step(stamp_ns)

    def _add(self, pose: np.ndarray, points: np.ndarray, stamp_ns: int, gap_s: float,
             registered: np.ndarray | None = None) -> None:
        t, others = time.perf_counter(), self.timer.total()
        index = len(self.stamps_ns)
        self.stamps_ns.append(int(stamp_ns))
        self.scan_poses.append(pose.copy())
        # a finished sub-map is described, queried and verified in here
        self.builder.add(index, pose, points, gap_s, registered)
        self.scan_submap.append(len(self.builder.submaps) - 1)
        self.timer.add("submaps", t, others)

    # -- per sub-map -----------------------------------------------------------------------
    @property
    def submaps(self) -> list[Submap]:
        return self.builder.submaps

    def _on_submap(self, sub: Submap) -> None:
        t = time.perf_counter()
        before = self.submaps[sub.index - 1] if sub.index else None  # its odometry reaches this keypose
        gap_s = sub.gap_before_s + (before.gaps_inside_s if before else 0.0)  # all the gaps its odometry bridged
        self.graph.add_keypose(sub.keypose, gap_s, before.jump_m if before else 0.0, before.jump_deg if before else 0.0)
        self.segments.add(sub.keypose)
        self._attach_fixes()
        t = self.timer.add("graph", t)
        descriptor = self.describer.describe(sub.descriptor_cloud) if sub.loop_ready else None
        self.counts["unreliable_submaps"] += not sub.reliable
        self.counts["settling_submaps"] += sub.settling
        t = self.timer.add("descriptors", t)
        self.index.add(descriptor, sub.path_start)
        self._pending.append(sub.index)
        sub.descriptor_cloud = None  # described; keep memory bounded
        self._query_ready(final=False)
        t = time.perf_counter()
        self.graph.update()
        self.timer.add("graph", t)

    def _on_withdrawn(self, sub: Submap) -> None:
        """A jump just after finished sub-map ``sub`` withdraws it from loops. It has not queried
        yet (queries wait ``query_delay`` sub-maps); with ``query_delay`` 0 the loops it made stand."""
        self.index.withdraw(sub.index)
        self.counts["unreliable_submaps"] += 1

    def _query_ready(self, final: bool) -> None:
        last_ready = len(self.submaps) - 1 - self.config.query_delay
        still = []
        for k in self._pending:
            if final or (k <= last_ready and self.segments.is_settled(k)):
                self._query(k)
            else:
                still.append(k)
        self._pending = still

    def _query(self, k: int) -> None:
        cfg = self.config
        t = time.perf_counter()
        labels = self.segments.labels()
        fn = None if self.describer.euclidean else self.describer.distance
        candidates, removed = self.index.query_with_stats(k, labels, self._candidate_params, distance_fn=fn)
        t = self.timer.add("candidates", t)
        self.counts["candidates"] += len(candidates)
        self.counts["removed_by_segment"] += removed
        estimates = self.graph.poses()
        # The query's cloud (every candidate's source), prepared for verification once for all of
        # them: preparing the two clouds is about half of a verification (verification.prepare).
        query = prepare(self.submaps[k].cloud, cfg.verification, f"sub-map {k}") if candidates else None
        for c in candidates:
            target, source = self.submaps[c.match], self.submaps[c.query]
            init = invert(estimates[c.match]) @ estimates[c.query]
            path = source.path_start - target.path_start
            between = self.submaps[min(c.match, c.query):max(c.match, c.query)]
            v = verify(target.cloud, query, init, cfg.verification, path_distance=path,
                       jump_m=sum(s.jump_m for s in between), jump_deg=sum(s.jump_deg for s in between))
            loop = Loop(
                query=c.query, match=c.match, query_scan=source.scans[0], match_scan=target.scans[0], rank=c.rank,
                descriptor_distance=float(c.distance), query_segment=int(c.query_segment),
                match_segment=int(c.match_segment), accepted=v.accepted, reason=v.reason, fitness=v.fitness,
                overlap=v.overlap, rmse=v.rmse, degeneracy=v.degeneracy, T_match_query=v.T_target_source,
                failed=v.failed,
            )
            self.loops.append(loop)
            for test in v.failed:
                self.rejected_by[test] += 1
            if v.accepted:
                self.graph.add_loop(c.match, c.query, v.T_target_source, v.information)
                self.counts["accepted"] += 1
                break  # one loop per query; the graph update sharpens the next guesses
        self.timer.add("verification", t)

    # -- output --------------------------------------------------------------------------
    def odometry_jumps(self) -> list[dict]:
        """Every scan whose odometry jumped (see ``submaps.py``), with its stamp: the trajectory
        after it is suspect, and its sub-map and the one before took part in no loop."""
        return [{"scan": j.scan, "stamp_ns": self.stamps_ns[j.scan], "translation_m": round(j.translation_m, 3),
                 "rotation_deg": round(j.rotation_deg, 2)} for j in self.builder.jumps]

    @property
    def num_accepted(self) -> int:
        return sum(loop.accepted for loop in self.loops)

    def optimized_poses(self) -> np.ndarray:
        """(N, 4, 4) current optimised pose of every scan mapped so far (iSAM2 estimate until
        ``finish``, the final batch optimum after)."""
        done = [s for s in self.submaps if s.finished]
        if not done:
            return np.array(self.scan_poses).reshape(-1, 4, 4)
        keypose_odom = np.array([s.keypose for s in self.submaps])
        estimates = self.graph.poses()
        if len(estimates) < len(keypose_odom):  # the open sub-map follows the last correction
            last = estimates[-1] @ invert(keypose_odom[len(estimates) - 1])
            extra = [last @ p for p in keypose_odom[len(estimates):]]
            estimates = np.concatenate([estimates, np.array(extra)])
        return spread_corrections(np.array(self.scan_poses), np.array(self.scan_submap), keypose_odom, estimates)

    @property
    def unregistered_scans(self) -> int:
        """Scans with too few points to register, whose poses were predicted (0 with add_pose)."""
        return 0 if self._odometry is None else self._odometry.unregistered

    def finish(self) -> MapResult:
        """Close the last sub-map, run the final queries and the batch optimisation. Without any
        scan the result is empty (no poses)."""
        if not self._finished and not self.stamps_ns:
            self._finished = True
        if not self._finished:
            self.builder.flush()
            self._attach_fixes(final=True)
            self._query_ready(final=True)
            t = time.perf_counter()
            self.graph.update()
            self.graph.optimize()
            weights = self.graph.loop_weights()
            accepted = [loop for loop in self.loops if loop.accepted]
            for loop, w in zip(accepted, weights):
                loop.weight = float(w)
            t = self.timer.add("graph", t)
            self._gnss_check = self._check_gnss()
            if self._gnss_check is not None:
                self.timer.add("gnss_check", t)
            self._finished = True
        poses = self.optimized_poses()
        heights = None if self._odometry is None else self._odometry.heights
        counts = dict(self.counts) | {
            "scans": len(self.stamps_ns),
            "submaps": len(self.submaps),
            "verified": len(self.loops),
            "accepted": self.num_accepted,
            "rejected": len(self.loops) - self.num_accepted,
            # accepted loops the final optimisation weighted below OUTLIER_WEIGHT: treated as outliers
            "outlier_loops": sum(loop.accepted and loop.weight < OUTLIER_WEIGHT for loop in self.loops),
            "unregistered_scans": self.unregistered_scans,
            "gaps": self.clock.gaps,
            "longest_gap_ms": round(1000 * self.clock.longest_gap_s),
            "scan_rate_changes": self.clock.rate_changes,
            "bridged_scans": 0 if self._odometry is None else self._odometry.bridged,
            # sweeps whose motion turned away from the predicted one, deskewed and registered again (odometry.redeskew_deg)
            "redeskewed_scans": 0 if self._odometry is None else self._odometry.redeskewed,
            # of the returns within range, the share left out of registration as mixed pixels
            "mixed_pixels_pct": 0.0 if self._odometry is None else self._odometry.mixed_pixel_pct(),
            # whether registration kept only a few of the ground's returns (odometry.ground_thinning)
            "ground_thinned": self._odometry is not None and bool(self._odometry.ground_thinned),
            # sweeps levelled on the mapped ground heights (odometry.ground_height), and those left as ICP had them
            "ground_levelled_scans": 0 if heights is None else heights.corrected,
            "ground_unlevelled_scans": 0 if heights is None else heights.skipped,
            "odometry_jumps": len(self.builder.jumps),
        }
        if self._gnss_segments:
            counts |= self.segments.placement_counts()
        check = self._gnss_check
        return MapResult(
            stamps_ns=np.array(self.stamps_ns, dtype=np.int64), odometry=self._odometry_poses(), poses=poses,
            keyposes=self.graph.poses(),
            timings=dict(self.timer.seconds), counts=counts, rejected_by=dict(self.rejected_by), gnss_check=check,
            odometry_rot_sigma={"deg_per_sqrt_m": round(self.graph.odom_rot_sigma_deg_per_sqrt_m, 4),
                                "configured": self.config.graph.odom_rot_sigma_deg_per_sqrt_m,
                                "measured_from_loops": self.graph.rot_sigma_loops},
            warnings=[] if (turned := turn_warning(self.loops, self.config.verification)) is None else [turned],
            gnss_warnings=[check.warning("Keyposes were placed (and GNSS factors made) with fixes from the wrong "
                                         "places, so map again once they are right")]
            if check is not None and check.disagrees else [],
        )

    def _odometry_poses(self) -> np.ndarray:
        return np.array(self.scan_poses).reshape(-1, 4, 4)

    def _check_gnss(self) -> GnssCheck | None:
        """The fixes against the odometry alone, which neither the fixes nor the loops moved:
        the clock offset and lever arm that fit best (:func:`check_gnss`)."""
        if not self._fix_log:
            return None
        fix_ns, fix_xy = zip(*self._fix_log)
        g = self.config.gnss
        return check_gnss(np.array(self.stamps_ns, dtype=np.int64), self._odometry_poses(),
                          np.array(fix_ns, dtype=np.int64), np.array(fix_xy), g.time_offset_s, g.lever_arm_m)


def _segment_source(segments, config: MapConfig):
    """The labelling of keyposes that ``segments`` gives (see :class:`LoopClosure`)."""
    if segments is None:
        return TrajectorySegments(config.segments)
    if isinstance(segments, Segments):
        if segments.frame == "enu":
            return GnssSegments(segments, config.gnss)
        if segments.frame != "map":
            raise ConfigError(f"segments in frame {segments.frame!r}: pass FileSegments(segments, T_frame_map) to "
                              "place them in the map frame")
        return FileSegments(segments)
    if isinstance(segments, GnssSegments) and segments.params != config.gnss:
        raise ConfigError("GnssSegments.params differ from the config's gnss section: build it with "
                          "GnssSegments(segments, config.gnss), or pass the Segments themselves")
    return segments
