"""``slam-pr export``: a mapped bag as a HORTO-3DLM sequence with the loop-closed trajectory as
ground truth.

One short simulated bag (one 6 m orchard row driven out and back, OS1-16, ~340 scans, so every
place of the row is revisited more than 100 scans later) is mapped once by ``slam-pr map
--export-horto``; the tests read that export back, compare its clouds with the simulator's
perfectly deskewed ones, train and evaluate a tiny model on it, and check the CLI's errors.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from pr_model.horto import read_eval, read_sequence, read_triplets
from slam_pr.errors import InputError
from slam_pr.geometry import invert, pose_matrix, rotation_angle_deg, rpy_to_matrix
from slam_pr.io.tum import read_tum, write_tum
from slam_pr.sim.config import SensorParams, SimConfig, TrajectoryParams, WorldParams

TINY = dict(cr=0.16, num_points=1000, d=64)  # as tests/test_training.py


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(simulation result, map dir, export dir): simulated with ``horto/`` (true poses, perfectly
    deskewed scans), then ``slam-pr map --export-horto``."""
    from typer.testing import CliRunner

    from slam_pr.cli import app
    from slam_pr.sim.sequence import simulate

    base = tmp_path_factory.mktemp("horto_export")
    cfg = SimConfig(
        world=WorldParams(kind="orchard", rows=1, row_length=6.0),
        sensor=SensorParams(name="os16"),
        trajectory=TrajectoryParams(laps=2, start_pause=0.0, row_speed=1.5, turn_speed=0.8),
    )
    sim = simulate(cfg, base / "sim", horto=True)
    map_dir, export_dir = base / "map", base / "export"
    res = CliRunner().invoke(app, ["map", str(sim.bag), "--out", str(map_dir), "-q", "--segments",
                                   str(sim.out_dir / "segments.json"), "--export-horto", str(export_dir),
                                   "--export-cloud", "scan"])
    assert res.exit_code == 0, res.output
    return sim, map_dir, export_dir


def test_the_export_holds_the_trajectory_labels_and_constrained_tuples(exported) -> None:
    from slam_pr.horto_export import read_export_info
    from slam_pr.segments import Segments

    sim, map_dir, export_dir = exported
    seq = read_sequence(export_dir)
    stamps, poses = read_tum(map_dir / "trajectory.tum")
    assert len(seq) == len(stamps) == sim.num_scans
    assert np.array_equal(seq.poses, poses) and np.array_equal(seq.positions, poses[:, :3, 3])
    assert np.array_equal(seq.timestamps, stamps)
    # The export labels each position in the segments file's frame (here the world's, through the
    # first ground-truth pose); the map's segments.json holds those polygons projected into the
    # map frame, about 1 cm off where the first pose is tilted. So the two agree except, at
    # most, at a scan next to a boundary crossing.
    map_labels = Segments.load(map_dir / "segments.json").label(poses[:, :2, 3])
    differ = np.flatnonzero(seq.labels != map_labels)
    assert len(differ) <= 0.01 * len(seq)
    for i in differ:
        assert seq.labels[i] in map_labels[max(i - 1, 0):i + 2], i
    truth = read_sequence(sim.out_dir / "horto")  # the simulator's labels of the true poses
    assert np.mean(seq.labels == truth.labels) > 0.9 and len(np.unique(seq.labels)) == 3

    xy, labels = seq.positions[:, :2], seq.labels
    triplets = read_triplets(seq)
    assert len(triplets.anchors) >= 8
    for a, pos, neg in zip(triplets.anchors, triplets.positives, triplets.negatives):
        assert len(pos) and len(neg)
        assert np.all(np.linalg.norm(xy[pos] - xy[a], axis=1) <= 2.0) and np.all(labels[pos] == labels[a])
        assert np.all(pos <= a - 100)  # another revisit
        assert np.all(np.linalg.norm(xy[neg] - xy[a], axis=1) > 10.0) and np.all(labels[neg] != labels[a])
        assert np.all(labels[neg] >= 0)
    loops = read_eval(seq)
    assert len(loops.anchors) > 50
    for q, pos in zip(loops.anchors, loops.positives):
        assert np.all(np.linalg.norm(xy[pos] - xy[q], axis=1) <= 10.0) and np.all(labels[pos] == labels[q])

    # gps.txt: the nearest fix, ENU at the first fix; the world frame is ENU at another datum
    t_truth, world = read_tum(sim.out_dir / "ground_truth.tum")
    assert seq.gps is not None and seq.gps.shape == (len(seq), 3)
    offset = world[:, :3, 3] - seq.gps
    assert np.abs(offset - np.median(offset, axis=0)).max() < 0.3  # RTK noise (float episodes: decimetres)

    info = read_export_info(seq)
    assert info["cloud"] == "scan" and info["labels"].endswith("segments.json")
    assert info["counts"]["triplet_anchors"] == len(triplets.anchors) and info["gps"]["datum"]["lat"] != 0


