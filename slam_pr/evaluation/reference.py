"""The reference a run is judged against: a TUM file, or a topic of a bag.

- A TUM file (``stamp x y z qx qy qz qw``, :func:`slam_pr.io.tum.read_tum`): full poses.
- A bag with a ``nav_msgs/Odometry`` topic (``/ground_truth`` when the bag has one, as
  ``slam-pr simulate`` writes): full poses at ``header.stamp``.
- A bag with a ``tf2_msgs/TFMessage`` topic (``/tf`` by default) and two frames: the poses of
  the child frame in the parent frame, from the transforms published directly between them
  (:func:`slam_pr.io.reference.read_tf`). Chosen only by naming the frames.
- A bag with a ``sensor_msgs/NavSatFix`` topic (``/gnss``): positions only, in a local
  East-North-Up frame at the first usable fix (:func:`slam_pr.io.gnss.geodetic_to_enu`). Which
  datum does not matter: every metric aligns the estimate onto the reference first. Fixes
  without a fix (status < 0) are left out by the reader, and here those without an altitude and
  those whose reported horizontal standard deviation exceeds ``max_fix_sigma`` (0.1 m by default:
  an RTK receiver's fixed solutions, 1-3 cm, are kept, and its float ones, decimetres, are not).
  A map held to centimetres is judged against fixes of centimetres: on a simulated polytunnel
  with RTK float episodes (263 of 560 fixes at a reported 0.25 m) the map's ATE against every fix
  is 0.174 m, which is the fixes' own error, and 0.041 m against the 297 fixed ones (against the
  true poses: 0.017 m; the fixed fixes themselves are off by 2.6 cm horizontally and 3 cm in
  height, RMS). Fixes with an unknown covariance (``COVARIANCE_TYPE_UNKNOWN``) cannot be judged and
  are kept. ``max_fix_sigma=None`` keeps every fix.

Without ``topic`` and TF frames a bag's reference is, in this order: ``/ground_truth``
(Odometry), the only Odometry topic, ``/gnss`` (NavSatFix), the only NavSatFix topic. Anything
else (several candidates, none, a topic of another type, frames with no transform between them,
too few records) is an :class:`InputError` naming the file and topic.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam_pr.errors import InputError

BAG_SUFFIXES = (".bag", ".mcap", ".db3")
DEFAULT_ODOMETRY_TOPIC = "/ground_truth"
DEFAULT_GNSS_TOPIC = "/gnss"
DEFAULT_TF_TOPIC = "/tf"
MIN_RECORDS = 3  # an alignment needs three positions
MAX_FIX_SIGMA_M = 0.1  # a GNSS reference keeps fixes reported this good or better (horizontal 1-sigma)
GNSS_SOURCE = "sensor_msgs/NavSatFix"  # Reference.source of GNSS fixes


@dataclass
class Reference:
    """Reference positions (and poses where the source has orientations).

    Attributes:
        stamps_ns: (N,) int64, strictly increasing.
        positions: (N, 3) float64 metres in the reference frame.
        poses: (N, 4, 4) float64 body-to-reference-frame poses, or None (positions only).
        path: the file or bag read. topic: the bag topic, None for a TUM file.
        source: what was read, in words (``"TUM file"``, ``"nav_msgs/Odometry"``, ...).
        frame: the reference frame in words (for plots and the report).
        datum: the ENU origin (lat, lon, alt) of a GNSS reference, else None.
        fix_quality: of a GNSS reference, the fixes read and those left out, with the limit.
        body_frame: the frame whose poses a bag's reference holds (Odometry ``child_frame_id``, the
            TF child), or None (a TUM file; GNSS).
    """

    stamps_ns: np.ndarray
    positions: np.ndarray
    poses: np.ndarray | None
    path: str
    topic: str | None
    source: str
    frame: str
    datum: dict | None = None
    fix_quality: dict | None = None
    body_frame: str | None = None

    @property
    def has_orientation(self) -> bool:
        return self.poses is not None

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def to_dict(self) -> dict:
        return {
            "path": self.path, "topic": self.topic, "source": self.source, "frame": self.frame,
            "kind": "poses" if self.has_orientation else "positions only", "records": len(self),
            **({"datum": self.datum} if self.datum is not None else {}),
            **({"fix_quality": self.fix_quality} if self.fix_quality is not None else {}),
        }


def load_reference(path: str | Path, topic: str | None = None, tf_frames: tuple[str, str] | None = None,
                   max_fix_sigma: float | None = MAX_FIX_SIGMA_M) -> Reference:
    """Read the reference at ``path`` (TUM file or bag), from ``topic`` for a bag. With
    ``tf_frames`` ``(parent, child)`` a bag's reference is the poses of ``child`` in ``parent``
    on the TF topic ``topic`` (default ``/tf``). ``max_fix_sigma``: m, the largest reported
    horizontal standard deviation of a GNSS fix kept (None: every fix)."""
    if max_fix_sigma is not None and not max_fix_sigma > 0:
        raise ValueError(f"max_fix_sigma must be > 0 m or None, not {max_fix_sigma}")
    path = Path(path)
    if not path.exists():
        raise InputError("reference not found", file=path)
    if path.is_dir() or path.suffix.lower() in BAG_SUFFIXES:
        return _from_bag(path, topic, tf_frames, max_fix_sigma)
    if topic is not None or tf_frames is not None:
        given = f"topic ({topic})" if topic is not None else f"TF ({' -> '.join(tf_frames)})"
        raise InputError(f"a reference {given} applies to a bag, not to a TUM file", file=path)
    from slam_pr.io.tum import read_tum

    stamps, poses = read_tum(path)
    _enough(len(stamps), "poses", path, None)
    return Reference(stamps, poses[:, :3, 3].copy(), poses, str(path), None, "TUM file", "reference")


def _from_bag(path: Path, topic: str | None, tf_frames: tuple[str, str] | None,
              max_fix_sigma: float | None) -> Reference:
    from slam_pr.io.bag import open_bag
    from slam_pr.io.reference import NAVSATFIX, ODOMETRY, TFMESSAGE, read_navsatfix, read_odometry, read_tf

    with open_bag(path) as reader:
        if tf_frames is not None:
            topic = topic or DEFAULT_TF_TOPIC
            parent, child = (frame.lstrip("/") for frame in tf_frames)
            stamps, poses = read_tf(reader, parent, child, topic)
            _enough(len(stamps), f"poses of {child} in {parent}", reader.name, topic)
            return Reference(stamps, poses[:, :3, 3].copy(), poses, str(path), topic,
                             f"tf2_msgs/TFMessage {parent} -> {child}", parent, body_frame=child)
        if topic is None:
            topic = _default_topic(reader.topics, reader.name, ODOMETRY, NAVSATFIX, TFMESSAGE)
        if reader.topics.get(topic) == TFMESSAGE:
            raise InputError(f"carries {TFMESSAGE}: name the reference's two frames with --reference-tf PARENT CHILD "
                             "(API: tf_frames=(parent, child))", file=reader.name, topic=topic)
        kind = reader.require_topic(topic, [ODOMETRY, NAVSATFIX])
        if kind == ODOMETRY:
            stamps, poses = read_odometry(reader, topic)
            _enough(len(stamps), "poses", reader.name, topic)
            _, _, first = next(reader.messages(topic))
            return Reference(stamps, poses[:, :3, 3].copy(), poses, str(path), topic, "nav_msgs/Odometry", "reference",
                             body_frame=str(first.child_frame_id).lstrip("/"))
        fixes = read_navsatfix(reader, topic)
        # positions are compared in 3-D, so a fix without altitude is left out
        usable = fixes.has_altitude
        _enough(int(usable.sum()), f"fixes ({fixes.dropped} without a fix, {int((~usable).sum())} without an "
                "altitude left out)", reader.name, topic)
        sigma = fix_sigma(fixes)
        coarse = usable & (sigma > max_fix_sigma) if max_fix_sigma is not None else np.zeros(len(fixes), bool)
        if np.sum(usable & ~coarse) < MIN_RECORDS:
            raise InputError(f"only {int(np.sum(usable & ~coarse))} of its {int(usable.sum())} fixes report a "
                             f"horizontal sigma of at most {max_fix_sigma:g} m (the median is "
                             f"{np.nanmedian(sigma[usable]):.2g} m): too coarse to judge a map by; pass a larger "
                             "--max-fix-sigma (API: max_fix_sigma) to evaluate against them anyway",
                             file=reader.name, topic=topic)
        usable &= ~coarse
    enu, datum = fixes.enu()
    quality = {"max_fix_sigma_m": max_fix_sigma, "fixes": len(fixes), "without_a_fix": fixes.dropped,
               "coarser_left_out": int(coarse.sum()), "unknown_covariance": int(np.sum(np.isnan(sigma) & usable)),
               "used": int(usable.sum()), "median_sigma_used_m": _median(sigma[usable])}
    return Reference(fixes.stamps_ns[usable], enu[usable], None, str(path), topic, GNSS_SOURCE,
                     "ENU at the first fix", datum=datum.to_dict(), fix_quality=quality)


def in_sensor_frame(ref: Reference, T_body_sensor: np.ndarray) -> Reference:
    """A reference of poses of some body (a robot's ``base_link``, an INS, a tracked marker) moved
    to the LiDAR that ``T_body_sensor`` puts in that body: each pose Q becomes Q T_body_sensor, so
    the trajectories compare like with like. Without it, the lever arm between the two shows as
    error wherever the robot turns. A GNSS reference has no body frame: it is compared at the
    antenna (the map's ``gnss.lever_arm_m``)."""
    from dataclasses import replace

    from slam_pr.errors import ConfigError

    if not ref.has_orientation:
        raise ConfigError(f"{ref.path}: an extrinsic moves reference poses, and this {ref.source} reference has "
                          "positions only; GNSS fixes are compared at the antenna (the map's gnss.lever_arm_m)")
    poses = ref.poses @ np.asarray(T_body_sensor, dtype=np.float64)
    return replace(ref, poses=poses, positions=poses[:, :3, 3].copy(), frame=f"{ref.frame} (moved to the LiDAR)",
                   body_frame=None)


def fix_sigma(fixes) -> np.ndarray:
    """(N,) m: each fix's reported horizontal standard deviation, as GNSS placement judges it
    (:func:`slam_pr.io.gnss.horizontal_sigma`); NaN where the covariance type is unknown."""
    from slam_pr.io.gnss import horizontal_sigma, navsatfix_covariance_enu

    sigma = [horizontal_sigma(navsatfix_covariance_enu(c, int(t))) for c, t in zip(fixes.covariance, fixes.covariance_type)]
    return np.array([np.nan if s is None else s for s in sigma], dtype=np.float64)


def _median(values: np.ndarray) -> float | None:
    finite = values[np.isfinite(values)]
    return round(float(np.median(finite)), 4) if len(finite) else None


def _default_topic(topics: dict[str, str], name: str, odometry: str, navsatfix: str, tf: str) -> str:
    # Full poses first, then GNSS positions: the usual topic name, else the only one of the type.
    for wanted, default in ((odometry, DEFAULT_ODOMETRY_TOPIC), (navsatfix, DEFAULT_GNSS_TOPIC)):
        found = [t for t, kind in topics.items() if kind == wanted]
        if default in found:
            return default
        if len(found) == 1:
            return found[0]
        if found:
            raise InputError(f"several {wanted} topics ({', '.join(found)}); choose one with --reference-topic",
                             file=name)
    listing = ", ".join(f"{t} ({k})" for t, k in topics.items()) or "none"
    hint = "; for poses from TF, name the two frames with --reference-tf PARENT CHILD" if tf in topics.values() else ""
    raise InputError(f"no {odometry} or {navsatfix} topic to use as the reference (topics: {listing}){hint}",
                     file=name)


def _enough(n: int, what: str, file: str | Path, topic: str | None) -> None:
    if n < MIN_RECORDS:
        raise InputError(f"only {n} usable {what}; a reference needs at least {MIN_RECORDS}", file=file, topic=topic)
