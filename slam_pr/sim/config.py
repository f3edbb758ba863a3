"""Every setting of a simulated sequence, in one pydantic model saved beside the results.

Unset world dimensions (None) take the world's own defaults (``WORLD_DEFAULTS``); the config
saved with a sequence holds the resolved values, so it reproduces the sequence exactly.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from slam_pr.config_io import StrictModel as _Strict
from slam_pr.config_io import load_model, read_yaml_mapping

WorldKind = Literal["orchard", "polytunnel", "greenhouse"]
SensorName = Literal["vlp32", "os16", "os64"]
BagFormat = Literal["ros1", "ros2", "mcap"]
GnssMode = Literal["auto", "rtk", "standalone", "none"]


class WorldParams(_Strict):
    """The plantation. ``rows`` counts the rows the robot drives (each a segment), each flanked
    by a plant row on both sides; ``extra_rows`` plant rows beyond them on each side make the
    outer driven rows look like the inner ones, as in a real plantation."""

    kind: WorldKind = "orchard"
    rows: int | None = Field(None, ge=1, le=40, description="driven rows (row segments)")
    row_length: float | None = Field(None, gt=2.0, le=500.0, description="m")
    row_spacing: float | None = Field(None, gt=0.8, le=10.0, description="m, centre to centre")
    plant_spacing: float | None = Field(None, gt=0.1, le=10.0, description="m, along the row")
    extra_rows: int = Field(2, ge=0, le=10)
    foliage: float = Field(
        1.0, ge=0.0, le=1.0,
        description="fraction of the plants' leaves present (the season): 1 in full leaf, 0 leaf-off; every other "
                    "part of the world (plants, stems, branches, posts, headlands) is the same at any value",
    )
    seed: int = 0


WORLD_DEFAULTS: dict[str, dict[str, float]] = {
    # Apple on a trellis: 3.5 m alleys, trees every metre (canopies merge into a hedgerow).
    # Three driven rows and two headlands: five segments, as in most HORTO-3DLM sequences.
    "orchard": {"rows": 3, "row_length": 50.0, "row_spacing": 3.5, "plant_spacing": 1.0},
    # Table-top strawberries under multi-span tunnels.
    "polytunnel": {"rows": 4, "row_length": 36.0, "row_spacing": 1.7, "plant_spacing": 0.25},
    # Tomatoes on high wires in a Venlo glasshouse, pipe rails in each path.
    "greenhouse": {"rows": 4, "row_length": 30.0, "row_spacing": 1.6, "plant_spacing": 0.5},
}


class TrajectoryParams(_Strict):
    """The robot's drive: serpentine laps through the rows with U-turns in the headlands."""

    laps: int = Field(2, ge=1, le=20, description="each lap drives every row once; even laps run the rows the other way")
    row_speed: float = Field(1.3, ge=0.5, le=1.5, description="m/s in the rows")
    turn_speed: float = Field(0.6, ge=0.5, le=1.5, description="m/s in tight U-turns")
    acceleration: float = Field(0.4, gt=0.0, le=2.0, description="m/s^2")
    start_pause: float = Field(1.0, ge=0.0, le=30.0, description="s at rest before moving")
    sensor_height: float = Field(1.1, gt=0.2, le=3.0, description="m above the ground")


class SensorParams(_Strict):
    name: SensorName = "vlp32"
    range_noise: float | None = Field(None, ge=0.0, le=0.5, description="m, 1-sigma; None = sensor default")
    dropout: float | None = Field(None, ge=0.0, le=0.9, description="random return loss; None = sensor default")
    max_range: float | None = Field(None, gt=1.0, le=300.0, description="m; None = sensor default")
    mixed_pixels: float | None = Field(
        None, ge=0.0, le=1.0, description="fraction of leaf returns blended with what lies behind; None = sensor default (0)"
    )


class RecordingParams(_Strict):
    """What reaches the bag: a recorder under load drops messages."""

    gaps: int = Field(0, ge=0, le=1000, description="runs of sweeps lost before the bag, at random times")
    gap_length: float = Field(1.0, gt=0.0, le=60.0, description="s, length of each gap")


class GnssParams(_Strict):
    """NavSatFix at ``rate`` Hz. ``auto`` is RTK outdoors and none inside the greenhouse."""

    mode: GnssMode = "auto"
    rate: float = Field(5.0, gt=0.0, le=50.0, description="Hz")
    lever_arm_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="the antenna's position in the LiDAR frame, m (slam-pr map: gnss.lever_arm_m)"
    )
    clock_offset_s: float = Field(
        0.0, ge=-60.0, le=60.0,
        description="s the receiver's stamps run ahead of the LiDAR's (slam-pr map: gnss.time_offset_s)",
    )


class SimConfig(_Strict):
    world: WorldParams = WorldParams()
    sensor: SensorParams = SensorParams()
    trajectory: TrajectoryParams = TrajectoryParams()
    gnss: GnssParams = GnssParams()
    recording: RecordingParams = RecordingParams()
    seed: int = Field(0, description="noise and trajectory seed; the world has its own")
    format: BagFormat = "ros1"
    max_scans: int | None = Field(None, ge=1, description="stop early (tests, previews)")

    def resolved(self) -> "SimConfig":
        """A copy with the world's defaults filled in and ``gnss.mode`` made explicit."""
        defaults = WORLD_DEFAULTS[self.world.kind]
        world = self.world.model_copy(
            update={k: (v if getattr(self.world, k) is None else getattr(self.world, k)) for k, v in defaults.items()}
        )
        world = world.model_copy(update={"rows": int(world.rows)})
        mode = self.gnss.mode
        if mode == "auto":
            mode = "none" if world.kind == "greenhouse" else "rtk"
        return self.model_copy(update={"world": world, "gnss": self.gnss.model_copy(update={"mode": mode})})


def load_sim_config(path: str | Path) -> SimConfig:
    """A SimConfig from YAML: its sections, or a sequence's ``simulation.yaml`` (its ``config:``
    section; the ``derived:`` facts beside it are outputs, not settings)."""
    data = read_yaml_mapping(path)
    if set(data) == {"config", "derived"}:
        data = data["config"]
    return load_model(SimConfig, data, name=str(path))