def test_deskewing_with_the_trajectory_matches_the_true_motion(exported) -> None:
    """Point for point (the export keeps the bag's point order), the exported scans agree with the
    simulator's scans deskewed by the true motion far better than the raw points do. They are as
    good as the trajectory's scan-to-scan motion: KISS-ICP's on a 16-beam scan is a few cm off."""
    from slam_pr.io.bag import open_bag

    sim, _, export_dir = exported
    seq, truth = read_sequence(export_dir), read_sequence(sim.out_dir / "horto")
    errors = []
    with open_bag(sim.bag) as bag:
        for k, scan in enumerate(bag):
            if k % 3:
                continue
            ours, true = seq.read_scan(k), truth.read_scan(k)
            assert ours.shape == true.shape and np.array_equal(ours[:, 3], true[:, 3])
            errors.append([np.linalg.norm(p - true[:, :3], axis=1).mean() for p in (ours[:, :3], scan.points)])
    ours, raw = np.array(errors).T
    assert raw.mean() > 0.08  # motion blur worth removing
    assert ours.mean() < 0.05 and ours.mean() < 0.5 * raw.mean(), (ours.mean(), raw.mean())
    assert np.mean(ours < raw) > 0.8 and np.median(ours / raw) < 0.5


def test_pose_interpolation_is_slerp_and_lerp() -> None:
    from slam_pr.trajectory import PoseInterpolator, deskew

    a = np.eye(4)
    b = pose_matrix(np.array([1.0, 2.0, 0.0]), rpy_to_matrix(0.0, 0.0, np.radians(40)))
    stamps = np.array([1_000_000_000, 1_100_000_000, 1_200_000_000], dtype=np.int64)
    c = b @ invert(a) @ b  # constant velocity
    traj = PoseInterpolator(stamps, np.array([a, b, c]))
    at = traj.at(np.array([0.0, 0.05, 0.1, 0.15, -0.05]))
    assert np.allclose(at[0], a) and np.allclose(at[2], b)
    assert np.allclose(at[1][:3, 3], [0.5, 1.0, 0.0]) and rotation_angle_deg(at[1][:3, :3]) == pytest.approx(20)
    assert rotation_angle_deg(at[3][:3, :3]) == pytest.approx(60) and rotation_angle_deg(at[4][:3, :3]) == pytest.approx(20)
    # a point seen at the second stamp from pose b, deskewed into the first stamp's frame
    p = np.array([[3.0, -1.0, 0.5]])
    moved = deskew(p, np.array([0.1]), int(stamps[0]), a, traj)
    assert np.allclose(moved, p @ b[:3, :3].T + b[:3, 3])


