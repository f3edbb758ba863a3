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
  without a fix (status < 0) are left out by the reader, and those without an altitude here.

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
    """

    stamps_ns: np.ndarray
    positions: np.ndarray
    poses: np.ndarray | None
    path: str
    topic: str | None
    source: str
    frame: str
    datum: dict | None = None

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
        }


def load_reference(path: str | Path, topic: str | None = None, tf_frames: tuple[str, str] | None = None) -> Reference:
    """Read the reference at ``path`` (TUM file or bag), from ``topic`` for a bag. With
    ``tf_frames`` ``(parent, child)`` a bag's reference is the poses of ``child`` in ``parent``
    on the TF topic ``topic`` (default ``/tf``)."""
    path = Path(path)
    if not path.exists():
        raise InputError("reference not found", file=path)
    if path.is_dir() or path.suffix.lower() in BAG_SUFFIXES:
        return _from_bag(path, topic, tf_frames)
    if topic is not None or tf_frames is not None:
        given = f"topic ({topic})" if topic is not None else f"TF ({' -> '.join(tf_frames)})"
        raise InputError(f"a reference {given} applies to a bag, not to a TUM file", file=path)
    from slam_pr.io.tum import read_tum

    stamps, poses = read_tum(path)
    _enough(len(stamps), "poses", path, None)
    return Reference(stamps, poses[:, :3, 3].copy(), poses, str(path), None, "TUM file", "reference")


def _from_bag(path: Path, topic: str | None, tf_frames: tuple[str, str] | None) -> Reference:
    from slam_pr.io.bag import open_bag
    from slam_pr.io.reference import NAVSATFIX, ODOMETRY, TFMESSAGE, read_navsatfix, read_odometry, read_tf

    with open_bag(path) as reader:
        if tf_frames is not None:
            topic = topic or DEFAULT_TF_TOPIC
            parent, child = (frame.lstrip("/") for frame in tf_frames)
            stamps, poses = read_tf(reader, parent, child, topic)
            _enough(len(stamps), f"poses of {child} in {parent}", reader.name, topic)
            return Reference(stamps, poses[:, :3, 3].copy(), poses, str(path), topic,
                             f"tf2_msgs/TFMessage {parent} -> {child}", parent)
        if topic is None:
            topic = _default_topic(reader.topics, reader.name, ODOMETRY, NAVSATFIX, TFMESSAGE)
        if reader.topics.get(topic) == TFMESSAGE:
            raise InputError(f"carries {TFMESSAGE}: name the reference's two frames with --reference-tf PARENT CHILD "
                             "(API: tf_frames=(parent, child))", file=reader.name, topic=topic)
        kind = reader.require_topic(topic, [ODOMETRY, NAVSATFIX])
        if kind == ODOMETRY:
            stamps, poses = read_odometry(reader, topic)
            _enough(len(stamps), "poses", reader.name, topic)
            return Reference(stamps, poses[:, :3, 3].copy(), poses, str(path), topic, "nav_msgs/Odometry", "reference")
        fixes = read_navsatfix(reader, topic)
        # positions are compared in 3-D, so a fix without altitude is left out
        usable = fixes.has_altitude
        _enough(int(usable.sum()), f"fixes ({fixes.dropped} without a fix, {int((~usable).sum())} without an "
                "altitude left out)", reader.name, topic)
    enu, datum = fixes.enu()
    return Reference(fixes.stamps_ns[usable], enu[usable], None, str(path), topic, GNSS_SOURCE,
                     "ENU at the first fix", datum=datum.to_dict())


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
