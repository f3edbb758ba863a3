"""What every simulated world provides: the mesh, the ground, the driven rows and the segments."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam_pr.segments import Segment, Segments
from slam_pr.sim.config import WorldParams
from slam_pr.sim.mesh import Mesh
from slam_pr.sim.terrain import Terrain


@dataclass
class World:
    """A plantation in the world frame (x east along the rows, y north, z up; metres).

    Rows run along x from 0 to ``params.row_length``. The robot drives row i along
    y = ``lanes[i]``; headlands lie at x < 0 (west) and x > row_length (east).
    """

    params: WorldParams
    mesh: Mesh
    terrain: Terrain
    lanes: np.ndarray  # (R,) y of each driven row's centreline
    headland_depth: float  # m of headland beyond the rows' ends on each side
    segments: Segments
    datum: tuple[float, float, float]  # lat, lon (deg), alt (m) of the world origin

    @property
    def row_length(self) -> float:
        return float(self.params.row_length)

    @classmethod
    def assemble(cls, params: WorldParams, mesh: Mesh, terrain: Terrain, headland_depth: float,
                 datum: tuple[float, float, float]) -> "World":
        """A world whose driven rows and segments follow the standard layout of ``params``."""
        return cls(params=params, mesh=mesh, terrain=terrain, lanes=lanes_y(params), headland_depth=headland_depth,
                   segments=row_and_headland_segments(params, headland_depth), datum=datum)


def plant_rows_y(params: WorldParams) -> np.ndarray:
    """y of the plant rows: one either side of each driven row, plus ``extra_rows`` beyond."""
    j = np.arange(-params.extra_rows, params.rows + 1 + params.extra_rows)
    return j * params.row_spacing


def lanes_y(params: WorldParams) -> np.ndarray:
    return (np.arange(params.rows) + 0.5) * params.row_spacing


def row_and_headland_segments(params: WorldParams, headland_depth: float) -> Segments:
    """One segment per driven row (the strip between its two plant rows) and one per headland.

    Ids: rows 0..R-1 from south to north, then the west headland R and the east headland R+1.
    """
    spacing, length = params.row_spacing, params.row_length
    segments = []
    for i, y in enumerate(lanes_y(params)):
        y0, y1 = y - spacing / 2, y + spacing / 2
        polygon = np.array([[0.0, y0], [length, y0], [length, y1], [0.0, y1]])
        segments.append(Segment(i, f"row_{i + 1}", "row", polygon, heading=0.0))
    y0, y1 = -spacing, (params.rows + 1) * spacing
    r = params.rows
    segments.append(
        Segment(r, "headland_west", "headland", np.array([[-headland_depth, y0], [0, y0], [0, y1], [-headland_depth, y1]]))
    )
    segments.append(
        Segment(
            r + 1,
            "headland_east",
            "headland",
            np.array([[length, y0], [length + headland_depth, y0], [length + headland_depth, y1], [length, y1]]),
        )
    )
    return Segments(segments, frame="world", meta={"world": params.kind})


def site_bounds(params: WorldParams, headland_depth: float, margin: float = 14.0) -> tuple[float, float, float, float]:
    """(xmin, xmax, ymin, ymax) of the ground: headlands and a margin around the plant rows."""
    ys = plant_rows_y(params)
    return (
        -headland_depth - margin,
        params.row_length + headland_depth + margin,
        float(ys[0]) - margin,
        float(ys[-1]) + margin,
    )