@pytest.mark.usefixtures("one_torch_thread")
def test_a_tiny_model_trains_and_evaluates_on_the_export(exported, tmp_path) -> None:
    from pr_model.checkpoint import load_model
    from pr_model.eval.protocol import evaluate_sequence
    from pr_model.train.config import TrainConfig
    from pr_model.train.trainer import train

    _, _, export_dir = exported
    cfg = TrainConfig.parse(dict(model="spvsoap3d", model_config=TINY, mode="batch_hard", epochs=1, batch_size=8,
                                 val_fraction=0.0, augment_rotation=False, device="cpu", seed=0))
    result = train(cfg, [export_dir], tmp_path / "run")
    (data,) = result.history["data"]
    assert data["tuple_source"] == "triplet/ground_truth_ar0.5m_nr10m_pr2m.pkl"  # the exported tuples as-is
    assert np.isfinite(result.history["epochs"][0]["loss"])
    seq = read_sequence(export_dir)
    res = evaluate_sequence(load_model(result.last_checkpoint), seq, r_th=10.0, window=100, stride=4)
    assert res["queries"] > 20 and 0.0 <= res["recall@1"] <= 1.0 and 0.0 <= res["recall@1%"] <= 1.0


def test_merged_clouds_hold_the_scan_and_its_neighbours(exported, tmp_path) -> None:
    """On the first 60 poses (``skip_bad`` passes over the bag's later scans): each merged cloud
    contains its own scan (to the voxel) and more, in the scan's frame."""
    from scipy.spatial import cKDTree

    from slam_pr.horto_export import MergeParams, export_horto

    sim, map_dir, export_dir = exported
    part = tmp_path / "map"
    part.mkdir()
    stamps, poses = read_tum(map_dir / "trajectory.tum")
    write_tum(part / "trajectory.tum", stamps[:60], poses[:60])
    shutil.copy(map_dir / "segments.json", part)
    params = MergeParams(max_points=30_000, voxel=0.05)
    calls = []
    (tmp_path / "merged").mkdir()
    (tmp_path / "merged" / "stale.txt").write_text("an earlier export\n")
    merged = export_horto(sim.bag, part, tmp_path / "merged", cloud="merged", merge=params, skip_bad=True,
                          overwrite=True, progress=lambda done, total, info="": calls.append((done, total)))
    assert len(merged) == 60 and calls[-1] == (60, 60)
    assert not (tmp_path / "merged" / "stale.txt").exists()  # replaced whole
    scans = read_sequence(export_dir)
    sizes = []
    for k in (5, 30, 55):
        cloud, own = merged.read_scan(k), scans.read_scan(k)
        near = np.hypot(own[:, 0], own[:, 1]) <= params.radius
        distance, _ = cKDTree(cloud[:, :3]).query(own[near, :3])
        assert distance.max() <= params.voxel * np.sqrt(3) + 1e-6
        sizes.append((len(cloud), len(own)))
    assert all(len_merged <= params.max_points for len_merged, _ in sizes)
    assert all(len_merged > 1.5 * len_own for len_merged, len_own in sizes), sizes


