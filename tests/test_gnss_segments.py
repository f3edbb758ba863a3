"""Segments drawn in ENU or WGS84 (GeoJSON), placed in the map by the bag's GNSS fixes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from slam_pr.errors import ConfigError, InputError
from slam_pr.geometry import invert
from slam_pr.io.gnss import enu_to_geodetic, geodetic_to_enu
from slam_pr.mapping.segment_source import FileSegments, GnssSegments, load_segments_file
from tests.conftest import shifted_gnss_bag, small_config
from tests.test_mapping import drifting_odometry

STEP = 10  # a keypose every 10th scan (about 1 m)


@pytest.fixture(scope="module")
def site():
    """The small orchard's segments, true keypose positions (world = ENU at the datum) and an
    odometry drifting 0.5 deg/m in heading, keyposes in the first scan's frame."""
    from slam_pr.sim.sequence import Simulation

    sim = Simulation(small_config())
    world = sim.poses[::STEP]
    odometry = drifting_odometry(invert(sim.poses[0]) @ sim.poses, np.radians(0.5))[::STEP]
    return sim, world, odometry


def test_gnss_places_each_keypose_in_its_segment_where_the_drifting_odometry_would_not(site) -> None:
    """Placed by the first pose (what ground truth gives a simulated bag), a drifting odometry
    wanders into the neighbouring row; placed by each keypose's own fix it cannot. Through an
    outage of 15 keyposes (about 15 m), the fit to the fixes nearest along the path follows the drift."""
    sim, world, odometry = site
    segments, truth = sim.world.segments, sim.world.segments.label(world[:, :2, 3])
    outage = set(range(20, 35))
    by_gnss, by_first_pose = GnssSegments(segments), FileSegments(segments, sim.poses[0])
    for k, pose in enumerate(odometry):
        by_gnss.add(pose)
        by_first_pose.add(pose)
        if k not in outage:
            by_gnss.add_fix(k, world[k, :3, 3])
    wrong = by_gnss.labels() != truth
    assert not wrong[[k for k in range(len(truth)) if k not in outage]].any()
    assert wrong.sum() <= 1  # an outage keypose within the fit's error of a boundary
    assert (by_first_pose.labels() != truth).sum() >= 10
    counts = by_gnss.placement_counts()
    assert {k: counts[k] for k in ("keyposes_placed_by_fix", "keyposes_placed_by_fit", "keyposes_unplaced")} == {
        "keyposes_placed_by_fix": len(truth) - 15, "keyposes_placed_by_fit": 15, "keyposes_unplaced": 0}
    assert abs(counts["keyposes_outside"] - int(np.sum(truth == -1))) <= 1  # outside every polygon


def test_a_keypose_without_a_fix_waits_for_a_later_fix_and_a_fit(site) -> None:
    sim, world, odometry = site
    source = GnssSegments(sim.world.segments)
    for k in range(3):
        source.add(odometry[k])
        source.add_fix(k, world[k, :3, 3])
    source.add(odometry[3])  # no fix yet
    assert source.is_settled(2) and not source.is_settled(3)
    source.add(odometry[4])
    source.add_fix(4, world[4, :3, 3])
    assert not source.is_settled(3)  # fixes 3 m apart: too few to fit
    for k in range(5, 15):
        source.add(odometry[k])
        source.add_fix(k, world[k, :3, 3])
    assert source.is_settled(3) and source.labels()[3] == sim.world.segments.label(world[3:4, :2, 3])[0]


def test_geojson_segments_label_like_the_world_frame_ones(site, tmp_path) -> None:
    """World polygons -> WGS84 GeoJSON -> ENU at their first vertex: a place takes the same
    segment either way (the two ENU frames differ by a shift and a sub-millidegree turn)."""
    sim, _, _ = site
    path = tmp_path / "rows.geojson"
    path.write_text(json.dumps(sim.world.segments.to_geojson(sim.datum)))
    loaded = load_segments_file(path)
    assert loaded.frame == "enu" and [s.name for s in loaded] == [s.name for s in sim.world.segments]
    rng = np.random.default_rng(0)
    lo, hi = np.min([s.polygon.min(0) for s in sim.world.segments], 0), np.max([s.polygon.max(0) for s in sim.world.segments], 0)
    xy = rng.uniform(lo - 2, hi + 2, size=(2000, 2))
    lat, lon, alt = enu_to_geodetic(np.column_stack([xy, np.zeros(len(xy))]), sim.datum)
    there = geodetic_to_enu(lat, lon, alt, loaded.datum)[:, :2]
    same = loaded.label(there) == sim.world.segments.label(xy)
    assert same.mean() > 0.999
    headings = [s.heading for s in loaded if s.heading is not None]
    assert np.allclose(headings, [s.heading for s in sim.world.segments if s.heading is not None], atol=1e-4)


