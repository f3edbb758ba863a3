"""Rows and headlands from the trajectory: synthetic serpentine drives with odometry drift."""

from __future__ import annotations

import numpy as np
import pytest

from pr_model.horto import OUTSIDE
from slam_pr.errors import ConfigError
from slam_pr.config_io import load_model
from slam_pr.mapping.row_segmenter import RowSegmenter, RowSegmenterParams

ROW, OVERSHOOT, TURN, TURN_END = 0, 1, 2, 3  # what a keypose of the true path lies on


def _arc(start, heading, radius, sweep, ds=0.02):
    """Points of a circular arc from ``start`` (left for sweep > 0) and the heading at its end."""
    turn = np.sign(sweep)
    centre = start + radius * turn * np.array([-np.sin(heading), np.cos(heading)])
    a = heading - turn * np.pi / 2 + np.linspace(0.0, sweep, max(2, int(abs(sweep) * radius / ds)))
    return centre + radius * np.stack([np.cos(a), np.sin(a)], 1), heading + sweep


def _line(a, b, ds=0.02):
    return a + np.linspace(0.0, 1.0, max(2, int(np.linalg.norm(b - a) / ds)))[:, None] * (b - a)


def serpentine(rows=4, length=40.0, spacing=3.5, laps=2, bulb_radius=1.75, overshoot=1.0):
    """Dense true path of a serpentine drive: (M, 2) points and per point (kind, row, end).

    ``kind`` is ROW inside a row (x in [0, length]), OVERSHOOT on the straight beyond its ends,
    TURN in a turn and TURN_END in a turn but within 0.5 m of a row's line (just starting or
    ending it: geometrically still the row). Lap 1 drives rows 0..R-1 alternating direction;
    lap 2 drives them back R-1..0, so each row is driven both ways. Adjacent rows are joined by a semicircle, the lap boundary (the same row
    again) by a bulb: out by 60 degrees, round by 300, back by 60 (that closes on the same line)."""
    order = [r for lap in range(laps) for r in (range(rows) if lap % 2 == 0 else range(rows - 1, -1, -1))]
    drives = [(r, 1 if k % 2 == 0 else -1) for k, r in enumerate(order)]
    pts, kind, row, end = [], [], [], []

    def put(p, k, r=-1, e=0):
        pts.append(p)
        kind.append(np.full(len(p), k))
        row.append(np.full(len(p), r))
        end.append(np.full(len(p), e))

    put(_line(np.array([-overshoot - 3.0, 0.0]), np.array([-overshoot, 0.0])), OVERSHOOT)
    for k, (r, d) in enumerate(drives):
        y = r * spacing
        a = np.array([-overshoot if d > 0 else length + overshoot, y])
        b = np.array([length + overshoot if d > 0 else -overshoot, y])
        enter, leave = np.array([0.0 if d > 0 else length, y]), np.array([length if d > 0 else 0.0, y])
        put(_line(a, enter), OVERSHOOT)
        put(_line(enter, leave), ROW, r)
        put(_line(leave, b), OVERSHOOT)
        if k + 1 == len(drives):
            break
        heading = 0.0 if d > 0 else np.pi
        left = (drives[k + 1][0] - r) * spacing * d  # lateral offset to the left of travel
        if left != 0:
            arc, _ = _arc(b, heading, abs(left) / 2, np.sign(left) * np.pi)
            put(arc, TURN, e=d)
        else:
            beta = np.pi / 3
            a1, h = _arc(b, heading, bulb_radius, -beta)
            a2, h = _arc(a1[-1], h, bulb_radius, np.pi + 2 * beta)
            a3, _ = _arc(a2[-1], h, bulb_radius, -beta)
            put(np.concatenate([a1, a2, a3]), TURN, e=d)
    xy, kind, row, end = (np.concatenate(v) for v in (pts, kind, row, end))
    off_rows = np.abs(xy[:, 1:2] - np.arange(rows)[None, :] * spacing).min(axis=1)
    kind[(kind == TURN) & (off_rows < 0.5)] = TURN_END
    return xy, kind, row, end


