"""Stage 1: KISS-ICP LiDAR odometry on streamed scans, deskewed with their per-point times.

KISS-ICP registers each scan to a local voxel map and returns the sensor pose in the odometry
("map") frame, whose origin is the first scan. Its deskewing maps every point to the end of the
sweep (normalised time 1), so its pose is the sensor pose at the sweep's last point. A scan's
``header.stamp`` may instead be the start of the sweep (Ouster) or its end (Velodyne); the
pose reported here is moved to the stamp with the constant-velocity motion of that scan, so
``odometry.tum`` holds the pose at ``header.stamp`` whatever the driver's convention.

Motion model. KISS-ICP predicts each scan's pose, and deskews its sweep, with the motion of the
last scan alone. That motion carries the last registration's error, which the next deskew and
guess feed back: measured on the simulated sequences, the poses oscillate scan to scan by a few
centimetres along the row and about 0.15-0.25 degrees in heading, and where a bulb turn reverses
its yaw rate (30 deg/s to -30 deg/s within half a second) the heading rings by up to 2.4 degrees
for a second. Here the motion is the average over the last ``velocity_window`` (5) registered
scans, and a sweep whose registered motion turns more than ``redeskew_deg`` (1 degree) away from
that average (a turn starting, ending or reversing) is deskewed again with its registered motion
and registered again from its result, and the average restarts. Not in the first
``velocity_window`` scans after a gap, though: there the registered motion also carries the
bridge's own error, and re-deskewing with it set the odometry swinging by 6-10 degrees a scan
after a 2 s gap (the bench's orchard with gaps). With the average, the bridged odometry of that
sequence holds: ATE 0.027 m, against 1.08 m with the last scan's motion. On the bench sequences
of 2026-12-18 (VLP-32 orchard and greenhouse, full size; small VLP-32 polytunnel, OS-64
greenhouse and OS-16 orchard) this lowers the odometry's ATE by 16-26 % (orchard 0.034 -> 0.026
m, greenhouse 0.036 -> 0.027 m) and its scan-to-scan heading error by 20-43 %. 2-5 % of the
scans are registered twice; the time is the same within the noise.

Roll and pitch (``tilt_window``) are not averaged that way. The robot rocks over the ground
at 0.4-1.6 Hz (periods of 0.6-2.5 s), and a 0.5 s average flattens the rocking: the
odometry's pitch then lagged the robot's, its error correlating at -0.41 with the true pitch
rate (the suite's orchard). Roll and pitch take the last scan's motion instead (``tilt_window``
1); yaw and translation keep the average. Measured on 2026-12-24 on the first 400-700 scans of
five simulated sequences, odometry ATE before -> after: orchard VLP-32 0.0232 -> 0.0205 m and
0.0335 -> 0.0301 m (two seeds), orchard OS-16 0.0270 -> 0.0229 m, polytunnel VLP-32 0.0285 ->
0.0284 m, greenhouse OS-64 0.0206 -> 0.0204 m (a flat floor: nothing rocks there). The
orchard's scan-to-scan pitch error halved (0.112 -> 0.059 deg). On the side-by-side suite's
whole sequences (2 rows of 30 m, 2 laps): orchard VLP-32 0.0252 -> 0.0238 m (the pitch error's
correlation with the pitch rate -0.41 -> -0.07), polytunnel VLP-32 0.0327 -> 0.0320 m,
greenhouse OS-64 0.0238 -> 0.023 m.

Mixed pixels (``mixed_pixels``, see ``mixed_pixels.py``): returns isolated in range from their
neighbours on the scan line, such as the blends of a leaf's edge with what lies behind it, are
left out of registration and of KISS-ICP's local map. The deskewed frame returned keeps them, for
the descriptors and ``map.ply``; ``Registration.registered`` says which of its points were
registered, and only those go into the clouds loops are verified on (``submaps.py``).

Ground rings (``ground_thinning``, see ``ground.py``): the rings a spinning sensor draws on the
ground move with it, and point-to-point ICP on them pulls each sweep back towards the poses
already in the map. For a sparse sensor (``auto``: the first sweep registered has fewer than
``SPARSE_SCAN_POINTS`` returns within range) registration keeps one ground return per
``ground_cell`` (4.5 m) square; a dense one keeps its ground, which holds its height. Where the
ground is thinned (``ground_height: auto``), each sweep is then levelled on the ground heights
mapped so far with all its ground returns: its height, roll and pitch (``ground_height.py``).

Local map (``local_map_scans``). KISS-ICP keeps a point in its local map for as long as it is
within ``max_range`` of the sensor, and adds none to a voxel that holds ``max_points_per_voxel``
already. On an orchard most of the site is within range, so when a row is driven again the map
still holds the first visit's points, placed with the odometry's drift at that time, and the new
points cannot replace them; where that drift is tens of centimetres the revisit registers to two
inconsistent maps at once. Here the map holds only the points of the last ``local_map_scans``
scans (1000: 100 s at 10 Hz); it is rebuilt from them every quarter of that many scans
(``LOCAL_MAP_REBUILDS``), so it holds 1.0-1.25 times as many. On the two laps of the default
orchard with 60 % mixed pixels (``mixed_pixels`` on) KISS-ICP's map broke the odometry in the
bulb turn that starts the second lap (eight jumps of 0.3-0.5 m, ATE 2.04 m); with the last 1000
scans it holds (no jump, ATE 0.030 m). A short memory forgets what anchors a revisit where the
odometry hardly drifts. Odometry ATE on the bench bags (2026-12-22) for ``local_map_scans`` 0
(KISS-ICP's map) / 300 / 1000: clean orchard 0.026 / 0.035 / 0.024 m, greenhouse 0.027 / 0.038
/ 0.027 m, foliage orchard 2.04 / 0.062 / 0.030 m. The points are kept as float32 (a VLP-32
scan adds about 6200: 1000 scans take 75 MB); a rebuild re-adds them all (0.8 ms a scan's
points), about 4 ms a scan on average.

``PLAIN_KISS_ICP`` (``velocity_window=1``, ``redeskew_deg=0``, ``mixed_pixels=False``,
``local_map_scans=0``, ``ground_thinning="off"``, ``ground_height="off"``) gives KISS-ICP's
``register_frame`` exactly (tested).

Gaps (``periods`` > 1: scans missing before this one, see ``scan_clock.py``): KISS-ICP would
start ICP from the motion of one scan period, a metre or more behind the robot after a second's
gap, and in a row of trunks a metre apart ICP then settles on the wrong trunk. With
``bridge_gaps`` ICP starts from the last scan's motion repeated over the gap (constant
velocity), and after longer gaps also from that guess turned about z
(``GAP_YAW_HYPOTHESES_DEG``); the adaptive threshold is not fed this one extrapolated
deviation, and the motion kept for the next prediction and for deskewing is the gap's motion
per period. Measured on the default orchard
(one lap, 173 m, 2026-12-13), ATE after SE(3) alignment: with a 1 s gap every 15 s, 6.4 m
without bridging and 0.033 m with it, as with no gap; with 2 s gaps, 12.1 m and 0.38 m (the
robot's rocking, a few deg/s, extrapolated over 2 s still leaves an occasional bridge a trunk,
1 m, off). The pose graph gives the odometry across a gap a looser factor, and loops correct it.

Defaults: a 50 m range (returns beyond it are sparse canopy edges seen through several rows)
and KISS-ICP's 1 m map voxel. A 0.5 m voxel resolves trunks better but costs 4x the time
(200 ms against 45 ms a VLP-32 scan on 2 cores), more than mapping can spend.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import numpy as np
import small_gicp
from pydantic import Field, model_validator

from slam_pr.config_io import StrictModel
from slam_pr.geometry import invert, rotation_angle_deg, transform_points, turn_z
from slam_pr.mapping.ground import GROUND_BAND, ground_returns, thinned_ground
from slam_pr.mapping.ground_height import GroundHeights
from slam_pr.mapping.mixed_pixels import mixed_pixels
from slam_pr.scan import SPARSE_SCAN_POINTS

MIN_POINTS = 100  # fewer valid points than this and a scan is not registered (pose predicted)
# After a gap of at least GAP_HYPOTHESES_FROM periods, ICP also starts from the bridged guess
# turned by these angles about the sensor's z: a robot entering a headland turn during a 1 s gap
# turns 15-20 deg more than constant velocity predicts. The start whose result has the most scan
# points near the local map wins; a turned start must beat the bridged guess by the margin. A
# scan or two missing (a few degrees of turn at most) is bridged from the guess alone, so
# scattered single drops do not cost seven registrations each.
GAP_YAW_HYPOTHESES_DEG = (0.0, 10.0, -10.0, 20.0, -20.0, 30.0, -30.0)
GAP_HYPOTHESIS_MARGIN = 0.02
GAP_HYPOTHESES_FROM = 4.0


class Registration(NamedTuple):
    """One sweep registered (:meth:`Odometry.register`)."""

    pose: np.ndarray  # (4, 4) sensor pose at ``header.stamp`` in the odometry frame
    deskewed: np.ndarray  # (M, 4) x y z intensity of the points within range, sensor frame of ``pose``
    registered: np.ndarray  # (M,) bool: which of them were registered (not mixed pixels)


LOCAL_MAP_REBUILDS = 4  # rebuilds of the local map per ``local_map_scans`` scans (see the module docstring)

# KISS-ICP's own motion model (the last scan's motion, no re-deskewing) and every return
# registered: ``register_frame``, pose for pose. ``OdometryParams(**PLAIN_KISS_ICP)`` is plain
# KISS-ICP with slam-pr's other settings.
PLAIN_KISS_ICP = {"velocity_window": 1, "redeskew_deg": 0.0, "mixed_pixels": False, "local_map_scans": 0,
                  "ground_thinning": "off", "ground_height": "off"}


class OdometryParams(StrictModel):
    max_range: float = Field(50.0, gt=1.0, le=500.0, description="m; farther points are dropped")
    min_range: float = Field(1.0, ge=0.0, le=20.0, description="m; nearer points (the robot itself) are dropped")
    voxel_size: float = Field(1.0, gt=0.01, le=5.0, description="m, KISS-ICP local map voxel")
    max_points_per_voxel: int = Field(20, ge=1, le=200)
    deskew: bool = Field(True, description="motion-compensate each sweep with its per-point times")
    initial_threshold: float = Field(2.0, gt=0.0, le=20.0, description="m, KISS-ICP adaptive threshold before motion")
    min_motion: float = Field(0.1, ge=0.0, le=5.0, description="m, KISS-ICP: smaller motions do not update the threshold")
    max_iterations: int = Field(500, ge=1, le=5000, description="ICP iterations per scan")
    num_threads: int = Field(0, ge=0, le=256, description="KISS-ICP threads; 0 = all cores")
    bridge_gaps: bool = Field(True, description="after missing scans, predict with the motion over the whole gap")
    velocity_window: int = Field(
        5, ge=1, le=20,
        description="scans over which the motion for prediction and deskewing is averaged (roll and pitch: tilt_window)",
    )
    tilt_window: int = Field(
        1, ge=1, le=20,
        description="scans over which the roll and pitch rates are averaged instead (the robot rocks faster than "
                    "velocity_window follows); at velocity_window or more, the same average as the rest",
    )
    redeskew_deg: float = Field(
        1.0, ge=0.0, le=90.0,
        description="deg; a sweep whose registered motion turns this far from the predicted one is deskewed with "
                    "the registered motion and registered again (0 = never)",
    )
    mixed_pixels: bool = Field(
        False, description="leave returns isolated in range from their scan-line neighbours (mixed pixels at leaf "
                          "edges) out of registration, the local map and the verification clouds; descriptors "
                          "keep them",
    )
    local_map_scans: int = Field(
        1000, ge=0, le=100_000,
        description="the local map forgets points added more than this many scans ago (rebuilt every quarter of "
                    "it); 0 = KISS-ICP's map, which keeps every point within range",
    )
    ground_thinning: Literal["auto", "on", "off"] = Field(
        "auto", description="registration keeps one ground return per ground_cell square (the rings a sensor draws on "
                            "the ground pull ICP back, see ground.py); auto = on for a sparse sensor, whose first "
                            "sweep has fewer than 30 000 returns within range",
    )
    ground_cell: float = Field(4.5, gt=0.0, le=50.0, description="m; the square of ground thinning")
    ground_height: Literal["auto", "on", "off"] = Field(
        "auto", description="after ICP, level each sweep (height, roll, pitch) on the ground heights mapped so far, "
                            "with all its ground returns (ground_height.py); auto = on where the ground is thinned",
    )
    ground_height_cell: float = Field(1.0, gt=0.0, le=10.0, description="m; the cell of the ground height map")
    mixed_pixel_gap: float = Field(0.03, gt=0.0, le=1.0, description="fraction of its range a neighbour must differ by")
    mixed_pixel_min_gap: float = Field(0.1, gt=0.0, le=5.0, description="m; the least range difference that counts")

    def apply_to_kiss(self, preprocessing, mapping, adaptive_threshold, registration) -> None:
        """Set the sections of a KISS-ICP config (``data`` is its preprocessing; KISS-SLAM's
        ``odometry.preprocessing``) to these settings."""
        preprocessing.max_range, preprocessing.min_range = self.max_range, self.min_range
        preprocessing.deskew = self.deskew
        mapping.voxel_size, mapping.max_points_per_voxel = self.voxel_size, self.max_points_per_voxel
        adaptive_threshold.initial_threshold = self.initial_threshold
        adaptive_threshold.min_motion_th = self.min_motion
        registration.max_num_iterations, registration.max_num_threads = self.max_iterations, self.num_threads

    @model_validator(mode="after")
    def _range_is_an_interval(self) -> "OdometryParams":
        if self.min_range >= self.max_range:
            raise ValueError(f"min_range ({self.min_range} m) must be below max_range ({self.max_range} m)")
        return self


class Odometry:
    """KISS-ICP with slam-pr's settings. ``register`` returns the pose at the scan's stamp and
    the deskewed points in the sensor frame at that pose."""

    def __init__(self, params: OdometryParams = OdometryParams()) -> None:
        from kiss_icp.config import load_config
        from kiss_icp.kiss_icp import KissICP
        from kiss_icp.pybind import kiss_icp_pybind

        cfg = load_config(None)
        params.apply_to_kiss(cfg.data, cfg.mapping, cfg.adaptive_threshold, cfg.registration)
        self.params = params
        self._kiss = KissICP(cfg)
        # KISS-ICP's deskewing with a range filter that keeps every point, so that the deskewed
        # points stay paired with the scan's (for the mixed-pixel mask and the intensities); its
        # own filter is applied after it, as KISS-ICP does (``_in_range``).
        self._deskewer = kiss_icp_pybind._Preprocessor(np.inf, -np.inf, params.deskew, params.num_threads)
        self._vector = kiss_icp_pybind._Vector3dVector
        self.unregistered = 0  # scans with too few points, given the predicted pose
        self.bridged = 0  # scans registered from a guess bridging a gap
        self.redeskewed = 0  # scans deskewed again with their registered motion
        self.returns = 0  # returns within range, over all scans
        self.mixed_returns = 0  # of those, left out of registration as mixed pixels
        # Whether registration thins the ground (see ground.py); with "auto", decided by the first sweep registered.
        self.ground_thinned: bool | None = None if params.ground_thinning == "auto" else params.ground_thinning == "on"
        self._map_parts: list[np.ndarray] = []  # points the last scans added to the local map, odometry frame, float32
        self._map_age = 0  # scans since the local map was last rebuilt from them
        self._recent: list[np.ndarray] = [np.eye(4)]  # end-of-sweep poses of the last scans, no gap between them
        self._since_gap = 0  # scans registered since the last gap or unregistered scan (or the start)
        # The ground height map (ground_height.py), made once the first sweep decides ground_thinned under "auto".
        self.heights: GroundHeights | None = None

    def register(
        self, points: np.ndarray, times: np.ndarray | None, intensity: np.ndarray | None = None, periods: float = 1.0
    ) -> Registration:
        """Register one sweep.

        Args:
            points: (N, 3) float64 in the sensor frame, as measured (not deskewed), finite.
            times: (N,) seconds relative to ``header.stamp`` (any sign), or None without deskew.
            intensity: (N,) or None (then 0).
            periods: scan periods since the previous sweep (1 unless scans are missing).

        Returns:
            The pose at ``header.stamp``, the deskewed points within range (float64) and which of
            them were registered (:class:`Registration`).
        """
        kiss = self._kiss
        valid = self._in_range(points)
        points = np.ascontiguousarray(points[valid], dtype=np.float64)
        values = np.zeros(len(points)) if intensity is None else np.asarray(intensity, np.float64)[valid]
        stamp_s, norm = sweep_times(None if times is None or not self.params.deskew else np.asarray(times)[valid])
        norm = np.zeros(0) if norm is None else norm  # KISS-ICP: empty times = no deskew
        gap = periods > 1.0 and self.params.bridge_gaps
        if len(points) < MIN_POINTS:
            self.unregistered += 1
            self._recent, self._since_gap = [], 0
            kiss.last_pose = kiss.last_pose @ (_se3_power(kiss.last_delta, periods) if gap else kiss.last_delta)
            return Registration(self._at_stamp(kiss.last_pose, kiss.last_delta, stamp_s), np.zeros((0, 4)),
                                np.zeros(0, dtype=bool))
        if self.ground_thinned is None:
            self.ground_thinned = len(points) < SPARSE_SCAN_POINTS
        mode = self.params.ground_height
        if self.heights is None and (mode == "on" or (mode == "auto" and self.ground_thinned)):
            self.heights = GroundHeights(self.params.ground_height_cell, self.params.max_range)
        keep = np.ones(len(points), dtype=bool)
        if self.params.mixed_pixels:
            keep = ~mixed_pixels(points, self.params.mixed_pixel_gap, self.params.mixed_pixel_min_gap)
            self.mixed_returns += len(points) - int(np.count_nonzero(keep))
        self.returns += len(points)
        if gap:
            frame, within = self._register_across_gap(points, norm, periods, keep)
            self._recent, self._since_gap = [kiss.last_pose], 0
        else:
            frame, within = self._register(points, norm, keep)
        frame, values, registered = frame[within], values[within], keep[within]
        shift = stamp_shift(kiss.last_delta, stamp_s)
        pose = kiss.last_pose @ shift
        if stamp_s < 1.0:  # ``frame`` is in the sensor frame at the sweep's end; move it to the stamp
            back = invert(shift)
            frame = frame @ back[:3, :3].T + back[:3, 3]
        return Registration(pose, np.column_stack([frame, values]), registered)

    def _in_range(self, points: np.ndarray) -> np.ndarray:
        """Which points KISS-ICP's range filter keeps (strictly between min and max range)."""
        r = np.linalg.norm(points, axis=1)
        return (r < self.params.max_range) & (r > self.params.min_range)

    def _deskew(self, points: np.ndarray, norm: np.ndarray, delta: np.ndarray, keep: np.ndarray):
        """KISS-ICP's preprocessing (deskew with ``delta``, then its range filter) of every point:
        (the deskewed points in order, which of them are within range after deskewing), and
        KISS-ICP's voxelised source and map points of those that ``keep`` selects as well."""
        frame = np.asarray(self._deskewer._preprocess(self._vector(points), norm, delta))
        within = self._in_range(frame)
        source, downsampled = self._kiss.voxelize(frame[within & keep])
        if self.ground_thinned:
            source = np.asarray(source)
            source = np.ascontiguousarray(source[thinned_ground(source, self.params.ground_cell, GROUND_BAND)])
        return frame, within, source, downsampled

    def _register(self, points: np.ndarray, norm: np.ndarray, keep: np.ndarray):
        """KISS-ICP's ``register_frame`` of the points ``keep`` selects, and once more when the
        sweep's motion was mispredicted (see the module docstring); returns the deskewed frame of
        every point, and which of them are within range (:meth:`_deskew`)."""
        kiss = self._kiss
        guess = kiss.last_pose @ kiss.last_delta
        frame, within, source, downsampled = self._deskew(points, norm, kiss.last_delta, keep)
        sigma = kiss.adaptive_threshold.get_threshold()
        pose = self._align(source, guess, sigma)
        w = self.params.velocity_window
        # Not in the first w scans after a gap: the motion there carries the bridge's own error.
        if self._since_gap >= w and len(norm) and self.params.redeskew_deg > 0.0:
            delta = invert(kiss.last_pose) @ pose
            if rotation_angle_deg(kiss.last_delta[:3, :3].T @ delta[:3, :3]) > self.params.redeskew_deg:
                frame, within, source, downsampled = self._deskew(points, norm, delta, keep)
                pose = self._align(source, pose, sigma)
                self.redeskewed += 1
                self._recent = [kiss.last_pose]  # the motion changed: average it afresh
        pose = self._level(downsampled, pose)
        kiss.adaptive_threshold.update_model_deviation(invert(guess) @ pose)
        self._update_map(downsampled, pose)
        self._recent.append(pose)
        del self._recent[:-(w + 1)]
        if w > 1 and len(self._recent) == w + 1:
            delta = _se3_power(invert(self._recent[0]) @ pose, 1.0 / w)
            t = self.params.tilt_window
            if t < w:
                delta = _with_tilt(delta, _se3_power(invert(self._recent[-1 - t]) @ pose, 1.0 / t))
            kiss.last_delta = delta
        else:
            kiss.last_delta = invert(kiss.last_pose) @ pose
        kiss.last_pose = pose
        self._since_gap += 1
        return frame, within

    def _level(self, points: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """``pose`` corrected in height, roll and pitch by the ground returns among ``points``
        (the sweep's voxelised points, sensor frame), which then join the height map
        (``ground_height.py``); ``pose`` itself without ``ground_height``."""
        if self.heights is None:
            return pose
        points = np.asarray(points)
        ground = points[ground_returns(points, self.params.ground_cell, GROUND_BAND)[0]]
        pose = self.heights.correction(transform_points(pose, ground), pose[:3, 3]) @ pose
        self.heights.add(transform_points(pose, ground), pose[:3, 3])
        return pose

    def _update_map(self, points: np.ndarray, pose: np.ndarray) -> None:
        """KISS-ICP's local map update with a scan's voxelised points (sensor frame), forgetting
        those of more than ``local_map_scans`` scans ago (see the module docstring)."""
        local_map, n = self._kiss.local_map, self.params.local_map_scans
        if not n:
            local_map.update(points, pose)
            return
        world = transform_points(pose, np.asarray(points))
        local_map.add_points(world)  # as ``update`` does, which would transform them again
        local_map.remove_far_away_points(pose[:3, 3])
        self._map_parts.append(world.astype(np.float32))
        del self._map_parts[:-n]
        self._map_age += 1
        if self._map_age >= max(1, n // LOCAL_MAP_REBUILDS):
            local_map.clear()
            local_map.add_points(np.concatenate(self._map_parts).astype(np.float64))
            local_map.remove_far_away_points(pose[:3, 3])
            self._map_age = 0

    def _align(self, source: np.ndarray, start: np.ndarray, sigma: float) -> np.ndarray:
        """KISS-ICP's ICP of ``source`` to its local map from ``start``, with its adaptive threshold."""
        kiss = self._kiss
        return kiss.registration.align_points_to_map(
            points=source, voxel_map=kiss.local_map, initial_guess=start, max_correspondance_distance=3 * sigma,
            kernel=sigma,
        )

    def _register_across_gap(self, points: np.ndarray, norm: np.ndarray, periods: float, keep: np.ndarray):
        """KISS-ICP's ``register_frame`` with the guess and the motion model of a gap (see the
        module docstring) of the points ``keep`` selects; returns as :meth:`_register` does."""
        kiss = self._kiss
        frame, within, source, downsampled = self._deskew(points, norm, kiss.last_delta, keep)
        sigma = kiss.adaptive_threshold.get_threshold()
        guess = kiss.last_pose @ _se3_power(kiss.last_delta, periods)
        yaws = GAP_YAW_HYPOTHESES_DEG if periods >= GAP_HYPOTHESES_FROM else (0.0,)
        tree = small_gicp.KdTree(np.asarray(kiss.local_map.point_cloud()), 1) if len(yaws) > 1 else None
        best, pose = -1.0, guess
        for yaw in yaws:
            turned = guess @ turn_z(np.radians(yaw))
            found = self._align(source, turned, sigma)
            if tree is None:
                pose = found
                break
            _, sq = tree.batch_nearest_neighbor_search(source @ found[:3, :3].T + found[:3, 3], 1)
            score = float(np.mean(np.asarray(sq) < (0.5 * self.params.voxel_size) ** 2))
            if score > best + (GAP_HYPOTHESIS_MARGIN if yaw else 0.0):
                best, pose = score, found
        pose = self._level(downsampled, pose)
        self._update_map(downsampled, pose)
        kiss.last_delta = _se3_power(invert(kiss.last_pose) @ pose, 1.0 / periods)
        kiss.last_pose = pose
        self.bridged += 1
        return frame, within

    def mixed_pixel_pct(self) -> float:
        """Of all returns within range so far, the percentage left out as mixed pixels."""
        return round(100.0 * self.mixed_returns / max(self.returns, 1), 2)

    @staticmethod
    def _at_stamp(pose_end: np.ndarray, delta: np.ndarray, stamp_s: float) -> np.ndarray:
        """The pose at normalised time ``stamp_s`` of a sweep ending at ``pose_end`` that moved by
        ``delta`` over the whole sweep (constant velocity: the fraction 1 - s of it is undone)."""
        return pose_end @ stamp_shift(delta, stamp_s)


def sweep_times(times: np.ndarray | None) -> tuple[float, np.ndarray | None]:
    """Where ``header.stamp`` (time 0) lies in a sweep, as a fraction (1 = its last point), and the
    per-point times normalised to [0, 1] as KISS-ICP's deskewing expects; ``(1.0, None)`` without
    usable times (none, or all equal)."""
    if times is None or len(times) == 0:
        return 1.0, None
    t = np.asarray(times, dtype=np.float64)
    t0, t1 = float(t.min()), float(t.max())
    if t1 <= t0:
        return 1.0, None
    return float(np.clip(-t0 / (t1 - t0), 0.0, 1.0)), (t - t0) / (t1 - t0)


def stamp_shift(delta: np.ndarray, stamp_s: float) -> np.ndarray:
    """The sensor pose at normalised time ``stamp_s`` in the frame of the sweep's end, for a sweep
    that moved by ``delta`` (constant velocity: the fraction ``1 - stamp_s`` of it is undone)."""
    if stamp_s >= 1.0:
        return np.eye(4)
    return _se3_power(invert(delta), 1.0 - stamp_s)


def _with_tilt(motion: np.ndarray, tilt: np.ndarray) -> np.ndarray:
    """``motion`` with the roll and pitch of ``tilt``: rotation vectors in the sensor frame (x
    forward, z up), the x and y parts of ``tilt``'s, the z part of ``motion``'s."""
    import gtsam

    rv = gtsam.Rot3.Logmap(gtsam.Rot3(motion[:3, :3]))
    rv[:2] = gtsam.Rot3.Logmap(gtsam.Rot3(tilt[:3, :3]))[:2]
    out = motion.copy()
    out[:3, :3] = gtsam.Rot3.Expmap(rv).matrix()
    return out


def _se3_power(t: np.ndarray, s: float) -> np.ndarray:
    """``t`` raised to the real power ``s`` (screw interpolation from the identity)."""
    import gtsam

    p = gtsam.Pose3(t)
    return gtsam.Pose3.Expmap(s * gtsam.Pose3.Logmap(p)).matrix()