def test_the_default_export_holds_the_kind_of_cloud_the_map_described(exported, tmp_path) -> None:
    """``cloud="auto"``: what the map's run.json says its descriptors were made from (an OS-16's
    merged sub-maps here, or a dense sensor's scans), else the map config's rule on the first scan;
    merged clouds follow the map's ``submaps.merge_points``, so a model trained on the export is
    given in ``slam-pr map`` the clouds it was trained on."""
    import json

    import yaml

    from slam_pr.horto_export import export_horto, read_export_info
    from slam_pr.mapping.config import MapConfig

    sim, map_dir, export_dir = exported
    run = json.loads((map_dir / "run.json").read_text())
    assert run["descriptor_input"] == "merged"  # auto: an OS-16 scan holds under submaps.sparse_scan_points
    stamps, poses = read_tum(map_dir / "trajectory.tum")

    def export(name: str, run_json: dict | None, config: MapConfig | None):
        part = tmp_path / name
        part.mkdir()
        write_tum(part / "trajectory.tum", stamps[:8], poses[:8])
        shutil.copy(map_dir / "segments.json", part)
        if run_json is not None:
            (part / "run.json").write_text(json.dumps(run_json))
        if config is not None:
            (part / "config.yaml").write_text(yaml.safe_dump(config.model_dump(mode="json")))
        seq = export_horto(sim.bag, part, tmp_path / f"{name}_export", skip_bad=True)
        return read_export_info(seq), seq

    info, seq = export("as_run", run, MapConfig(submaps={"merge_points": 20_000}))
    assert info["cloud"] == "merged" and info["merge"]["max_points"] == 20_000
    own = read_sequence(export_dir)
    assert all(len(own.read_scan(k)) < len(seq.read_scan(k)) <= 20_000 for k in range(8))
    assert export("scan_run", {**run, "descriptor_input": "scan"}, None)[0]["cloud"] == "scan"
    # a map that does not record it (older runs): its config, then auto's rule on the first scan
    assert export("config", {}, MapConfig(submaps={"descriptor_input": "scan"}))[0]["cloud"] == "scan"
    assert export("rule", None, None)[0]["cloud"] == "merged"
    dense = MapConfig(submaps={"sparse_scan_points": 5_000})  # an OS-16 scan counts as dense under it
    assert export("dense_rule", None, dense)[0]["cloud"] == "scan"
    (tmp_path / "broken").mkdir()
    write_tum(tmp_path / "broken" / "trajectory.tum", stamps[:8], poses[:8])
    (tmp_path / "broken" / "run.json").write_text("{ cut short")
    with pytest.raises(InputError, match=r"run.json: unreadable .*--cloud scan or merged"):
        export_horto(sim.bag, tmp_path / "broken", tmp_path / "broken_export", skip_bad=True)
    assert not (tmp_path / "broken_export").exists()


def test_geojson_segments_label_the_export_by_the_bags_gnss(exported, tmp_path) -> None:
    """The same rows drawn in WGS84 and placed by the bag's RTK fixes label the scans as the
    simulator's true poses do, but for a scan at a boundary: closer than the world polygons
    placed through the first ``/ground_truth`` pose, which carry the trajectory's residual
    error (measured: 1 scan of 342 against 13)."""
    from slam_pr.horto_export import export_horto, read_export_info

    sim, map_dir, export_dir = exported
    seq = export_horto(sim.bag, map_dir, tmp_path / "export", cloud="scan",
                       segments_file=sim.out_dir / "segments.geojson")
    assert read_export_info(seq)["labels"].endswith("segments.geojson, placed by /gnss")
    true = read_sequence(sim.out_dir / "horto").labels
    wrong, wrong_by_first_pose = np.sum(seq.labels != true), np.sum(read_sequence(export_dir).labels != true)
    assert len(np.unique(seq.labels)) == 3 and wrong <= 0.01 * len(seq) and wrong <= wrong_by_first_pose


def test_the_export_takes_the_gnss_fixes_on_the_maps_clock(exported, tmp_path) -> None:
    """Fixes stamped 2 s late: with the map's ``gnss.time_offset_s: 2`` the export labels the
    scans and writes ``gps.txt`` as from the bag as recorded; without it the labels and fixes
    come from 3 m of row away (1.5 m/s)."""
    import shutil

    import yaml

    from slam_pr.horto_export import export_horto, read_export_info
    from tests.conftest import shifted_gnss_bag

    sim, map_dir, _ = exported
    late = shifted_gnss_bag(sim.bag, tmp_path / "late.bag", 2.0)
    geojson = sim.out_dir / "segments.geojson"
    as_recorded = export_horto(sim.bag, map_dir, tmp_path / "as_recorded", cloud="scan", segments_file=geojson)
    told_map = shutil.copytree(map_dir, tmp_path / "map")
    config = yaml.safe_load((told_map / "config.yaml").read_text())
    config["gnss"]["time_offset_s"] = 2.0
    (told_map / "config.yaml").write_text(yaml.safe_dump(config))
    told = export_horto(late, told_map, tmp_path / "told", cloud="scan", segments_file=geojson)
    untold = export_horto(late, map_dir, tmp_path / "untold", cloud="scan", segments_file=geojson)
    assert np.array_equal(told.labels, as_recorded.labels)
    assert np.allclose(told.gps, as_recorded.gps, equal_nan=True)
    assert np.sum(untold.labels != as_recorded.labels) >= 5
    assert read_export_info(told)["gps"]["time_offset_s"] == 2.0
    assert np.nanmedian(np.linalg.norm((untold.gps - as_recorded.gps)[:, :2], axis=1)) > 1.0