def keyposes(path, every=2.5, offset=0.6, site_deg=35.0, drift_deg=1.0, scale=1.004, noise=0.03, seed=0):
    """Keyposes every ``every`` m of the true path, as drifting odometry sees them in a map frame
    rotated by ``site_deg``: the heading error grows to ``drift_deg`` over the drive, distances
    are off by ``scale``, and each position has ``noise`` m of jitter."""
    xy, kind, row, end = path
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    at = np.arange(offset, s[-1], every)
    j = np.searchsorted(s, at).clip(0, len(s) - 1)
    true = np.stack([np.interp(at, s, xy[:, 0]), np.interp(at, s, xy[:, 1])], 1)
    rng = np.random.default_rng(seed)
    steps = np.diff(true, axis=0) * scale
    err = np.radians(drift_deg) * at[1:] / at[-1]
    c, sn = np.cos(err), np.sin(err)
    steps = np.stack([c * steps[:, 0] - sn * steps[:, 1], sn * steps[:, 0] + c * steps[:, 1]], 1)
    odom = np.concatenate([true[:1], true[:1] + np.cumsum(steps, axis=0)]) + rng.normal(0, noise, true.shape)
    th = np.radians(site_deg)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    odom = odom @ rot.T + np.array([120.0, -45.0])
    yaw = np.arctan2(*np.gradient(odom, axis=0)[:, ::-1].T)
    poses = np.tile(np.eye(4), (len(odom), 1, 1))
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    poses[:, :2, 3] = odom
    poses[:, 2, 3] = 0.3 * np.sin(at / 17.0)
    return poses, kind[j], row[j], end[j]


def _mod_pi_diff_deg(a_rad, b_deg):
    d = (np.degrees(a_rad) - b_deg) % 180.0
    return min(d, 180.0 - d)


CASES = {
    "4 rows x 40 m at 35 deg": dict(path=dict(rows=4, length=40.0), site_deg=35.0),
    "3 rows x 50 m across 0 deg, wide bulb": dict(path=dict(rows=3, length=50.0, bulb_radius=3.0), site_deg=-0.3),
    "4 rows x 30 m at 120 deg, reversed drift": dict(path=dict(rows=4, length=30.0), site_deg=120.0, drift_deg=-1.0),
}


@pytest.fixture(scope="module", params=list(CASES), ids=list(CASES))
def driven(request):
    """A serpentine drive fed keypose by keypose, with labels and settledness after each add."""
    case = CASES[request.param]
    poses, kind, row, end = keyposes(serpentine(**case["path"]), site_deg=case["site_deg"],
                                     drift_deg=case.get("drift_deg", 1.0))
    seg = RowSegmenter()
    at_settling = np.full(len(poses), -99)
    for k, pose in enumerate(poses):
        seg.add(pose)
        labels = seg.labels()
        for i in np.flatnonzero(at_settling == -99):
            if seg.is_settled(int(i)):
                at_settling[i] = labels[i]
    return dict(seg=seg, poses=poses, kind=kind, row=row, end=end, site_deg=case["site_deg"], settled=at_settling)


def test_rows_get_one_id_each_across_laps_and_directions(driven):
    labels, kind, row = driven["seg"].labels(), driven["kind"], driven["row"]
    ids = {}
    for r in np.unique(row[kind == ROW]):
        got = np.unique(labels[(kind == ROW) & (row == r)])
        assert len(got) == 1 and got[0] != OUTSIDE, f"row {r}: labels {got}"
        ids[r] = int(got[0])
    assert len(set(ids.values())) == len(ids), f"rows share ids: {ids}"


def test_turns_are_headlands_one_per_end(driven):
    labels, kind, end = driven["seg"].labels(), driven["kind"], driven["end"]
    row_ids = set(labels[kind == ROW].tolist())
    by_end = {e: np.unique(labels[(kind == TURN) & (end == e)]) for e in (1, -1)}
    for e, got in by_end.items():
        assert len(got) == 1 and got[0] != OUTSIDE and got[0] not in row_ids, f"end {e}: {got}"
    assert by_end[1][0] != by_end[-1][0]
    names = {s.id: (s.kind, s.name) for s in driven["seg"].segments()}
    assert names[int(by_end[1][0])] == ("headland", "headland_far")  # the first drive heads for +x
    assert names[int(by_end[-1][0])] == ("headland", "headland_near")
    # nothing is left outside; ids are issued in order of discovery from 0
    assert (labels != OUTSIDE).all()
    assert labels[0] == 0 and sorted(names) == list(range(len(names)))


def test_heading_recovered(driven):
    assert _mod_pi_diff_deg(driven["seg"].heading, driven["site_deg"]) < 2.0


