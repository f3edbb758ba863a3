"""Segments: the rows and headlands of a plantation, as polygons with ids.

Place recognition is judged per segment (SPVSoAP3D, Sec. III): a loop candidate counts only if
query and match lie in the same segment. Segments are stored as ``segments.json``:

    {"frame": "world", "segments": [
        {"id": 0, "name": "row_1", "kind": "row", "heading": 0.0, "polygon": [[x, y], ...]},
        {"id": 4, "name": "headland_west", "kind": "headland", "heading": null, "polygon": [...]}]}

Polygons are in metres in the named frame: ``world`` for simulated data, ``map`` for the map
frame (the first scan's), ``enu`` for east-north-up at the geodetic datum in
``meta["datum"]`` (``{"lat", "lon", "alt"}``, degrees and metres), which GNSS places in the map.
Segments drawn in a GIS come as GeoJSON (:meth:`Segments.from_geojson`): polygons in WGS84
longitude and latitude, turned into ``enu`` at their first vertex. A point inside several
polygons takes the id of the last one, as HORTO-3DLM's boxes do.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from pr_model.atomic import atomic_write_text
from pr_model.horto import OUTSIDE  # the label of a position in no segment
from pr_model.row_boxes import RowBoxes
from slam_pr.errors import InputError


@dataclass
class Segment:
    """One row or headland: a simple polygon (K, 2) in metres, counter-clockwise or not."""

    id: int
    name: str
    kind: Literal["row", "headland"]
    polygon: np.ndarray
    heading: float | None = None  # row direction in radians in the segment frame; None for headlands

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """Boolean mask of the (N, 2) points inside the polygon (crossing-number test)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        px, py = xy[:, 0:1], xy[:, 1:2]
        x0, y0 = self.polygon[:, 0], self.polygon[:, 1]
        x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
        straddles = (y0 > py) != (y1 > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
        return np.count_nonzero(straddles & (px < x_cross), axis=1) % 2 == 1


@dataclass
class Segments:
    """The segments of one site, in one frame."""

    segments: list[Segment]
    frame: str = "world"
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.segments)

    def __iter__(self):
        return iter(self.segments)

    def by_id(self, segment_id: int) -> Segment:
        for s in self.segments:
            if s.id == segment_id:
                return s
        raise KeyError(segment_id)

    def label(self, xy: np.ndarray) -> np.ndarray:
        """Segment id of each (N, 2) position, ``OUTSIDE`` (-1) where none contains it."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        labels = np.full(len(xy), OUTSIDE, dtype=np.int64)
        for s in self.segments:
            labels[s.contains(xy)] = s.id
        return labels

    def to_row_boxes(self, positions: np.ndarray) -> RowBoxes:
        """These segments in HORTO-3DLM's row-segment form for the trajectory ``positions``
        ((N, 2|3), this frame): the row frame turns the rows' heading onto x and puts the first
        position at the origin. Every segment must be a rectangle in that frame."""
        heading = next((s.heading for s in self.segments if s.heading is not None), 0.0)
        frame = RowBoxes(-np.degrees(heading), np.zeros((0, 4)))
        t = frame.frame_transform(positions)
        boxes = []
        for s in self.segments:
            corners = s.polygon @ t[:2, :2].T + t[:2, 2]
            lo, hi = corners.min(axis=0), corners.max(axis=0)
            on_edge = np.isclose(corners, lo, atol=1e-6) | np.isclose(corners, hi, atol=1e-6)
            if len(corners) != 4 or not on_edge.all():
                raise ValueError(f"segment {s.name} is not a rectangle along the rows; HORTO boxes cannot hold it")
            boxes.append([lo[0], hi[0], lo[1], hi[1]])
        return RowBoxes(frame.angle_deg, np.array(boxes), np.array([s.id for s in self.segments]))

    def to_dict(self) -> dict:
        return {
            "frame": self.frame,
            **({"meta": self.meta} if self.meta else {}),
            "segments": [
                {
                    "id": int(s.id),
                    "name": s.name,
                    "kind": s.kind,
                    "heading": None if s.heading is None else float(s.heading),
                    "polygon": np.round(s.polygon, 4).tolist(),
                }
                for s in self.segments
            ],
        }

    def save(self, path: str | Path) -> None:
        atomic_write_text(path, json.dumps(self.to_dict(), indent=1) + "\n")

    def to_geojson(self, datum) -> dict:
        """A GeoJSON ``FeatureCollection`` (WGS84 ``[lon, lat]``) of these segments, whose frame is
        ENU at ``datum`` (a :class:`~slam_pr.io.gnss.GeodeticDatum`): what a GIS draws and
        :meth:`from_geojson` reads."""
        from slam_pr.io.gnss import enu_to_geodetic

        features = []
        for s in self.segments:
            lat, lon, _ = enu_to_geodetic(np.column_stack([s.polygon, np.zeros(len(s.polygon))]), datum)
            ring = np.column_stack([lon, lat])
            features.append({
                "type": "Feature", "id": int(s.id),
                "properties": {"id": int(s.id), "name": s.name, "kind": s.kind,
                               "heading_deg": None if s.heading is None else round(float(np.degrees(s.heading)), 6)},
                "geometry": {"type": "Polygon", "coordinates": [np.round(np.vstack([ring, ring[:1]]), 9).tolist()]},
            })
        return {"type": "FeatureCollection", "features": features}

    @classmethod
    def load(cls, path: str | Path) -> "Segments":
        return cls.from_dict(read_json(path), path)

    @classmethod
    def from_dict(cls, data: dict, path: str | Path | None = None) -> "Segments":
        """Segments from the parsed ``segments.json`` of ``path`` (named in errors)."""
        try:
            segments = []
            if not isinstance(data["segments"], list):
                raise ValueError("'segments' must be a list of segments")
            for i, s in enumerate(data["segments"]):
                if not isinstance(s, dict):
                    raise ValueError(f"segment {i} must be a mapping with 'id' and 'polygon'")
                missing = [k for k in ("id", "polygon") if k not in s]
                if missing:
                    raise ValueError(f"segment {i} has no {' or '.join(map(repr, missing))}")
                polygon = np.asarray(s["polygon"], dtype=np.float64)
                if polygon.ndim != 2 or polygon.shape[1] != 2 or len(polygon) < 3:
                    raise ValueError(f"segment {i} polygon must be at least 3 [x, y] vertices")
                kind = s.get("kind", "row")
                if kind not in ("row", "headland"):
                    raise ValueError(f"segment {i} kind must be 'row' or 'headland', not {kind!r}")
                if isinstance(s["id"], bool) or not isinstance(s["id"], (int, np.integer)):
                    raise ValueError(f"segment {i} id must be an integer, not {s['id']!r}")
                segments.append(
                    Segment(
                        id=int(s["id"]),
                        name=str(s.get("name", f"S{s['id']}")),
                        kind=kind,
                        polygon=polygon,
                        heading=None if s.get("heading") is None else float(s["heading"]),
                    )
                )
            ids = [s.id for s in segments]
            if len(set(ids)) != len(ids):
                raise ValueError(f"segment ids are not unique: {sorted({i for i in ids if ids.count(i) > 1})}")
            if any(i < 0 for i in ids):
                raise ValueError("segment ids must be >= 0 (-1 means outside every segment)")
            frame = data.get("frame", "world")
            if frame not in FRAMES:
                raise ValueError(f"frame {frame!r} is not one of {', '.join(FRAMES)} (GeoJSON is read as WGS84)")
            meta = dict(data.get("meta") or {})
            if "datum" in meta:
                meta["datum"] = _checked_datum(meta["datum"])
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"malformed segments file: {e}", file=path) from e
        return cls(segments, frame=frame, meta=meta)

    @property
    def datum(self):
        """The :class:`~slam_pr.io.gnss.GeodeticDatum` of an ``enu`` frame, None without one."""
        from slam_pr.io.gnss import GeodeticDatum

        d = self.meta.get("datum")
        return None if d is None else GeodeticDatum(d["lat"], d["lon"], d["alt"])

    @classmethod
    def from_geojson(cls, data: dict, path: str | Path | None = None) -> "Segments":
        """Segments from a GeoJSON ``FeatureCollection`` of ``Polygon`` features (WGS84
        ``[lon, lat]``, RFC 7946; each polygon's outer ring), with properties ``id`` (else the
        feature's ``id``), ``name``, ``kind`` (``row``/``headland``) and ``heading_deg`` (the row's
        direction, counter-clockwise from east). In ``enu`` at the first vertex of the first polygon."""
        from slam_pr.io.gnss import GeodeticDatum, geodetic_to_enu

        try:
            crs = data.get("crs")
            if crs is not None and "CRS84" not in json.dumps(crs) and "4326" not in json.dumps(crs):
                raise ValueError(f"its crs {json.dumps(crs)} is not WGS84 longitude/latitude (RFC 7946: no crs member)")
            features = data["features"]
            if not isinstance(features, list) or not features:
                raise ValueError("'features' must be a non-empty list of Polygon features")
            rings = []
            for i, f in enumerate(features):
                if not isinstance(f, dict):
                    raise ValueError(f"feature {i} is {f!r}, not a Feature")
                geometry = f.get("geometry") or {}
                if geometry.get("type") != "Polygon":
                    raise ValueError(f"feature {i} is a {geometry.get('type')!r}, not a 'Polygon'")
                if len(geometry["coordinates"]) != 1:
                    raise ValueError(f"feature {i}: a polygon with holes cannot be a segment (draw the parts "
                                     "as polygons of their own)")
                ring = np.asarray(geometry["coordinates"][0], dtype=np.float64)
                if ring.ndim != 2 or ring.shape[1] < 2 or len(ring) < 4 or not np.isfinite(ring).all():
                    raise ValueError(f"feature {i}: a polygon's ring must be at least 4 finite [lon, lat] positions")
                if np.any(np.abs(ring[:, 1]) > 90) or np.any(np.abs(ring[:, 0]) > 180):
                    raise ValueError(f"feature {i}: coordinates must be [longitude, latitude] in degrees")
                rings.append(ring[:-1, :2] if np.array_equal(ring[0], ring[-1]) else ring[:, :2])
            datum = GeodeticDatum(float(rings[0][0, 1]), float(rings[0][0, 0]))
            segments = []
            for i, (f, ring) in enumerate(zip(features, rings)):
                props = f.get("properties") or {}
                given = props.get("id") if props.get("id") is not None else f.get("id")
                numbered = isinstance(given, int) and not isinstance(given, bool)
                heading = props.get("heading_deg")
                segments.append({  # a GIS's string ids become names; the segments are then numbered
                    "id": given if numbered else i,
                    "name": props.get("name") or (str(given) if given is not None and not numbered else f"S{i}"),
                    "kind": props.get("kind") or "row", "heading": None if heading is None else np.radians(float(heading)),
                    "polygon": geodetic_to_enu(ring[:, 1], ring[:, 0], 0.0, datum)[:, :2].tolist(),
                })
        except (KeyError, IndexError, TypeError, ValueError, AttributeError) as e:
            raise InputError(f"malformed GeoJSON segments file: {e}", file=path) from e
        return cls.from_dict({"frame": "enu", "meta": {"datum": datum.to_dict()}, "segments": segments}, path)


FRAMES = ("world", "map", "enu")


def _checked_datum(d) -> dict:
    """``meta.datum`` as ``{"lat", "lon", "alt"}`` floats in range; ValueError otherwise."""
    if not isinstance(d, dict) or not {"lat", "lon"} <= set(d):
        raise ValueError(f"meta.datum must be a mapping with lat and lon (degrees) and alt (m), got {d!r}")
    lat, lon, alt = float(d["lat"]), float(d["lon"]), float(d.get("alt", 0.0))
    if not (abs(lat) <= 90 and abs(lon) <= 180 and np.isfinite(alt)):
        raise ValueError(f"meta.datum lat {lat} / lon {lon} out of range (|lat| <= 90, |lon| <= 180 degrees)")
    return {"lat": lat, "lon": lon, "alt": alt}


def read_json(path: str | Path):
    """The parsed JSON of a segments file; unreadable or invalid is an InputError naming it."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise InputError(f"cannot read segments file ({e.strerror})", file=path) from e
    except UnicodeDecodeError as e:
        raise InputError("not a UTF-8 text file, so not a JSON segments file", file=path) from e
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON ({e})", file=path) from e
