"""HORTO-3DLM's row-segment boxes: which segment (row) each position of a sequence lies in.

The dataset labels scans (``point_row_labels.pkl``, see :mod:`pr_model.horto`) with axis-aligned
boxes drawn in a per-sequence row frame; :class:`RowBoxes` holds one sequence's boxes and its
frame angle and turns positions into those labels.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from pr_model.errors import DatasetError
from pr_model.horto import OUTSIDE


@dataclass
class RowBoxes:
    """Segments in HORTO-3DLM's row-segment form: axis-aligned boxes in a per-sequence row frame.

    The row frame of a trajectory (x, y in metres, any fixed frame: UTM, ENU, odometry) is made,
    as the dataset does, by (1) rotating every position by ``angle_deg`` (counter-clockwise
    positive) about the trajectory's 2-D centroid, then (2) translating so the rotated first
    position is the origin. The two steps together equal ``R(angle) @ (p - p_first)``: the
    centroid drops out. Boxes ``[xmin, xmax, ymin, ymax]`` are in metres in that frame and are
    half-open (``xmin <= x < xmax``, ``ymin <= y < ymax``). Each box gives its id (``ids[k]``, by
    default its index ``k``) to the positions inside it, later boxes overwriting earlier ones;
    positions in no box get -1.

    The published ``positions.txt`` files are already in their row frame, so label them with
    :meth:`label_in_frame` (or with ``angle_deg=0``, which is the same for a path starting at 0).
    """

    angle_deg: float
    boxes: np.ndarray
    ids: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.angle_deg = float(self.angle_deg)
        self.boxes = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 4)
        if np.any(self.boxes[:, 0] > self.boxes[:, 1]) or np.any(self.boxes[:, 2] > self.boxes[:, 3]):
            raise ValueError("each box must be [xmin, xmax, ymin, ymax] with min <= max")
        if self.ids is not None:
            self.ids = np.asarray(self.ids, dtype=np.int64).reshape(-1)
            if len(self.ids) != len(self.boxes):
                raise ValueError(f"{len(self.ids)} ids for {len(self.boxes)} boxes")
            if np.any(self.ids < 0):
                raise ValueError("segment ids must be >= 0 (-1 means outside every segment)")

    @property
    def segment_ids(self) -> np.ndarray:
        """(K,) id of each box."""
        return np.arange(len(self.boxes)) if self.ids is None else self.ids

    def frame_transform(self, positions: np.ndarray) -> np.ndarray:
        """3x3 homogeneous 2-D transform from the positions' frame into the row frame.

        ``positions`` is the trajectory in order; its first position becomes the origin (the
        centroid the dataset rotates about drops out, see the class docstring).
        """
        first = np.asarray(positions, dtype=np.float64)[0, :2]
        theta = np.radians(self.angle_deg)
        rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
        t = np.eye(3)
        t[:2, :2] = rot
        t[:2, 2] = -(rot @ first)
        return t

    def to_frame(self, positions: np.ndarray) -> np.ndarray:
        """(N, 2) row-frame coordinates of the (N, 2 or 3) trajectory ``positions``."""
        t = self.frame_transform(positions)
        return np.asarray(positions, dtype=np.float64)[:, :2] @ t[:2, :2].T + t[:2, 2]

    def label_in_frame(self, xy: np.ndarray) -> np.ndarray:
        """(N,) int64 segment id of (N, >=2) points already in the row frame, -1 outside."""
        xy = np.asarray(xy, dtype=np.float64).reshape(len(xy), -1)
        labels = np.full(len(xy), OUTSIDE, dtype=np.int64)
        x, y = xy[:, 0], xy[:, 1]
        for (x0, x1, y0, y1), sid in zip(self.boxes, self.segment_ids):
            labels[(x >= x0) & (x < x1) & (y >= y0) & (y < y1)] = sid
        return labels

    def label(self, positions: np.ndarray) -> np.ndarray:
        """(N,) int64 segment id of each position of the trajectory, -1 outside every box."""
        if len(positions) == 0:
            return np.zeros(0, dtype=np.int64)
        return self.label_in_frame(self.to_frame(positions))

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form: ``{"angle_deg": a, "boxes": [[xmin, xmax, ymin, ymax], ...], "ids": [...]}``."""
        out: dict[str, Any] = {"angle_deg": self.angle_deg, "boxes": self.boxes.tolist()}
        if self.ids is not None:
            out["ids"] = self.ids.tolist()
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RowBoxes:
        """Inverse of :meth:`to_dict`; also takes the reference code's ``{"angle", "rows"}``."""
        try:
            angle = data["angle_deg"] if "angle_deg" in data else data["angle"]
            boxes = data["boxes"] if "boxes" in data else data["rows"]
            return cls(float(angle), np.asarray(boxes, dtype=np.float64), data.get("ids"))
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetError(f"malformed row boxes ({type(e).__name__}: {e})") from e