def test_settled_labels_are_final(driven):
    """A keypose's label when it first counts as settled is the label it ends with (rows and turns)."""
    labels, settled, kind = driven["seg"].labels(), driven["settled"], driven["kind"]
    seen = settled != -99
    assert seen[kind == ROW].mean() > 0.95  # nearly every row keypose settles before the drive ends
    changed = seen & (settled != labels)
    assert not changed.any(), np.flatnonzero(changed)


def test_polygons_hold_their_keyposes(driven):
    seg, poses, kind = driven["seg"], driven["poses"], driven["kind"]
    segments = seg.segments()
    assert segments.frame == "map"
    assert {s.kind for s in segments} == {"row", "headland"}
    by_polygon = segments.label(poses[:, :2, 3])
    labels = seg.labels()
    agree = by_polygon == labels
    assert agree[kind == ROW].all()
    assert agree.mean() > 0.95, f"{agree.mean():.3f}"
    # rectangles along the rows: HORTO-3DLM boxes can hold them
    boxes = segments.to_row_boxes(poses[:, :3, 3])
    assert len(boxes.boxes) == len(segments)
    assert segments.to_dict()["segments"]


def test_diagonal_approach_then_rows():
    """A 30 m straight approach at 50 degrees to the rows is the first long run, so the first
    heading is wrong; the rows then outvote it, and the approach ends up headland, not a row."""
    xy, kind, row, end = serpentine(rows=4, length=40.0)
    a = np.radians(230.0)
    start = xy[0] + 30.0 * np.array([np.cos(a), np.sin(a)])
    approach = _line(start, xy[0])
    path = (np.concatenate([approach, xy]), np.concatenate([np.full(len(approach), -1), kind]),
            np.concatenate([np.full(len(approach), -1), row]), np.concatenate([np.zeros(len(approach), int), end]))
    poses, kind, row, end = keyposes(path, site_deg=35.0)
    seg = RowSegmenter()
    headings = []
    for pose in poses:
        seg.add(pose)
        headings.append(seg.heading)
    assert _mod_pi_diff_deg(next(h for h in headings if h is not None), 35.0 + 50.0) < 2.0
    assert _mod_pi_diff_deg(seg.heading, 35.0) < 2.0
    labels = seg.labels()
    rows = [np.unique(labels[(kind == ROW) & (row == r)]) for r in range(4)]
    assert all(len(r) == 1 for r in rows) and len({int(r[0]) for r in rows}) == 4
    kinds = {s.id: s.kind for s in seg.segments()}
    assert sorted(kinds.values()).count("row") == 4
    assert {kinds[int(v)] for v in labels[kind == -1]} == {"headland"}


def test_half_row_then_more():
    """Only the first half of the first row: one row, no crash; settles once the run is long."""
    poses, kind, _, _ = keyposes(serpentine(rows=1, length=40.0, laps=1), site_deg=35.0)
    s = np.arange(len(poses)) * 2.5 + 0.6
    poses = poses[s <= 24.0]
    seg = RowSegmenter()
    assert seg.labels().shape == (0,) and seg.heading is None and len(seg.segments()) == 0
    for k, pose in enumerate(poses[:3]):  # 5 m: not a row yet
        seg.add(pose)
        assert (seg.labels() == OUTSIDE).all() and not seg.is_settled(k)
    assert seg.heading is None and len(seg.segments()) == 0
    for pose in poses[3:]:
        seg.add(pose)
    labels = seg.labels()
    assert labels.dtype == np.int64 and (labels == 0).all()
    assert [seg.is_settled(k) for k in range(len(poses))] == [True] * (len(poses) - 2) + [False, False]  # open end
    assert not seg.is_settled(len(poses)) and not seg.is_settled(-1)
    assert _mod_pi_diff_deg(seg.heading, 35.0) < 2.0
    segments = seg.segments()
    assert [s.kind for s in segments] == ["row"]
    assert (segments.label(poses[:, :2, 3]) == 0).all()


def test_standing_still_and_bad_input():
    seg = RowSegmenter()
    pose = np.eye(4)
    for _ in range(5):
        seg.add(pose)  # at rest: no direction, no row
    assert (seg.labels() == OUTSIDE).all() and seg.heading is None
    with pytest.raises(ValueError):
        seg.add(np.eye(3))
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError):
        seg.add(bad)


def test_params_are_strict():
    assert RowSegmenterParams().min_row_length == 8.0
    with pytest.raises(ConfigError):
        load_model(RowSegmenterParams, {"min_row_lenght": 8.0})
    with pytest.raises(ConfigError):
        load_model(RowSegmenterParams, {"heading_tolerance": 60.0})
