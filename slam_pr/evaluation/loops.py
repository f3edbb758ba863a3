"""Loop closures of a run judged against a reference with full poses.

What a ``loops.csv`` row says
    ``query`` and ``match`` are sub-map indices; ``query_scan`` / ``match_scan`` the scans of
    their keyposes (a sub-map's first scan) and ``query_stamp`` / ``match_stamp`` those scans'
    stamps (ns). ``x y z yaw_deg`` is the registered relative pose ``T_match_query``: the query
    keypose in the match keypose's frame (``Loop.T_match_query``, ICP of the query sub-map onto
    the match). Its reference counterpart is ``inv(Q_match) @ Q_query`` with ``Q`` the reference
    poses at the two stamps (nearest stamp within the tolerance).

True loop
    An accepted row whose translation differs from the reference's by at most
    ``FALSE_TRANSLATION_M`` (0.5 m, norm of the difference) and whose yaw differs by at most
    ``FALSE_YAW_DEG`` (2 degrees). Yaw only: ``loops.csv`` stores x, y, z and yaw; the ground is
    near flat. (The same test as ``scripts/bench_map.py``, which imports it from here.)

Precision
    true accepted loops / accepted loops (rows with a reference pose at both stamps).

Recall
    The fraction of *revisit queries* that got at least one true accepted loop. Every sub-map is
    a query; it is a revisit query when the reference puts its keypose within ``revisit_radius_m``
    (default 3 m) of the keypose of a sub-map that started at least ``candidates.exclude_recent``
    m of odometry path earlier (the mapper's own rule for which sub-maps may be matched at all)
    and, when the run kept loops within a segment (``candidates.same_segment``) and left a
    ``segments.json``, in the same segment. Sub-maps and their keyposes are rebuilt from
    ``odometry.tum`` with the run's ``submaps.distance`` and ``submaps.max_scans`` (the rule of
    ``SubmapBuilder``) and checked against ``loops.csv``. A keypose's segment is that of its
    reference position moved into the map frame (the inverse of the optimised trajectory's
    alignment). 3 m is the default distance between keyposes: a pass over the same line has an
    earlier keypose within half of it, and the rest is margin for lateral offsets and turns driven
    differently. True loops found at queries that are not revisit queries by this definition
    count for precision only (reported as ``true_loops_outside_revisits``).
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slam_pr.errors import InputError

FALSE_TRANSLATION_M = 0.5
FALSE_YAW_DEG = 2.0
REVISIT_RADIUS_M = 3.0
REQUIRED_COLUMNS = ("query", "match", "query_scan", "match_scan", "query_stamp", "match_stamp", "accepted",
                    "x", "y", "z", "yaw_deg")


# --- one loop against the reference (also used by scripts/bench_map.py) ----------------------


def yaw_deg(T: np.ndarray) -> float:
    """Yaw (degrees) of a 4x4 pose, as ``loops.csv`` writes it."""
    return float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))


def wrap_deg(a: float) -> float:
    """An angle in degrees wrapped to [-180, 180)."""
    return float((a + 180.0) % 360.0 - 180.0)


def relative_error(T_gt: np.ndarray, xyz, yaw: float) -> tuple[float, float]:
    """Translation (m, norm of the difference) and yaw (deg, wrapped) errors of an estimated
    relative pose given as translation ``xyz`` and ``yaw`` degrees against the 4x4 ``T_gt``."""
    dt_m = float(np.linalg.norm(np.asarray(xyz, dtype=np.float64) - T_gt[:3, 3]))
    return dt_m, abs(wrap_deg(yaw - yaw_deg(T_gt)))


def is_false_loop(dt_m: float, dyaw_deg: float, max_m: float = FALSE_TRANSLATION_M,
                  max_deg: float = FALSE_YAW_DEG) -> bool:
    return bool(dt_m > max_m or dyaw_deg > max_deg)


def loop_errors(loops: list[dict], gt_by_stamp: Mapping[int, np.ndarray], accepted: bool = True) -> list[dict]:
    """Each accepted (``accepted=False``: each rejected) ``loops.csv`` row (dict of strings) with
    its ground-truth errors added: ``dt_m``, ``dyaw_deg``, ``false``. Rows whose stamps have no
    ground truth get ``false=None``. ``gt_by_stamp`` maps a stamp (ns) to a 4x4 reference pose
    (a dict for exact stamps, a :class:`StampLookup` for the nearest within a tolerance)."""
    out = []
    for row in loops:
        if (int(row["accepted"]) == 1) != accepted:
            continue
        q, m = int(row["query_stamp"]), int(row["match_stamp"])
        rec = {k: row[k] for k in ("query", "match", "query_scan", "match_scan", "query_segment",
                                   "match_segment", "fitness", "overlap", "rmse", "descriptor_distance", "failed", "reason")
               if k in row}
        rec |= {"x": float(row["x"]), "y": float(row["y"]), "z": float(row["z"]), "yaw_deg": float(row["yaw_deg"]),
                "weight": float(row["weight"]) if row.get("weight") else None}  # the pose graph's robust weight
        if q not in gt_by_stamp or m not in gt_by_stamp:
            out.append(rec | {"dt_m": None, "dyaw_deg": None, "false": None})
            continue
        T_gt = np.linalg.inv(gt_by_stamp[m]) @ gt_by_stamp[q]
        d_t, d_yaw = relative_error(T_gt, (rec["x"], rec["y"], rec["z"]), rec["yaw_deg"])
        gt_dist = float(np.linalg.norm(T_gt[:3, 3]))
        out.append(rec | {"dt_m": round(d_t, 4), "dyaw_deg": round(d_yaw, 3), "gt_distance_m": round(gt_dist, 2),
                          "false": is_false_loop(d_t, d_yaw)})
    return out


class StampLookup(Mapping):
    """Reference poses by stamp: the pose whose stamp is nearest, when within ``tolerance_ns``."""

    def __init__(self, stamps_ns: np.ndarray, poses: np.ndarray, tolerance_ns: int) -> None:
        self.stamps = np.asarray(stamps_ns, dtype=np.int64)
        self.poses = np.asarray(poses)
        self.tolerance_ns = int(tolerance_ns)

    def index(self, stamp: int) -> int | None:
        if not len(self.stamps):
            return None
        k = int(np.searchsorted(self.stamps, stamp))
        best = min((c for c in (k - 1, k) if 0 <= c < len(self.stamps)), key=lambda c: abs(int(self.stamps[c]) - stamp))
        return best if abs(int(self.stamps[best]) - stamp) <= self.tolerance_ns else None

    def __contains__(self, stamp) -> bool:
        return self.index(int(stamp)) is not None

    def __getitem__(self, stamp) -> np.ndarray:
        i = self.index(int(stamp))
        if i is None:
            raise KeyError(stamp)
        return self.poses[i]

    def __iter__(self):
        return iter(self.stamps.tolist())

    def __len__(self) -> int:
        return len(self.stamps)


# --- a whole run --------------------------------------------------------------------------


def read_loops(path: str | Path) -> list[dict]:
    """The rows of a ``loops.csv`` as dicts of strings; InputError for missing columns."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in REQUIRED_COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise InputError(f"loops file lacks the columns {', '.join(missing)}", file=path)
            rows = list(reader)
    except OSError as e:
        raise InputError(f"cannot read loops file ({e.strerror})", file=path) from e
    for n, row in enumerate(rows, start=2):
        try:
            for c in REQUIRED_COLUMNS:
                float(row[c])
        except (TypeError, ValueError):
            raise InputError(f"line {n}: column {c} is not a number: {row[c]!r}", file=path) from None
    return rows


