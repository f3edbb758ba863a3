"""Where each keypose's segment (row or headland) comes from: a file, or the trajectory.

A file is ``segments.json`` (:class:`slam_pr.segments.Segments`, polygons) or HORTO-3DLM row
boxes (``row_boxes.json``, :class:`pr_model.row_boxes.RowBoxes`). Polygons are in their own
frame; ``T_frame_map`` (4x4) takes map-frame (odometry) positions into it: identity for polygons
drawn in the map frame, the first ground-truth pose for a simulated sequence's ``world`` frame.
Row boxes apply to map-frame positions as HORTO-3DLM applies them to its ``positions.txt``
(rotated by the boxes' angle, first position at the origin), so they fit boxes made for this map.
Without a file, :class:`slam_pr.mapping.row_segmenter.RowSegmenter` derives rows and headlands
from the trajectory while it is driven.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pr_model.horto import OUTSIDE
from pr_model.row_boxes import RowBoxes
from slam_pr.errors import InputError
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
        inv = np.linalg.inv(self.T_frame_map)
        from slam_pr.segments import Segment

        moved = [
            Segment(s.id, s.name, s.kind, s.polygon @ inv[:2, :2].T + inv[:2, 3],
                    None if s.heading is None else s.heading + float(np.arctan2(inv[1, 0], inv[0, 0])))
            for s in self.segments
        ]
        return Segments(moved, frame="map", meta=self.segments.meta)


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


def load_segments_file(path: str | Path) -> Segments | RowBoxes:
    """``segments.json`` (polygons) or HORTO-3DLM row boxes (``{"angle_deg", "boxes"}``)."""
    data = read_json(path)
    if isinstance(data, dict) and "segments" in data:
        return Segments.from_dict(data, path)
    if isinstance(data, dict) and ("boxes" in data or "rows" in data):
        from pr_model.errors import DatasetError

        try:
            return RowBoxes.from_dict(data)
        except DatasetError as e:
            raise InputError(str(e), file=path) from e
    raise InputError("neither segments.json (a 'segments' list) nor row boxes ('angle_deg' and 'boxes')", file=path)


__all__ = ["OUTSIDE", "FileSegments", "TrajectorySegments", "load_segments_file"]
