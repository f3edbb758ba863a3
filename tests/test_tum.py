"""TUM trajectories: nanosecond stamps survive a round trip exactly; bad files say where."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from slam_pr.errors import InputError
from slam_pr.geometry import pose_matrix, rpy_to_matrix
from slam_pr.io.tum import read_tum, write_tum


def _poses(n: int) -> np.ndarray:
    rng = np.random.default_rng(1)
    rot = rpy_to_matrix(*rng.uniform(-np.pi, np.pi, size=(3, n)))
    return pose_matrix(rng.normal(scale=50, size=(n, 3)), rot)


def test_nanosecond_stamps_round_trip_exactly(tmp_path: Path) -> None:
    # float64 seconds would lose the last digits of these; the file must not.
    stamps = np.array([1700000000123456789, 1700000000123456790, 1700000001000000000, 1700000001000000001])
    poses = _poses(len(stamps))
    path = tmp_path / "traj.tum"
    write_tum(path, stamps, poses)
    assert "1700000000.123456789 " in path.read_text()
    back_stamps, back_poses = read_tum(path)
    assert back_stamps.dtype == np.int64
    assert back_stamps.tolist() == stamps.tolist()
    np.testing.assert_allclose(back_poses, poses, atol=1e-12)


def test_comments_blank_lines_and_short_stamps_are_read(tmp_path: Path) -> None:
    path = tmp_path / "traj.txt"
    path.write_text("# evo header\n\n0.5 1 2 3 0 0 0 1\n  \n2 1 2 3 0 0 1 0\n3.000000000001 0 0 0 0 0 0 2\n")
    stamps, poses = read_tum(path)
    assert stamps.tolist() == [500_000_000, 2_000_000_000, 3_000_000_000]
    np.testing.assert_allclose(poses[0, :3, 3], [1, 2, 3])
    np.testing.assert_allclose(poses[1, :3, :3], np.diag([-1, -1, 1]), atol=1e-12)
    np.testing.assert_allclose(poses[2, :3, :3], np.eye(3))  # a non-unit quaternion is normalised


@pytest.mark.parametrize(
    ("bad", "reason"),
    [
        ("2.0 1 2 3 0 0 0", "expected 8 values"),
        ("2.0 1 2 x 0 0 0 1", "not a number"),
        ("2.0 1 2 nan 0 0 0 1", "non-finite"),
        ("2.0 1 2 3 0 0 0 0", "zero quaternion"),
        ("0.9 1 2 3 0 0 0 1", "stamp 0.900000000 is not after the previous 1.000000000"),
    ],
)
def test_a_malformed_line_is_reported_with_its_number(tmp_path: Path, bad: str, reason: str) -> None:
    path = tmp_path / "traj.txt"
    path.write_text(f"# header\n1.0 0 0 0 0 0 0 1\n{bad}\n")
    with pytest.raises(InputError, match=rf"traj.txt: line 3: {reason}") as err:
        read_tum(path)
    assert err.value.file == str(path)


def test_an_empty_trajectory_and_bad_arguments(tmp_path: Path) -> None:
    write_tum(tmp_path / "empty.tum", np.zeros(0, np.int64), np.zeros((0, 4, 4)))
    stamps, poses = read_tum(tmp_path / "empty.tum")
    assert stamps.shape == (0,) and poses.shape == (0, 4, 4)
    with pytest.raises(ValueError, match="integers"):
        write_tum(tmp_path / "x.tum", np.array([0.5]), np.eye(4)[None])
    with pytest.raises(ValueError, match="increasing"):
        write_tum(tmp_path / "x.tum", np.array([2, 1]), _poses(2))
    assert not (tmp_path / "x.tum").exists()
    with pytest.raises(InputError, match="cannot read"):
        read_tum(tmp_path / "missing.tum")
