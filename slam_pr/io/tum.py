"""Trajectories in the TUM RGB-D format: ``stamp x y z qx qy qz qw`` per line.

``stamp`` is seconds since the epoch; ``x y z`` metres and the unit quaternion ``(qx, qy, qz, qw)``
give the pose of the body in the trajectory's fixed frame (odometry, map or ENU: the file does
not say which, the caller does). Stamps are written with exactly 9 decimals from integer
nanoseconds and parsed back as decimal text, so a stamp such as 1700000000.123456789 round-trips
exactly; a float64 would lose the last digits. Lines that are blank or start with ``#`` are
skipped, as evo and the TUM tools do.
"""

from __future__ import annotations

from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from pr_model.atomic import atomic_write_text
from slam_pr.errors import InputError
from slam_pr.geometry import matrix_to_quat, pose_matrix, quat_to_matrix


def parse_seconds_ns(token: str) -> int:
    """Integer nanoseconds from decimal seconds text (``"12"``, ``"1700000000.123456789"``).

    Decimal, not float, so all 19 digits survive; digits past the 9th decimal round half-even.
    """
    try:
        seconds = Decimal(token)
    except InvalidOperation:
        raise ValueError(f"not a number: {token!r}") from None
    if not seconds.is_finite():
        raise ValueError(f"not a finite stamp: {token!r}")
    return int((seconds * 1_000_000_000).to_integral_value())


def format_seconds_ns(ns: int) -> str:
    """Seconds with exactly 9 decimals, by integer division (no float rounding)."""
    ns = int(ns)
    whole, frac = divmod(abs(ns), 1_000_000_000)
    return f"{'-' if ns < 0 else ''}{whole}.{frac:09d}"


def parse_pose(text: str, what: str = "pose") -> np.ndarray:
    """One pose, 4 x 4, from ``"x y z qx qy qz qw"`` (a TUM line without its stamp, as
    ``tf2_ros static_transform_publisher`` takes it) or ``"x y z roll pitch yaw"`` (degrees,
    Z-Y-X): a sensor's extrinsic on the command line. Anything else is a
    :class:`~slam_pr.errors.ConfigError` naming ``what``."""
    from slam_pr.errors import ConfigError
    from slam_pr.geometry import rpy_to_matrix

    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        values = []
    if len(values) not in (6, 7) or not np.isfinite(values).all():
        raise ConfigError(f"{what} {text!r}: expected 'x y z qx qy qz qw' or 'x y z roll pitch yaw' (degrees)")
    if len(values) == 7:
        if np.linalg.norm(values[3:]) < 1e-9:
            raise ConfigError(f"{what} {text!r}: the quaternion is zero")
        return pose_matrix(np.array(values[:3]), quat_to_matrix(np.array(values[3:])))
    return pose_matrix(np.array(values[:3]), rpy_to_matrix(*np.radians(values[3:])))


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file.

    Returns:
        stamps_ns: (N,) int64 nanoseconds since the epoch, strictly increasing.
        poses: (N, 4, 4) float64 body-to-fixed-frame transforms.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise InputError(f"cannot read trajectory ({e.strerror})", file=path) from e
    except UnicodeDecodeError as e:
        raise InputError(f"not a text file ({e.reason})", file=path) from e
    stamps: list[int] = []
    rows: list[list[float]] = []
    for number, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue

        def fail(reason: str) -> InputError:
            return InputError(f"line {number}: {reason}: {line.strip()!r}", file=path)

        if len(tokens) != 8:
            raise fail(f"expected 8 values 'stamp x y z qx qy qz qw', got {len(tokens)}")
        try:
            stamp = parse_seconds_ns(tokens[0])
            values = [float(t) for t in tokens[1:]]
        except ValueError:
            raise fail("not a number") from None
        if not np.all(np.isfinite(values)):
            raise fail("non-finite value")
        if np.linalg.norm(values[3:]) < 1e-9:
            raise fail("zero quaternion")
        if stamps and stamp <= stamps[-1]:
            raise fail(f"stamp {format_seconds_ns(stamp)} is not after the previous {format_seconds_ns(stamps[-1])}")
        stamps.append(stamp)
        rows.append(values)
    if not rows:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4))
    table = np.asarray(rows)
    return np.asarray(stamps, dtype=np.int64), pose_matrix(table[:, :3], quat_to_matrix(table[:, 3:]))


def write_tum(path: str | Path, stamps_ns: np.ndarray, poses: np.ndarray) -> None:
    """Write (N,) integer-ns stamps and (N, 4, 4) poses to a TUM file, atomically."""
    stamps = np.asarray(stamps_ns)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (N, 4, 4), got {poses.shape}")
    if stamps.shape != (len(poses),) or (stamps.size and not np.issubdtype(stamps.dtype, np.integer)):
        raise ValueError(f"stamps_ns must be ({len(poses)},) integers, got {stamps.shape} {stamps.dtype}")
    if np.any(np.diff(stamps) <= 0):
        raise ValueError("stamps_ns must be strictly increasing")
    quats = matrix_to_quat(poses[:, :3, :3]) if len(poses) else np.zeros((0, 4))
    lines = [
        # repr is the shortest text that reads back to the same float.
        " ".join([format_seconds_ns(int(s)), *(repr(float(v)) for v in (*p[:3, 3], *q))]) + "\n"
        for s, p, q in zip(stamps, poses, quats)
    ]
    atomic_write_text(path, "# timestamp tx ty tz qx qy qz qw\n" + "".join(lines))
