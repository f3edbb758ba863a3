"""Rows and headlands derived from the trajectory while it is driven (no segments file).

SPVSoAP3D accepts a loop candidate only within one segment: an orchard row or a headland. Without
a segments file the segments come from the keypose path itself, in the odometry map frame:

1. **Heading.** The path is cut into straight runs: a run grows while each step (keypose to
   keypose) stays within ``straight_tolerance`` of the run's chord so far. Runs whose chord is at
   least ``min_row_length`` long vote for the row heading: the length-weighted circular mean of
   their doubled chord angles (so east- and west-bound drives agree), over the largest group of
   runs within ``heading_tolerance`` of one another, so a long straight drive across a headland
   does not pull it. The along-row axis keeps the sign it first had (towards where the first row
   drive went), so the two ends never swap when the heading wobbles across 0/180 degrees.
2. **Traversals.** Each step is along the rows (either way, within ``heading_tolerance`` of the
   heading) or not. A maximal sequence of steps along the rows in one direction spanning at least
   ``min_row_length`` along the row axis is a row traversal. Its keyposes are those of the
   sequence less up to two at either end that already bend into a turn (off the line through
   their next few neighbours by more than a quarter of ``lateral_tolerance``; the trajectory's
   own first and last keyposes are never trimmed).
3. **Rows.** Traversals are taken in the order driven; each joins the known row whose centre is
   nearest in lateral offset (perpendicular to the heading) when within ``lateral_tolerance``, or
   starts a new row. Row centres are map-frame points (the centroid of the row's keyposes), so
   their lateral offsets follow a revised heading.
4. **Headlands.** The keyposes between two traversals of opposite direction form a turn; when it
   reaches within ``end_margin`` of the rows' end it is headland of that end (beyond the rows'
   largest along-coordinate one headland, beyond the smallest the other). Any other keypose in no
   traversal takes the row whose rectangle holds it, else the headland of the end it lies beyond,
   else (beside the rows, between their ends) ``OUTSIDE``.

**Ids** are issued in order of first discovery (the first keypose of the row or headland), rows
and headlands from one counter, and kept once issued: a later traversal of a known row gets that
row's id. Labels of earlier keyposes can still change while the heading estimate settles or the
rows' extents grow (a keypose near a row end may move between row and headland); a row that loses
every traversal (only possible after a large heading revision) retires its id. Before the first
row traversal is seen (``min_row_length`` of straight path) there is no heading and every label is
``OUTSIDE``. Names: ``row_1``, ``row_2``, ... in id order (discovery); ``headland_far`` at the
end the first row drive went towards, ``headland_near`` at the other.

Poses' orientations are not used: the direction of motion (keypose to keypose) is, so a sensor
mounted backwards or yawed changes nothing. Heights are ignored.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from pr_model.horto import OUTSIDE
from slam_pr.config_io import StrictModel
from slam_pr.segments import Segment, Segments

MIN_STEP = 0.05  # m: a shorter step (robot at rest) has no direction of its own
EDGE = 0.1  # m: polygons reach this far past the keyposes that define them


class RowSegmenterParams(StrictModel):
    """How rows and headlands are found in the keypose path (see the module docstring)."""

    min_row_length: float = Field(
        8.0, gt=0.5, le=500.0, description="m along the row axis of straight drive that makes a row traversal"
    )
    heading_tolerance: float = Field(
        20.0, gt=0.0, lt=45.0, description="deg: a step this close to the row heading (either way) is along the row"
    )
    straight_tolerance: float = Field(
        15.0, gt=0.0, lt=90.0, description="deg: a step further than this from its straight run's chord ends the run"
    )
    lateral_tolerance: float = Field(
        1.0,
        gt=0.0,
        le=10.0,
        description="m: traversals whose lateral offsets (across the rows) differ by at most this are one row; "
        "a third to a half of the row spacing",
    )
    end_margin: float = Field(
        5.0,
        ge=0.0,
        le=100.0,
        description="m: a turn between opposite traversals is headland if it reaches within this of the rows' end",
    )
    headland_depth: float = Field(
        5.0, gt=0.0, le=100.0, description="m: least depth of a headland polygon beyond the row ends"
    )


@dataclass
class _Traversal:
    first: int  # first keypose labelled with it
    last: int  # last keypose labelled with it (inclusive)
    direction: int  # +1 along the axis, -1 against it


class RowSegmenter:
    """Segments of a serpentine drive through rows, from the keyposes as they come.

    ``add(pose)`` per keypose (O(1)); ``labels()`` recomputes what changed since the last call
    (O(K) numpy work plus O(traversals x rows) in Python) and returns every keypose's segment id.
    """

    def __init__(self, params: RowSegmenterParams | None = None) -> None:
        self.params = params if params is not None else RowSegmenterParams()
        self._xy = np.zeros((64, 2))
        self._n = 0
        # straight runs for the heading: the open run's anchor and last keypose; closed long runs
        self._anchor = 0
        self._last = 0
        self._runs: list[tuple[float, float, int]] = []  # (chord angle, chord length, anchor)
        self._axis: np.ndarray | None = None  # unit vector along the rows, sign kept
        # issued segments
        self._next_id = 0
        self._row_centres: dict[int, np.ndarray] = {}  # row id -> map-frame centre, in issue order
        self._headland_ids: dict[int, int] = {}  # end (+1 far, -1 near) -> id
        self._dirty = True
        self._refresh()

    # -- input -----------------------------------------------------------------------------
    def add(self, pose: np.ndarray) -> None:
        """Add the next keypose: (4, 4) T_map_keypose."""
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4):
            raise ValueError(f"a keypose must be a 4x4 matrix, got shape {pose.shape}")
        xy = pose[:2, 3]
        if not np.isfinite(xy).all():
            raise ValueError("keypose position is not finite")
        if self._n == len(self._xy):
            self._xy = np.concatenate([self._xy, np.zeros_like(self._xy)])
        k = self._n
        self._xy[k] = xy
        self._n += 1
        self._extend_run(k)
        self._dirty = True

    def __len__(self) -> int:
        return self._n

    def _extend_run(self, k: int) -> None:
        if k == 0:
            self._anchor = self._last = 0
            return
        xy = self._xy
        step = xy[k] - xy[k - 1]
        chord = xy[self._last] - xy[self._anchor]
        if np.hypot(*step) < MIN_STEP or np.hypot(*chord) < MIN_STEP:
            self._last = k
            return
        cos = float(step @ chord) / (np.hypot(*step) * np.hypot(*chord))
        if cos >= np.cos(np.radians(self.params.straight_tolerance)):
            self._last = k
            return
        self._close_run()
        self._anchor, self._last = k - 1, k

    def _close_run(self) -> None:
        run = self._run_chord(self._anchor, self._last)
        if run is not None:
            self._runs.append(run)

    def _run_chord(self, a: int, b: int) -> tuple[float, float, int] | None:
        chord = self._xy[b] - self._xy[a]
        length = float(np.hypot(*chord))
        if length < self.params.min_row_length:
            return None
        return float(np.arctan2(chord[1], chord[0])), length, a

    # -- output ----------------------------------------------------------------------------
    @property
    def heading(self) -> float | None:
        """Row heading in radians in [0, pi) in the map frame; None until a row is seen."""
        self._refresh()
        if self._axis is None:
            return None
        return float(np.arctan2(self._axis[1], self._axis[0]) % np.pi)

    @property
    def axis(self) -> np.ndarray | None:
        """(2,) unit vector along the rows, pointing to ``headland_far``; None until a row is seen."""
        self._refresh()
        return None if self._axis is None else self._axis.copy()

    def labels(self) -> np.ndarray:
        """(K,) int64 segment id of every keypose so far, ``OUTSIDE`` (-1) where none applies."""
        self._refresh()
        return self._labels.copy()

    def is_settled(self, k: int) -> bool:
        """Whether keypose ``k``'s label is final enough to query with: it lies in a row traversal
        and not at its still-open end, or it lies in no traversal and can no longer become part of
        one, and the trajectory has gone on from it (a row traversal follows, or
        ``2 * min_row_length`` m of path). Rows' extents can still grow afterwards, which may
        move a keypose near a row end between row and headland."""
        self._refresh()
        n = self._n
        if self._axis is None or not 0 <= k < min(n - 1, self._open_from):
            return False
        if self._member[k] >= 0:
            return True
        return bool(self._gap_closed[k] or self._path[-1] - self._path[k] >= 2 * self.params.min_row_length)

    def segments(self) -> Segments:
        """The discovered rows and headlands as rectangles along the heading in the map frame
        (headlands first, so a row wins where they overlap). Empty until a row is seen."""
        self._refresh()
        g = self._geom
        if g is None:
            return Segments([], frame="map", meta={"source": "trajectory"})
        o, u, nrm = g["origin"], g["axis"], g["normal"]

        def polygon(a0: float, a1: float, t0: float, t1: float) -> np.ndarray:
            st = np.array([[a0, t0], [a1, t0], [a1, t1], [a0, t1]])
            return o + st[:, :1] * u + st[:, 1:] * nrm

        s, t = g["s"], g["t"]
        s_lo, s_hi, t_lo, t_hi = g["block"]
        depth = self.params.headland_depth
        out: list[Segment] = []
        for end, sid in sorted(self._headland_ids.items(), key=lambda item: item[1]):
            kp = self._labels == sid
            if end > 0:
                inner = min(s_hi, s[kp].min() - EDGE) if kp.any() else s_hi
                outer = max(s_hi + depth, s[kp].max() + EDGE) if kp.any() else s_hi + depth
                a0, a1 = inner, outer
            else:
                inner = max(s_lo, s[kp].max() + EDGE) if kp.any() else s_lo
                outer = min(s_lo - depth, s[kp].min() - EDGE) if kp.any() else s_lo - depth
                a0, a1 = outer, inner
            b0 = min(t_lo, t[kp].min() - EDGE) if kp.any() else t_lo
            b1 = max(t_hi, t[kp].max() + EDGE) if kp.any() else t_hi
            name = "headland_far" if end > 0 else "headland_near"
            out.append(Segment(sid, name, "headland", polygon(a0, a1, b0, b1)))
        heading = float(np.arctan2(u[1], u[0]))
        for number, (rid, (a0, a1, b0, b1)) in enumerate(g["rows"].items(), start=1):
            out.append(Segment(rid, f"row_{number}", "row", polygon(a0, a1, b0, b1), heading=heading))
        meta = {"source": "trajectory", "heading_deg": round(float(np.degrees(heading)), 3)}
        return Segments(out, frame="map", meta=meta)

    # -- the work ----------------------------------------------------------------------------
    def _refresh(self) -> None:
        if self._dirty:
            self._recompute()
            self._dirty = False

    def _estimate_axis(self) -> np.ndarray | None:
        runs = list(self._runs)
        if self._n:
            open_run = self._run_chord(self._anchor, self._last)
            if open_run is not None:
                runs.append(open_run)
        if not runs:
            return None
        angle, weight, anchor = (np.array(v) for v in zip(*runs))
        phi = np.exp(2j * angle)  # doubled angles: a row driven either way votes the same
        tol = np.cos(2 * np.radians(self.params.heading_tolerance))
        near = (phi[:, None] * phi[None, :].conj()).real >= tol  # within tolerance of each other
        chosen = near[np.argmax(near @ weight)]
        for _ in range(2):  # mean of the largest group, then of the runs near that mean
            mean = np.sum(weight[chosen] * phi[chosen])
            near_mean = (phi * np.conj(mean / max(abs(mean), 1e-12))).real >= tol
            if not near_mean.any():
                break
            chosen = near_mean
        mean = np.sum(weight[chosen] * phi[chosen])
        h = 0.5 * np.angle(mean)
        axis = np.array([np.cos(h), np.sin(h)])
        if self._axis is not None:
            reference = self._axis
        else:  # the first row drive goes towards the far end
            first = int(np.argmin(np.where(chosen, anchor, np.inf)))
            reference = np.array([np.cos(angle[first]), np.sin(angle[first])])
        return axis if axis @ reference >= 0 else -axis

    def _trim(self, xy: np.ndarray, first: int, last: int, n: int) -> tuple[int, int]:
        """Keyposes ``first..last`` of a sequence along the rows, less up to two at each end that
        already bend into a turn: off the line through their next few neighbours by more than a
        quarter of ``lateral_tolerance``. A local line, so a gently curved row keeps its ends. The
        trajectory's own first and last keyposes are no turn and are kept."""
        limit = self.params.lateral_tolerance / 4
        ends = [first, last]
        for side, inward in ((0, 1), (1, -1)):
            edge = ends[side]
            if edge in (0, n - 1):
                continue
            ref = [edge + inward * m for m in range(2, 6) if first <= edge + inward * m <= last]
            if len(ref) < 2:
                continue
            a, b = xy[ref[0]], xy[ref[-1]]
            d = b - a
            norm = np.hypot(*d)
            if norm < MIN_STEP:
                continue
            normal = np.array([-d[1], d[0]]) / norm
            for m in (1, 0):  # the second keypose off the line takes the first with it
                if abs((xy[edge + inward * m] - a) @ normal) > limit:
                    ends[side] = edge + inward * (m + 1)
                    break
        return ends[0], ends[1]

    def _recompute(self) -> None:
        n = self._n
        p = self.params
        self._labels = np.full(n, OUTSIDE, dtype=np.int64)
        self._member = np.full(n, -1, dtype=np.int64)
        self._gap_closed = np.zeros(n, dtype=bool)
        self._open_from = n
        self._geom: dict | None = None
        xy = self._xy[:n]
        steps = np.diff(xy, axis=0)
        length = np.hypot(steps[:, 0], steps[:, 1])
        self._path = np.concatenate([[0.0], np.cumsum(length)])
        axis = self._estimate_axis()
        if axis is None or n < 2:
            return
        self._axis = axis
        normal = np.array([-axis[1], axis[0]])
        origin = xy[0].copy()
        s, t = (xy - origin) @ axis, (xy - origin) @ normal

        # 1. each step along the rows (+1 / -1) or not (0); a tiny step keeps the previous class
        moving = length >= MIN_STEP
        along = steps @ axis
        cos_tol = np.cos(np.radians(p.heading_tolerance))
        cls = np.where(moving & (along >= cos_tol * length), 1, np.where(moving & (along <= -cos_tol * length), -1, 0))
        if not moving.all():
            last_moving = np.maximum.accumulate(np.where(moving, np.arange(n - 1), -1))
            cls = np.where(last_moving >= 0, cls[np.maximum(last_moving, 0)], 0)

        # 2. sequences of steps in one class; long ones along the rows are traversals
        change = np.flatnonzero(np.diff(cls)) + 1
        starts = np.concatenate([[0], change])
        ends = np.concatenate([change, [n - 1]]) - 1  # inclusive step index; step m joins m and m+1
        seq_cls = cls[starts]
        span = np.abs(s[ends + 1] - s[starts])
        long_enough = (seq_cls != 0) & (span >= p.min_row_length)
        if seq_cls[-1] != 0:  # the sequence still growing
            # short: may yet become a traversal; long: its last two keyposes may yet be trimmed,
            # and its first two too while fewer than six keyposes judge them
            short = not long_enough[-1] or n - 1 < starts[-1] + 5
            self._open_from = int(starts[-1]) if short else n - 2
        traversals: list[_Traversal] = []
        for i, j, c in zip(starts[long_enough], ends[long_enough], seq_cls[long_enough]):
            first, last = self._trim(xy, int(i), int(j) + 1, n)
            free = np.flatnonzero(self._member[first : last + 1] < 0) + first
            if len(free):
                self._member[free] = len(traversals)
                traversals.append(_Traversal(int(free[0]), int(free[-1]), int(c)))
        if not traversals:
            return

        # 3. rows: each traversal joins the nearest known row in lateral offset, or starts one
        keys: list[object] = list(self._row_centres)
        centre_t = [float((self._row_centres[r] - origin) @ normal) for r in keys]
        new_first: dict[object, int] = {}
        tr_row = np.empty(len(traversals), dtype=np.int64)
        for k, tr in enumerate(traversals):
            tc = float(t[tr.first : tr.last + 1].mean())
            offsets = np.abs(np.array(centre_t) - tc) if centre_t else np.zeros(0)
            i = int(np.argmin(offsets)) if len(offsets) else -1
            if i < 0 or offsets[i] > p.lateral_tolerance:
                i = len(keys)
                keys.append(("new", len(new_first)))
                new_first[keys[i]] = tr.first
                centre_t.append(tc)
            tr_row[k] = i
        nk = len(keys)
        traversal_row = np.where(self._member >= 0, tr_row[np.maximum(self._member, 0)], -1)
        on = traversal_row >= 0
        count = np.bincount(traversal_row[on], minlength=nk)
        used = np.flatnonzero(count)
        centre_t = np.bincount(traversal_row[on], weights=t[on], minlength=nk) / np.maximum(count, 1)
        centre_xy = np.stack([np.bincount(traversal_row[on], weights=xy[on, d], minlength=nk) for d in (0, 1)], 1)
        centre_xy /= np.maximum(count, 1)[:, None]
        ext = np.full((nk, 4), np.inf)
        ext[:, 1] = ext[:, 3] = -np.inf
        np.minimum.at(ext[:, 0], traversal_row[on], s[on])
        np.maximum.at(ext[:, 1], traversal_row[on], s[on])
        np.minimum.at(ext[:, 2], traversal_row[on], t[on])
        np.maximum.at(ext[:, 3], traversal_row[on], t[on])

        # row rectangles in the row frame (s along, t across): lateral bands split between rows
        order = used[np.argsort(centre_t[used], kind="stable")]
        ct = centre_t[order]
        half = np.diff(ct) / 2
        rect = np.zeros((nk, 4))
        rect[order, 0] = ext[order, 0] - EDGE
        rect[order, 1] = ext[order, 1] + EDGE
        rect[order[1:], 2] = ct[1:] - half
        rect[order[:-1], 3] = ct[:-1] + half
        outer = (half[0], half[-1]) if len(half) else (p.lateral_tolerance, p.lateral_tolerance)
        rect[order[0], 2] = ct[0] - max(outer[0], ct[0] - ext[order[0], 2] + EDGE)
        rect[order[-1], 3] = ct[-1] + max(outer[1], ext[order[-1], 3] - ct[-1] + EDGE)
        block_s = (float(ext[used, 0].min()), float(ext[used, 1].max()))
        block_t = (float(rect[order[0], 2]), float(rect[order[-1], 3]))

        # 4. keyposes in no traversal: headland turns, else by position
        row_index = traversal_row.copy()
        end_of = np.zeros(n, dtype=np.int64)  # +1 far headland, -1 near, 0 none
        by_position = np.zeros(n, dtype=bool)
        edges = np.diff(np.concatenate([[0], (self._member < 0).astype(np.int8), [0]]))
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1):
            before = self._member[a - 1] if a > 0 else -1
            after = self._member[b + 1] if b + 1 < n else -1
            self._gap_closed[a : b + 1] = after >= 0
            if before >= 0 and (after < 0 or traversals[after].direction == -traversals[before].direction):
                e = traversals[before].direction
                sg = s[a : b + 1]
                reach = sg.max() >= block_s[1] - p.end_margin if e > 0 else sg.min() <= block_s[0] + p.end_margin
                if reach:
                    end_of[a : b + 1] = e
                    continue
            by_position[a : b + 1] = True
        loose = np.flatnonzero(by_position)
        if len(loose):
            sl, tl = s[loose, None], t[loose, None]
            r = rect[used]
            inside = (sl >= r[:, 0]) & (sl <= r[:, 1]) & (tl >= r[:, 2]) & (tl <= r[:, 3])
            hit = inside.any(axis=1)
            last_hit = len(used) - 1 - np.argmax(inside[:, ::-1], axis=1)
            row_index[loose[hit]] = used[last_hit[hit]]
            end_of[loose[~hit & (s[loose] > block_s[1])]] = 1
            end_of[loose[~hit & (s[loose] < block_s[0])]] = -1

        # issue ids to new rows and headlands in order of their first keypose
        fresh: list[tuple[int, str, object]] = [
            (new_first[keys[i]], "row", keys[i]) for i in used if keys[i] in new_first
        ]
        for e in (1, -1):
            if e not in self._headland_ids and np.any(end_of == e):
                fresh.append((int(np.argmax(end_of == e)), "headland", e))
        issued: dict[object, int] = {}
        for _, kind, key in sorted(fresh, key=lambda f: f[0]):
            issued[key] = self._next_id
            self._next_id += 1
            if kind == "headland":
                self._headland_ids[key] = issued[key]
        lut = np.full(nk, OUTSIDE, dtype=np.int64)
        for i in used:
            lut[i] = issued.get(keys[i], keys[i])
        by_id = used[np.argsort(lut[used], kind="stable")]
        self._row_centres = {int(lut[i]): centre_xy[i] for i in by_id}
        self._labels = np.where(row_index >= 0, lut[np.maximum(row_index, 0)], OUTSIDE)
        for e, sid in self._headland_ids.items():
            self._labels[end_of == e] = sid
        self._geom = {
            "origin": origin,
            "axis": axis,
            "normal": normal,
            "s": s,
            "t": t,
            "block": (block_s[0], block_s[1], block_t[0], block_t[1]),
            "rows": {int(lut[i]): tuple(float(v) for v in rect[i]) for i in by_id},
        }


__all__ = ["OUTSIDE", "RowSegmenter", "RowSegmenterParams"]