@pytest.mark.parametrize("features, message", [
    ([], "'features' must be a non-empty list"),
    ([{"type": "Feature", "geometry": {"type": "Point", "coordinates": [5.0, 52.0]}}], "feature 0 is a 'Point'"),
    ([{"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [[[0, 100], [1, 100], [1, 101], [0, 100]]]}}],
     r"feature 0: coordinates must be \[longitude, latitude\] in degrees"),
    ([{"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [1, 0], [1, 1], [0, 0]],
                                                                          [[0.1, 0.1], [0.2, 0.1], [0.2, 0.2], [0.1, 0.1]]]}}],
     "feature 0: a polygon with holes cannot be a segment"),
    ([{"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [1, None], [1, 1], [0, 0]]]}}],
     "feature 0: a polygon's ring must be at least 4 finite"),
    ([None], "feature 0 is None, not a Feature"),
])
def test_malformed_geojson_says_what_is_wrong_and_where(tmp_path, features, message) -> None:
    path = tmp_path / "rows.geojson"
    path.write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    with pytest.raises(InputError, match=f"rows.geojson: malformed GeoJSON segments file: {message}"):
        load_segments_file(path)


def test_a_gis_s_string_ids_become_names_and_a_projected_crs_is_refused(tmp_path) -> None:
    ring = [[5.0, 52.0], [5.001, 52.0], [5.001, 52.0001], [5.0, 52.0001], [5.0, 52.0]]
    feature = {"type": "Feature", "id": "row_1", "properties": {"kind": None, "name": None},
               "geometry": {"type": "Polygon", "coordinates": [ring]}}
    path = tmp_path / "rows.geojson"
    path.write_text(json.dumps({"type": "FeatureCollection", "features": [feature, {**feature, "id": "row_2"}]}))
    loaded = load_segments_file(path)
    assert [(s.id, s.name, s.kind) for s in loaded] == [(0, "row_1", "row"), (1, "row_2", "row")]
    path.write_text(json.dumps({"type": "FeatureCollection", "features": [feature],
                                "crs": {"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::3857"}}}))
    with pytest.raises(InputError, match="is not WGS84 longitude/latitude"):
        load_segments_file(path)


@pytest.mark.parametrize("change, message", [
    ({"frame": "ENU"}, "frame 'ENU' is not one of world, map, enu"),
    ({"frame": "enu", "meta": {"datum": {"lon": 5.0}}}, "meta.datum must be a mapping with lat and lon"),
    ({"frame": "enu", "meta": {"datum": {"lat": 123.0, "lon": 5.0}}}, "meta.datum lat 123.0 / lon 5.0 out of range"),
    ({"frame": "enu", "meta": {"datum": [52, 5]}}, "meta.datum must be a mapping"),
])
def test_a_bad_frame_or_datum_is_an_error_when_the_file_is_read(small_bag, tmp_path, change, message) -> None:
    data = json.loads((small_bag.out_dir / "segments.json").read_text())
    path = tmp_path / "segments.json"
    path.write_text(json.dumps({**data, **change}))
    with pytest.raises(InputError, match=f"segments.json: malformed segments file: {message}"):
        load_segments_file(path)


def test_segments_far_from_every_fix_are_refused_not_silently_empty(small_bag, tmp_path) -> None:
    """[lon, lat] swapped: thousands of km from the bag's fixes, every keypose would be outside."""
    from slam_pr.mapping.map_bag import map_bag

    data = json.loads((small_bag.out_dir / "segments.geojson").read_text())
    for f in data["features"]:
        f["geometry"]["coordinates"] = [[[lat, lon] for lon, lat in f["geometry"]["coordinates"][0]]]
    path = tmp_path / "swapped.geojson"
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=r"no fix comes within \d+\.\d km of the segments of .*swapped.geojson: "
                                         r"\[lon, lat\] swapped"):
        map_bag(small_bag.bag, tmp_path / "map", segments_file=path)


def test_a_fix_without_a_covariance_places_its_keypose_but_adds_no_factor(site) -> None:
    """Placing needs only the position; the pose graph needs the covariance."""
    from slam_pr.mapping.config import MapConfig
    from slam_pr.mapping.loop_closure import LoopClosure

    sim, world, odometry = site
    cfg = MapConfig()
    cfg.graph.gnss = True
    lc = LoopClosure(cfg, GnssSegments(sim.world.segments))
    cloud = np.random.default_rng(0).uniform(-10, 10, size=(2000, 4))
    for k in range(12):
        stamp = 10**18 + k * 10**9
        lc.add_gnss(stamp, world[k, :3, 3], None)
        lc.add_pose(odometry[k], cloud, stamp)
    result = lc.finish()
    assert result.counts["keyposes_placed_by_fix"] >= 3 and result.counts.get("gnss_factors", 0) == 0


