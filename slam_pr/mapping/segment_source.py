"""Where each keypose's segment (row or headland) comes from: a file, or the trajectory.

A file is ``segments.json`` (:class:`slam_pr.segments.Segments`, polygons), GeoJSON polygons in
WGS84, or HORTO-3DLM row boxes (``row_boxes.json``, :class:`pr_model.row_boxes.RowBoxes`).
Polygons are in their own frame; ``T_frame_map`` (4x4) takes map-frame (odometry) positions into
it: identity for polygons drawn in the map frame, the first ground-truth pose for a simulated
sequence's ``world`` frame. Polygons in ``enu`` (and GeoJSON) are placed by GNSS instead
(:class:`GnssSegments`): a keypose takes the segment its own fix lies in, so odometry drift does
not move it into the next row; one without a fix (an outage) is placed by a fit of the odometry
onto the fixes so far.
Row boxes apply to map-frame positions as HORTO-3DLM applies them to its ``positions.txt``
(rotated by the boxes' angle, first position at the origin), so they fit boxes made for this map.
Without a file, :class:`slam_pr.mapping.row_segmenter.RowSegmenter` derives rows and headlands
from the trajectory while it is driven.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import Field

from pr_model.horto import OUTSIDE
from pr_model.row_boxes import RowBoxes
from slam_pr.config_io import StrictModel
from slam_pr.errors import InputError
from slam_pr.geometry import fit_yaw_translation, spread
from slam_pr.io.gnss import horizontal_sigma
from slam_pr.mapping.row_segmenter import RowSegmenter, RowSegmenterParams
from slam_pr.segments import Segments, read_json


class FileSegments:
    """Labels from fixed segments: final as soon as a keypose is added."""

    def __init__(self, segments: Segments | RowBoxes, T_frame_map: np.ndarray | None = None) -> None:
        self.segments = segments
        self.T_frame_map = np.eye(4) if T_frame_map is None else np.asarray(T_frame_map, dtype=np.float64)
        self._positions: list[np.ndarray] = []
        self._labels: list[int] = []

    def add(self, pose: np.ndarray) -> None:
        self._positions.append(pose[:3, 3].copy())
        if isinstance(self.segments, RowBoxes):
            self._labels.append(int(self.segments.label(np.array(self._positions))[-1]))
        else:
            xy = (self.T_frame_map[:3, :3] @ pose[:3, 3] + self.T_frame_map[:3, 3])[:2]
            self._labels.append(int(self.segments.label(xy[None])[0]))

    def labels(self) -> np.ndarray:
        return np.array(self._labels, dtype=np.int64)

    def is_settled(self, k: int) -> bool:
        return k < len(self._labels)

    def polygons(self) -> Segments | None:
        """The segments in the map frame, for plots and ``segments.json`` (None for row boxes)."""
        if isinstance(self.segments, RowBoxes):
            return None
        return _moved(self.segments, np.linalg.inv(self.T_frame_map))


def _moved(segments: Segments, T_map_frame: np.ndarray) -> Segments:
    """``segments`` in the map frame: their polygons and headings moved by ``T_map_frame``."""
    from slam_pr.segments import Segment

    yaw = float(np.arctan2(T_map_frame[1, 0], T_map_frame[0, 0]))
    moved = [
        Segment(s.id, s.name, s.kind, s.polygon @ T_map_frame[:2, :2].T + T_map_frame[:2, 3],
                None if s.heading is None else s.heading + yaw)
        for s in segments
    ]
    return Segments(moved, frame="map", meta=segments.meta)


class TrajectorySegments:
    """Labels derived from the trajectory (rows versus headland turns) as it is driven."""

    def __init__(self, params: RowSegmenterParams) -> None:
        self.segmenter = RowSegmenter(params)

    def add(self, pose: np.ndarray) -> None:
        self.segmenter.add(pose)

    def labels(self) -> np.ndarray:
        return self.segmenter.labels()

    def is_settled(self, k: int) -> bool:
        return self.segmenter.is_settled(k)

    def polygons(self) -> Segments | None:
        return self.segmenter.segments()


LeverComponent = Annotated[float, Field(ge=-10.0, le=10.0)]


class GnssParams(StrictModel):
    """The GNSS receiver as mounted and clocked, and how its fixes place keyposes in ``enu`` (or
    GeoJSON) segments (:class:`slam_pr.mapping.segment_source.GnssSegments`). The fixes are also
    the graph's GNSS factors with ``graph.gnss``."""

    time_offset_s: float = Field(
        0.0, ge=-86400.0, le=86400.0,
        description="s the GNSS stamps run ahead of the scans' (a fix stamped t was taken at scan time t minus this); "
                    "slam-pr map estimates it and warns when the fixes fit the odometry clearly better shifted",
    )
    lever_arm_m: tuple[LeverComponent, LeverComponent, LeverComponent] = Field(
        (0.0, 0.0, 0.0), description="GNSS antenna position in the LiDAR frame, m, each within +-10"
    )
    max_fix_gap_s: float = Field(0.1, gt=0.0, le=10.0, description="a fix within this of a keypose's stamp is its fix, s")
    placement_max_sigma_m: float = Field(
        0.25, gt=0.0, le=100.0,
        description="a fix with a larger horizontal sigma (standalone, RTK float) does not place its keypose alone, "
                    "only through the fit of the fixes around it, m",
    )
    placement_window_m: float = Field(
        30.0, gt=0.0, le=10000.0, description="path either side of a keypose whose fixes fit its placement, m"
    )
    placement_min_spread_m: float = Field(
        10.0, gt=0.0, le=10000.0, description="the fixes of a fit spread at least this (else more are taken), m"
    )
    placement_max_reach_m: float = Field(
        100.0, gt=0.0, le=100000.0,
        description="a keypose farther than this along the path from every fix (a long outage, after the last fix) "
                    "is placed in no segment rather than by a fit drift has outgrown, m",
    )