def test_cli_errors_are_one_line_and_an_export_is_never_destroyed(exported, tmp_path, slam_pr_cli) -> None:
    sim, map_dir, export_dir = exported
    # a folder that is not a map
    res = slam_pr_cli("export", str(sim.bag), "--map", str(tmp_path), "--out", str(tmp_path / "x"), "-q", cwd=tmp_path)
    assert res.returncode == 1 and "trajectory.tum" in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr

    # a map of another bag: same scans, stamps 1 ns off
    other = tmp_path / "other_map"
    other.mkdir()
    stamps, poses = read_tum(map_dir / "trajectory.tum")
    write_tum(other / "trajectory.tum", stamps + 1, poses)
    res = slam_pr_cli("export", str(sim.bag), "--map", str(other), "--out", str(tmp_path / "y"), "-q", cwd=tmp_path)
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert str(other / "trajectory.tum") in res.stderr and str(sim.bag) in res.stderr
    assert not (tmp_path / "y").exists()

    # an existing export stays as it was without --overwrite ...
    before = {p: p.stat().st_mtime_ns for p in export_dir.rglob("*")}
    res = slam_pr_cli("export", str(sim.bag), "--map", str(map_dir), "--out", str(export_dir), "-q", cwd=tmp_path)
    assert res.returncode == 1 and "not empty" in res.stderr and "--overwrite" in res.stderr
    assert {p: p.stat().st_mtime_ns for p in export_dir.rglob("*")} == before
    # ... also when asked of slam-pr map, which refuses before it maps
    res = slam_pr_cli("map", str(sim.bag), "--out", str(tmp_path / "map2"), "--export-horto", str(export_dir), "-q",
                      cwd=tmp_path)
    assert res.returncode == 1 and "not empty" in res.stderr and not (tmp_path / "map2").exists()
    assert {p: p.stat().st_mtime_ns for p in export_dir.rglob("*")} == before
    # ... and so does the map when an export would replace it
    res = slam_pr_cli("export", str(sim.bag), "--map", str(map_dir), "--out", str(map_dir.parent), "--overwrite", "-q",
                      cwd=tmp_path)
    assert res.returncode == 1 and "replace" in res.stderr and (map_dir / "trajectory.tum").is_file()


def test_the_export_command_derives_segments_from_the_trajectory_without_a_file(exported, tmp_path) -> None:
    from typer.testing import CliRunner

    from slam_pr.cli import app
    from slam_pr.horto_export import read_export_info
    from slam_pr.segments import Segments

    sim, map_dir, _ = exported
    bare = tmp_path / "map"
    bare.mkdir()
    for name in ("trajectory.tum", "config.yaml"):
        shutil.copy(map_dir / name, bare)
    res = CliRunner().invoke(app, ["export", str(sim.bag), "--map", str(bare), "--out", str(tmp_path / "out"), "-q",
                                   "--cloud", "scan"])
    assert res.exit_code == 0, res.output
    seq = read_sequence(tmp_path / "out")
    assert read_export_info(seq)["labels"] == "derived from the trajectory"
    segments = Segments.load(map_dir / "segments.json")
    truth = segments.label(seq.positions[:, :2])
    row = next(s.id for s in segments if s.kind == "row")
    (in_row,) = np.unique(seq.labels[truth == row])  # the row drives are one derived row
    # The far headland, where the robot turns (the other one it only starts and ends in, driving
    # straight on, so the derived row reaches into it): most of it is another derived segment.
    far = np.bincount(truth[(truth != row) & (truth >= 0)]).argmax()
    turn = np.bincount(seq.labels[(truth == far) & (seq.labels >= 0)]).argmax()
    assert in_row >= 0 and turn != in_row