def test_map_bag_places_geojson_segments_by_the_bags_gnss(small_bag, tmp_path) -> None:
    """The simulated bag's ``segments.geojson`` placed by its ``/gnss`` labels every keypose as
    its ``segments.json`` placed by ``/ground_truth`` does (a short bag: one keypose; the export
    test in ``test_horto_export.py`` crosses segments)."""
    from slam_pr.mapping.map_bag import map_bag

    by_gnss = map_bag(small_bag.bag, tmp_path / "gnss", segments_file=small_bag.out_dir / "segments.geojson")
    by_truth = map_bag(small_bag.bag, tmp_path / "truth", segments_file=small_bag.out_dir / "segments.json")
    counts = by_gnss.run["counts"]
    assert counts["keyposes_placed_by_fix"] == counts["submaps"] >= 1
    assert np.array_equal(by_gnss.loop_closure.segments.labels(), by_truth.loop_closure.segments.labels())
    with pytest.raises(ConfigError, match="are placed by GNSS, but the bag has no /fix topic"):
        map_bag(small_bag.bag, tmp_path / "none", gnss_topic="/fix", segments_file=small_bag.out_dir / "segments.geojson")


def test_the_cli_refuses_gnss_placed_segments_for_a_bag_without_gnss(small_bag, tmp_path, slam_pr_cli) -> None:
    """A GNSS-denied bag (a greenhouse) cannot place WGS84 rows: one error line, exit 1."""
    from slam_pr.io.bag_writer import BagWriter
    from tests.test_bag_io import cloud_records

    bag = tmp_path / "no_gnss.bag"
    with BagWriter(bag, "ros1") as writer:
        for k in range(3):
            writer.write_pointcloud("/points", cloud_records(k), 10**18 + k * 10**8, "os_sensor")
    res = slam_pr_cli("map", bag, "--out", tmp_path / "map", "-q", "--segments", small_bag.out_dir / "segments.geojson")
    assert res.returncode == 1 and "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert "no_gnss.bag: the segments of" in res.stderr
    assert "placed by GNSS, but the bag has no /gnss topic (nor any NavSatFix topic)" in res.stderr


def test_enu_segments_without_a_datum_are_a_clear_error(small_bag, tmp_path) -> None:
    from slam_pr.mapping.map_bag import map_bag

    data = json.loads((small_bag.out_dir / "segments.json").read_text())
    path = tmp_path / "enu.json"
    path.write_text(json.dumps({**data, "frame": "enu"}))
    with pytest.raises(ConfigError, match="enu.json: segments in frame 'enu' need meta.datum"):
        map_bag(small_bag.bag, tmp_path / "map", segments_file=path)


def test_fixes_on_another_clock_than_the_scans_are_an_error_not_unplaced_keyposes(small_bag, tmp_path) -> None:
    """GNSS stamps an hour off the LiDAR's (a receiver on GPS time, a LiDAR on the host's):
    no keypose has a fix within 0.1 s, which would leave every one in no segment."""
    from slam_pr.mapping.map_bag import map_bag

    shifted = shifted_gnss_bag(small_bag.bag, tmp_path / "shifted.bag", 3600.0)
    with pytest.raises(InputError, match=r"shifted.bag: topic /gnss: none of its \d+ fixes .* is within 0.1 s of a "
                                         "keypose .* different clocks"):
        map_bag(shifted, tmp_path / "map", segments_file=small_bag.out_dir / "segments.geojson")


def test_imprecise_fixes_place_keyposes_through_a_fit_not_one_by_one(site) -> None:
    """Standalone GNSS (1.5 m): one fix alone often lies in the next row (3.5 m apart); a fit
    of the fixes along 30 m of path averages their noise (measured: 15 of 84 keyposes wrong one
    by one, none through the fit; the noise here is white, a real receiver's wanders)."""
    sim, world, odometry = site
    segments, truth = sim.world.segments, sim.world.segments.label(world[:, :2, 3])
    noisy = world[:, :3, 3] + np.random.default_rng(0).normal(0.0, 1.5, size=(len(world), 3))
    wrong = {}
    for sigma in (None, 1.5):  # the covariance left out, or reported
        source = GnssSegments(segments)
        for k, pose in enumerate(odometry):
            source.add(pose)
            source.add_fix(k, noisy[k], None if sigma is None else np.eye(3) * sigma**2)
        wrong[sigma] = int(np.sum(source.labels() != truth))
        assert source.placement_counts()["keyposes_placed_by_fix"] == (len(truth) if sigma is None else 0)
        assert source.keyposes_with_a_fix == len(truth)  # what map_bag's clock check counts
    assert wrong[1.5] < 0.5 * wrong[None], wrong