def keyposes(positions: np.ndarray, distance: float, max_scans: int) -> tuple[np.ndarray, np.ndarray]:
    """First scan of every sub-map and the odometry path (m) at it, from the odometry positions,
    by ``SubmapBuilder``'s rule: a sub-map ends when the path since its first scan reaches
    ``distance`` or it holds ``max_scans`` scans."""
    path = 0.0
    firsts, starts = [], []
    count = 0
    for i, p in enumerate(np.asarray(positions, dtype=np.float64)):
        if i:
            path += float(np.linalg.norm(p - positions[i - 1]))
        if not firsts or path - starts[-1] >= distance or count >= max_scans:
            firsts.append(i)
            starts.append(path)
            count = 0
        count += 1
    return np.array(firsts, dtype=np.int64), np.array(starts, dtype=np.float64)


@dataclass
class LoopMetrics:
    verified: int
    accepted: int
    accepted_with_reference: int
    true_accepted: int
    false_accepted: int
    precision: float | None
    recall: float | None
    revisit_queries: int | None
    revisit_queries_found: int | None
    true_loops_outside_revisits: int | None
    rejected_but_right: int
    settings: dict
    notes: list[str] = field(default_factory=list)
    accepted_loops: list[dict] = field(default_factory=list, repr=False)
    rejected_loops: list[dict] = field(default_factory=list, repr=False)

    @property
    def false_weights(self) -> list[float]:
        """The pose graph's robust weights of the false accepted loops, ascending (near 0: it
        treated them as outliers; near 1: it trusted them)."""
        return sorted(x["weight"] for x in self.accepted_loops if x["false"] and x.get("weight") is not None)

    @property
    def false_weights_text(self) -> str:
        """:attr:`false_weights` as a person reads them: ``"0.03, 0.41"``."""
        return ", ".join(f"{w:.2f}" for w in self.false_weights)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in (
            "verified", "accepted", "accepted_with_reference", "true_accepted", "false_accepted", "precision", "recall",
            "revisit_queries", "revisit_queries_found", "true_loops_outside_revisits", "rejected_but_right",
            "false_weights", "settings", "notes", "accepted_loops", "rejected_loops")}