class GnssSegments:
    """Labels from polygons in an ENU frame, placed by the GNSS fixes in that frame.

    A keypose with a fix (:meth:`add_fix`) takes the label of the fix's position (less the
    antenna's lever arm, turned by the nearest fit, when there is one). One without (an outage)
    takes that of its odometry position moved into ENU by a yaw-plus-translation fit of the
    antenna's odometry positions at the keyposes with fixes nearest to it along the path (within
    ``placement_window_m``, more until they spread ``placement_min_spread_m``), so the fit
    follows the odometry's drift. It is settled when a later keypose has its fix (fixes come in
    time order), or at the end; with too few fixes to fit, or none within
    ``placement_max_reach_m`` of path, it is ``OUTSIDE``. A fix less precise than
    ``placement_max_sigma_m`` only enters the fits. ``params``: the map config's ``gnss``
    section (:class:`LoopClosure` requires them to be the same)."""

    def __init__(self, segments: Segments, params: GnssParams | None = None) -> None:
        self.segments = segments
        self.params = params if params is not None else GnssParams()
        self._lever = np.array(self.params.lever_arm_m, dtype=np.float64)
        self._positions: list[np.ndarray] = []  # LiDAR, map frame
        self._levers: list[np.ndarray] = []  # the lever arm turned into the map frame, xy
        self._path: list[float] = []  # odometry path length at each keypose
        self._fixes: dict[int, np.ndarray] = {}  # keypose -> ENU xy of its fix
        self._by_fix: set[int] = set()  # keyposes whose fix is precise enough to place them alone
        self._settled: dict[int, int] = {}
        self._arrays: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # path, fix, antenna at each fix

    def add(self, pose: np.ndarray) -> None:
        self._arrays = None
        step = np.linalg.norm(pose[:3, 3] - self._positions[-1]) if self._positions else 0.0
        self._path.append((self._path[-1] if self._path else 0.0) + float(step))
        self._positions.append(pose[:3, 3].copy())
        self._levers.append((pose[:3, :3] @ self._lever)[:2])

    def add_fix(self, k: int, enu: np.ndarray, covariance: np.ndarray | None = None) -> None:
        """Keypose ``k``'s GNSS fix, ``enu`` (3,) in the polygons' frame, with its 3x3 ENU
        covariance (m^2; None: unknown, taken as precise). A fix whose horizontal standard
        deviation exceeds ``placement_max_sigma_m`` (standalone GNSS, an RTK float episode)
        enters the fits only, and its keypose is placed by one, which averages the noise of many
        fixes."""
        if k not in self._fixes:
            self._arrays = None
            self._fixes[k] = np.asarray(enu, dtype=np.float64)[:2].copy()
            horizontal = horizontal_sigma(covariance)
            if horizontal is None or horizontal <= self.params.placement_max_sigma_m:
                self._by_fix.add(k)
                if not self._lever[:2].any():  # the fix is the keypose's own position
                    self._settled[k] = int(self.segments.label(self._fixes[k][None])[0])

    def fit(self, k: int | None = None) -> np.ndarray | None:
        """T_frame_map (4x4) from the fixes nearest keypose ``k`` along the path (all fixes for
        None), or None where they are fewer than 3, spread less than ``placement_min_spread_m``
        or the nearest lies more than ``placement_max_reach_m`` of path away."""
        p = self.params
        if self._arrays is None:  # cached until the next keypose or fix
            keys = np.array(sorted(self._fixes), dtype=np.int64)
            antenna = [self._positions[j][:2] + self._levers[j] for j in keys]
            self._arrays = (np.array(self._path)[keys], np.array([self._fixes[j] for j in keys]).reshape(-1, 2),
                            np.array(antenna).reshape(-1, 2))
        along_path, dst, src = self._arrays
        if len(dst) < 3:
            return None
        if k is None:
            return self._rigid(dst, src)
        # Fixes in path order (the path grows with k): those within the window of k are one slice.
        at = self._path[k]
        if np.abs(along_path - at).min() > p.placement_max_reach_m:
            return None
        lo = np.searchsorted(along_path, at - p.placement_window_m, "left")
        hi = np.searchsorted(along_path, at + p.placement_window_m, "right")
        order = lo + np.argsort(np.abs(along_path[lo:hi] - at), kind="stable")
        if len(order) < 3 or spread(dst[order]) < p.placement_min_spread_m:  # too few near: widen to enough
            order = np.argsort(np.abs(along_path - at), kind="stable")
            reached = np.maximum.accumulate(np.linalg.norm(dst[order] - dst[order[0]], axis=1))
            enough = np.flatnonzero(reached >= p.placement_min_spread_m)
            order = order[:max(3, int(enough[0]) + 1 if len(enough) else len(order))]
        return self._rigid(dst[order], src[order])

    def _rigid(self, dst: np.ndarray, src: np.ndarray) -> np.ndarray | None:
        """The yaw-plus-translation fit of antenna positions ``src`` onto their fixes ``dst``
        ((M, 2) each), or None where the fixes spread less than ``placement_min_spread_m``."""
        if spread(dst) < self.params.placement_min_spread_m:
            return None
        T = np.eye(4)
        T[:2, :2], T[:2, 3] = fit_yaw_translation(src, dst)
        return T

    def _place(self, ks: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Labels of keyposes ``ks`` (OUTSIDE where there is none) and whether each is final: by
        its fix where it has a precise one, else by the fit nearest it; the polygon test done
        once for all."""
        labels = np.full(len(ks), OUTSIDE, dtype=np.int64)
        final = np.zeros(len(ks), dtype=bool)
        fits = [self.fit(k) for k in ks]
        xy, at = [], []
        for i, (k, T) in enumerate(zip(ks, fits)):
            if k in self._by_fix:  # the antenna's fix, less the lever arm turned by the fit (none yet: the fix)
                xy.append(self._fixes[k] - (0.0 if T is None else T[:2, :2] @ self._levers[k]))
            elif T is not None:
                xy.append(T[:2, :2] @ self._positions[k][:2] + T[:2, 3])
            else:
                continue
            at.append(i)
            final[i] = T is not None
        if at:
            labels[at] = self.segments.label(np.array(xy))
        return labels, final

    def labels(self) -> np.ndarray:
        labels = np.array([self._settled.get(k, OUTSIDE) for k in range(len(self._positions))], dtype=np.int64)
        rest = [k for k in range(len(self._positions)) if k not in self._settled]
        if rest:
            labels[rest] = self._place(rest)[0]
        return labels

    def is_settled(self, k: int) -> bool:
        """Whether keypose ``k``'s label is final: no precise fix of its own will come and a fit
        places it (or places its fix's lever arm)."""
        if k not in self._settled and self._fixes and max(self._fixes) >= k:
            label, final = self._place([k])
            if final[0]:
                self._settled[k] = int(label[0])
        return k in self._settled

    @property
    def keyposes_with_a_fix(self) -> int:
        """Keyposes that got a fix within ``max_fix_gap_s`` (precise or not)."""
        return len(self._fixes)

    def placement_counts(self) -> dict[str, int]:
        """Keyposes placed by their own fix, by a fit, by neither (so in no segment), and those
        outside every segment (placed or not)."""
        rest = [k for k in range(len(self._positions)) if k not in self._by_fix]
        fitted = sum(self.fit(k) is not None for k in rest)
        return {"keyposes_placed_by_fix": len(self._by_fix), "keyposes_placed_by_fit": fitted,
                "keyposes_unplaced": len(rest) - fitted,
                "keyposes_outside": int(np.count_nonzero(self.labels() == OUTSIDE))}

    def polygons(self) -> Segments | None:
        """The polygons in the map frame by a fit of all fixes, for plots and ``segments.json``."""
        T = self.fit()
        return None if T is None else _moved(self.segments, np.linalg.inv(T))


def load_segments_file(path: str | Path) -> Segments | RowBoxes:
    """``segments.json`` (polygons), GeoJSON polygons (a ``FeatureCollection``) or HORTO-3DLM
    row boxes (``{"angle_deg", "boxes"}``)."""
    data = read_json(path)
    if isinstance(data, dict) and data.get("type") == "FeatureCollection":
        return Segments.from_geojson(data, path)
    if isinstance(data, dict) and "segments" in data:
        return Segments.from_dict(data, path)
    if isinstance(data, dict) and ("boxes" in data or "rows" in data):
        from pr_model.errors import DatasetError

        try:
            return RowBoxes.from_dict(data)
        except DatasetError as e:
            raise InputError(str(e), file=path) from e
    raise InputError("neither segments.json (a 'segments' list), GeoJSON (a FeatureCollection) nor row boxes "
                     "('angle_deg' and 'boxes')", file=path)


__all__ = ["OUTSIDE", "FileSegments", "GnssSegments", "TrajectorySegments", "load_segments_file"]