def test_gps_txt_interpolates_5_hz_fixes_to_the_scans_between_them(monkeypatch) -> None:
    """Exact fixes at 5 Hz and 10 Hz scans 30 ms after every fix's stamp and between two: each
    scan gets the position at its own stamp, not that of a fix up to 0.1 s (13 cm) away."""
    import slam_pr.io.reference as reference
    from slam_pr.horto_export import _gps

    fix_ns = np.arange(50, dtype=np.int64) * 200_000_000
    north = 1.3 * fix_ns * 1e-9  # 1.3 m/s due north
    lat = 52.0 + north / 6_371_000.0 * 180.0 / np.pi
    n = len(fix_ns)
    records = reference.GnssRecords(fix_ns, lat, np.full(n, 5.0), np.zeros(n), np.zeros((n, 3, 3)),
                                    np.zeros(n, np.uint8), np.zeros(n, np.int8))
    monkeypatch.setattr(reference, "read_navsatfix", lambda reader, topic: records)

    class Reader:
        topics = {"/gnss": "sensor_msgs/msg/NavSatFix"}

    scans = 30_000_000 + np.arange(95, dtype=np.int64) * 100_000_000
    gps, _ = _gps(Reader(), "/gnss", scans)
    at_fixes, _ = _gps(Reader(), "/gnss", fix_ns)  # the fixes themselves, in ENU
    assert np.ptp(np.diff(at_fixes[:, 1])) < 1e-4  # 26 cm north between fixes, steadily
    np.testing.assert_allclose(gps[:, 1], np.interp(scans, fix_ns, at_fixes[:, 1]), atol=1e-6)
    assert np.abs(gps[:, 1] - at_fixes[(scans + 100_000_000) // 200_000_000, 1]).max() > 0.08  # nearest: 0.07 s, 9 cm


def test_gps_from_a_single_fix_is_that_fix_near_it_and_nan_beyond() -> None:
    from slam_pr.io.gnss import positions_at

    gps = positions_at(np.array([10**9]), np.array([[1.0, 2.0, 3.0]]), np.array([9, 12, 20]) * 10**8, 500_000_000)
    np.testing.assert_array_equal(gps[:2], [[1.0, 2.0, 3.0]] * 2)
    assert np.isnan(gps[2]).all()


def test_gps_txt_has_no_stale_fix_for_a_scan_in_an_outage(monkeypatch) -> None:
    """A scan more than 0.5 s from every fix gets NaN, not the last fix before the outage."""
    import slam_pr.io.reference as reference
    from slam_pr.horto_export import _gps

    stamps = np.array([0, 1, 2, 10, 11], dtype=np.int64) * 10**9  # fixes at 1 Hz, none for 8 s
    n = len(stamps)
    records = reference.GnssRecords(stamps, 52.0 + 1e-5 * np.arange(n), np.full(n, 5.0), np.zeros(n),
                                    np.zeros((n, 3, 3)), np.zeros(n, np.uint8), np.zeros(n, np.int8))
    monkeypatch.setattr(reference, "read_navsatfix", lambda reader, topic: records)

    class Reader:
        topics = {"/gnss": "sensor_msgs/msg/NavSatFix"}

    scans = np.array([0.1, 2.4, 5.0, 9.6, 11.2]) * 1e9
    gps, datum = _gps(Reader(), "/gnss", scans.astype(np.int64))
    assert np.isnan(gps[2]).all() and not np.isnan(gps[[0, 1, 3, 4], :2]).any()
    assert gps[3, 1] > gps[1, 1]  # 9.6 s takes the fix at 10 s (further north), not the one at 2 s
    assert datum["lat"] == 52.0