def loop_metrics(
    rows: list[dict],
    reference: StampLookup,
    odometry_stamps_ns: np.ndarray | None,
    odometry_positions: np.ndarray | None,
    *,
    submap_distance: float,
    submap_max_scans: int,
    exclude_recent: float,
    revisit_radius_m: float = REVISIT_RADIUS_M,
    segment_of: Callable[[np.ndarray], np.ndarray] | None = None,
) -> LoopMetrics:
    """Precision and recall of a run's loops (see the module docstring). ``reference`` holds full
    reference poses; ``odometry_*`` (the run's ``odometry.tum``) rebuild the sub-maps for recall
    (None: no recall). ``segment_of`` maps (K, 3) reference positions to segment ids; given, a
    revisit must be in the query's segment."""
    accepted = loop_errors(rows, reference, accepted=True)
    rejected = loop_errors(rows, reference, accepted=False)
    judged = [x for x in accepted if x["false"] is not None]
    true = [x for x in judged if x["false"] is False]
    notes = []
    if len(judged) < len(accepted):
        notes.append(f"{len(accepted) - len(judged)} accepted loops have no reference pose at their stamps")
    settings = {"false_translation_m": FALSE_TRANSLATION_M, "false_yaw_deg": FALSE_YAW_DEG,
                "revisit_radius_m": revisit_radius_m, "exclude_recent_m": exclude_recent,
                "submap_distance_m": submap_distance, "submap_max_scans": submap_max_scans,
                "revisit_in_same_segment": segment_of is not None}
    recall = revisits = found = outside = None
    if odometry_positions is not None and odometry_stamps_ns is not None and len(odometry_positions):
        firsts, path = keyposes(odometry_positions, submap_distance, submap_max_scans)
        mismatched = [r for r in rows if not (
            int(r["query"]) < len(firsts) and int(r["match"]) < len(firsts)
            and firsts[int(r["query"])] == int(r["query_scan"]) and firsts[int(r["match"])] == int(r["match_scan"]))]
        if mismatched:
            notes.append(f"no recall: {len(mismatched)} loops.csv rows name keypose scans other than the sub-maps "
                         "rebuilt from odometry.tum and config.yaml")
        else:
            stamps = np.asarray(odometry_stamps_ns, dtype=np.int64)[firsts]
            index = [reference.index(int(s)) for s in stamps]
            have = np.array([i is not None for i in index])
            pos = np.array([reference.poses[i][:3, 3] if i is not None else np.full(3, np.nan) for i in index])
            labels = segment_of(np.nan_to_num(pos)) if segment_of is not None else np.zeros(len(firsts), int)
            revisit = np.zeros(len(firsts), dtype=bool)
            for k in np.flatnonzero(have):
                earlier = np.flatnonzero(have[:k] & (path[k] - path[:k] >= exclude_recent) & (labels[:k] == labels[k]))
                if len(earlier):
                    revisit[k] = np.linalg.norm(pos[earlier] - pos[k], axis=1).min() <= revisit_radius_m
            hit = np.zeros(len(firsts), dtype=bool)
            for x in true:
                hit[int(x["query"])] = True
            revisits, found = int(revisit.sum()), int((revisit & hit).sum())
            outside = int((hit & ~revisit).sum())
            recall = found / revisits if revisits else None
            if not revisits:
                notes.append("no recall: the reference shows no revisit")
            if not have.all():
                notes.append(f"{int((~have).sum())} of {len(have)} keyposes have no reference pose; left out of recall")
    else:
        notes.append("no recall: odometry.tum is needed to rebuild the sub-maps")
    return LoopMetrics(
        verified=len(rows), accepted=len(accepted), accepted_with_reference=len(judged), true_accepted=len(true),
        false_accepted=len(judged) - len(true), precision=len(true) / len(judged) if judged else None, recall=recall,
        revisit_queries=revisits, revisit_queries_found=found, true_loops_outside_revisits=outside,
        rejected_but_right=sum(1 for x in rejected if x["false"] is False), settings=settings, notes=notes,
        accepted_loops=accepted, rejected_loops=rejected,
    )
