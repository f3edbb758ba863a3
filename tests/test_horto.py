"""HORTO-3DLM sequences: what we write reads back, what strangers send cannot run code."""

from __future__ import annotations

import json
import os
import pickle
import re
import subprocess
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest

from pr_model.errors import DatasetError
from pr_model.horto import (
    LoopGroundTruth,
    Triplets,
    eval_name,
    read_eval,
    read_scan,
    read_sequence,
    read_static_tf,
    read_triplets,
    triplet_name,
    write_sequence,
)
from pr_model.row_boxes import RowBoxes
from pr_model.safe_pickle import safe_dump, safe_load, safe_loads

N = 6


def _poses(n: int = N) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    yaw = np.linspace(0, 1, n)
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    poses[:, :3, 3] = np.c_[np.arange(n) * 0.5, np.arange(n) * 0.1 + 1 / 3, np.zeros(n)]
    return poses


def _scans(n: int = N) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.normal(size=(10 + i, 4)).astype(np.float32) for i in range(n)]


def _write(root: Path, **kw) -> None:
    defaults = dict(
        scans=_scans(),
        poses=_poses(),
        timestamps=1700000000123456789 + np.arange(N, dtype=np.int64) * 100_000_001,
        labels=np.array([-1, 0, 0, 1, 1, -1]),
        gps=np.c_[np.full(N, 600000.25), np.full(N, 5680000.5), np.arange(N, dtype=float)],
        triplets=Triplets(np.array([4, 5]), [np.array([0, 1]), np.array([2])], [np.array([3]), np.array([0, 1, 2])]),
        eval=LoopGroundTruth(np.array([5]), [np.array([0, 1])]),
    )
    defaults.update(kw)
    write_sequence(root, **defaults)


def test_a_written_sequence_reads_back_exactly(tmp_path: Path) -> None:
    seq_dir = tmp_path / "SJ23" / "extracted"
    _write(seq_dir, static_tf=np.eye(4))
    seq = read_sequence(tmp_path / "SJ23")  # the dataset's <seq>/extracted/ layout
    assert seq.root == seq_dir and len(seq) == N
    assert [p.name for p in seq.scan_paths] == [f"{i:07d}.bin" for i in range(N)]
    for got, want in zip(seq.iter_scans(), _scans()):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(seq.poses, _poses())
    np.testing.assert_array_equal(seq.positions, _poses()[:, :3, 3])
    assert seq.timestamps.dtype == np.int64
    assert seq.timestamps[0] == 1700000000123456789  # exact: no float rounding
    assert (seq_dir / "point_cloud_timestamp.txt").read_text().splitlines()[0] == "1700000000.123456789"
    np.testing.assert_array_equal(seq.labels, [-1, 0, 0, 1, 1, -1])
    assert seq.gps[0, 0] == 600000.25
    np.testing.assert_array_equal(read_static_tf(seq), np.eye(4))

    t = read_triplets(seq)
    assert seq.triplet_files() == ["ground_truth_ar0.5m_nr10m_pr2m.pkl"]
    np.testing.assert_array_equal(t.anchors, [4, 5])
    assert [p.tolist() for p in t.positives] == [[0, 1], [2]]
    assert [n.tolist() for n in t.negatives] == [[3], [0, 1, 2]]
    assert seq.eval_files() == ["ground_truth_loop_range_10m.pkl"]
    e = read_eval(seq, name="ground_truth_loop_range_10m")
    assert e.anchors.tolist() == [5] and e.positives[0].tolist() == [0, 1]
    # As the reference's loader reads them (our own file, so plain pickle is safe here): every
    # anchor a numpy integer, ``a.item()`` of each.
    with open(seq_dir / "triplet" / "ground_truth_ar0.5m_nr10m_pr2m.pkl", "rb") as f:
        assert [a.item() for a in pickle.load(f)["anchors"]] == [4, 5]


def test_the_flat_layout_and_integer_ns_stamps_are_read(tmp_path: Path) -> None:
    _write(tmp_path / "seq", labels=None, gps=None, triplets=None, eval=None)
    stamps = tmp_path / "seq" / "point_cloud_timestamp.txt"
    stamps.write_text("".join(f"{1700000000123456789 + i}\n" for i in range(N)))
    seq = read_sequence(tmp_path / "seq")
    assert seq.timestamps[1] == 1700000000123456790
    assert seq.labels is None and seq.gps is None


def test_a_bad_stamp_is_named_by_file_and_line(tmp_path: Path) -> None:
    _write(tmp_path / "seq", labels=None, gps=None, triplets=None, eval=None)
    stamps = tmp_path / "seq" / "point_cloud_timestamp.txt"
    stamps.write_text("# stamps\n1700000000.1\n\n1700000000.2x\n")
    with pytest.raises(DatasetError, match=r"point_cloud_timestamp.txt: line 4: not a timestamp: '1700000000.2x'"):
        read_sequence(tmp_path / "seq")


def test_real_dataset_pickles_of_lists_are_read(tmp_path: Path) -> None:
    _write(tmp_path / "seq", labels=None)
    # The dataset's tools pickled labels as numpy int32 arrays or lists, with the plain pickler.
    with open(tmp_path / "seq" / "point_row_labels.pkl", "wb") as f:
        pickle.dump([0, 0, 1, 1, 2, np.int64(-1)], f, protocol=2)
    assert read_sequence(tmp_path / "seq").labels.tolist() == [0, 0, 1, 1, 2, -1]


def test_names_are_built_from_parameters() -> None:
    assert triplet_name(0.5, 10, 2) == "ground_truth_ar0.5m_nr10m_pr2m.pkl"
    assert triplet_name(1, 12.5, 3) == "ground_truth_ar1m_nr12.5m_pr3m.pkl"
    assert eval_name(10) == "ground_truth_loop_range_10m.pkl"


def test_an_interrupted_write_leaves_no_half_sequence(tmp_path: Path) -> None:
    def scans():
        yield _scans()[0]
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_sequence(tmp_path / "seq", scans(), _poses())
    assert list(tmp_path.iterdir()) == []


def test_an_existing_sequence_is_not_overwritten_by_accident(tmp_path: Path) -> None:
    _write(tmp_path / "seq")
    with pytest.raises(DatasetError, match="not empty"):
        _write(tmp_path / "seq")
    _write(tmp_path / "seq", labels=np.zeros(N, int), overwrite=True)
    assert read_sequence(tmp_path / "seq").labels.tolist() == [0] * N


def test_positions_that_do_not_match_the_scans_are_reported(tmp_path: Path) -> None:
    _write(tmp_path / "seq")
    (tmp_path / "seq" / "point_cloud" / "0000005.bin").unlink()
    with pytest.raises(DatasetError, match=r"positions.txt: 6 entries for 5 scans"):
        read_sequence(tmp_path / "seq")


def test_a_bad_line_is_reported_by_file_and_line(tmp_path: Path) -> None:
    _write(tmp_path / "seq")
    poses = tmp_path / "seq" / "tf_poses.txt"
    lines = poses.read_text().splitlines()
    lines[2] = lines[2].replace("1.0", "one", 1)
    poses.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"tf_poses.txt: line 3: not a number"):
        read_sequence(tmp_path / "seq")
    positions = tmp_path / "seq" / "positions.txt"
    positions.write_text("0 0 0\n1 2\n")
    with pytest.raises(DatasetError, match=r"positions.txt: line 2: expected 3 numbers, got 2"):
        read_sequence(tmp_path / "seq")


def test_labels_of_the_wrong_length_are_reported(tmp_path: Path) -> None:
    _write(tmp_path / "seq")
    safe_dump(np.zeros(N - 1, np.int32), tmp_path / "seq" / "point_row_labels.pkl")
    with pytest.raises(DatasetError, match=r"point_row_labels.pkl: 5 entries for 6 scans"):
        read_sequence(tmp_path / "seq")


def test_malformed_ground_truth_is_reported(tmp_path: Path) -> None:
    _write(tmp_path / "seq")
    folder = tmp_path / "seq" / "triplet"
    safe_dump({"anchors": [1], "positives": [[0]]}, folder / "ground_truth_ar0.5m_nr10m_pr2m.pkl")
    with pytest.raises(DatasetError, match="missing key.*negatives"):
        read_triplets(tmp_path / "seq")
    bad_index = {"anchors": [1], "positives": [[0, 99]], "negatives": [[2]]}
    safe_dump(bad_index, folder / "ground_truth_ar0.5m_nr10m_pr2m.pkl")
    with pytest.raises(DatasetError, match=r"positives\[0\] has index 99, outside the 6 scans"):
        read_triplets(tmp_path / "seq")
    safe_dump({"anchors": [1, 2], "positives": [[0]], "negatives": [[2]]}, folder / "other.pkl")
    with pytest.raises(DatasetError, match="2 triplet files .* name one"):
        read_triplets(tmp_path / "seq")
    with pytest.raises(DatasetError, match="one list per anchor"):
        read_triplets(tmp_path / "seq", name="other")


def test_a_truncated_scan_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "0000000.bin"
    path.write_bytes(np.zeros((3, 4), np.float32).tobytes()[:-2])
    with pytest.raises(DatasetError, match="46 bytes is not a whole number of 16-byte points"):
        read_scan(path)


# --- safe unpickling ---------------------------------------------------------------------------


class _Payload:
    """Unpickling this calls ``func(*args)``: what a malicious .pkl does."""

    def __init__(self, func, *args) -> None:
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _payloads(marker: Path) -> list[tuple[str, _Payload]]:
    return [
        (r"\S+\.system", _Payload(os.system, f"touch {marker}")),  # posix.system on Linux
        (r"builtins\.eval", _Payload(eval, f"open({str(marker)!r}, 'w').close()")),
        (r"builtins\.exec", _Payload(exec, f"open({str(marker)!r}, 'w').close()")),
        (r"subprocess\.call", _Payload(subprocess.call, ["touch", str(marker)])),
        (r"builtins\.eval", {"anchors": [_Payload(eval, f"open({str(marker)!r}, 'w').close()")]}),
    ]


def test_the_payloads_are_live_with_plain_pickle(tmp_path: Path) -> None:
    # Control: the payload does run under pickle.loads, so the refusal test below proves something.
    marker = tmp_path / "ran"
    pickle.loads(pickle.dumps(_payloads(marker)[1][1]))
    assert marker.exists()


@pytest.mark.parametrize("index", range(5))
def test_a_malicious_pickle_is_refused_and_not_run(tmp_path: Path, index: int) -> None:
    marker = tmp_path / "ran"
    refused, payload = _payloads(marker)[index]
    path = tmp_path / "point_row_labels.pkl"
    path.write_bytes(pickle.dumps(payload))
    with pytest.raises(DatasetError, match=rf"refusing to unpickle {refused} from {re.escape(str(path))}"):
        safe_load(path)
    assert not marker.exists()


def test_a_malicious_label_file_stops_read_sequence(tmp_path: Path) -> None:
    _write(tmp_path / "seq")
    marker = tmp_path / "ran"
    (tmp_path / "seq" / "point_row_labels.pkl").write_bytes(pickle.dumps(_Payload(os.system, f"touch {marker}")))
    with pytest.raises(DatasetError, match="only plain containers and numpy arrays are allowed"):
        read_sequence(tmp_path / "seq")
    assert not marker.exists()


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_numpy_arrays_and_nested_containers_are_accepted(protocol: int) -> None:
    obj = {
        "anchors": [1, 2, 3],
        "positives": [np.arange(3, dtype=np.int32), np.array([[1.5, 2.0]])],
        "meta": OrderedDict(name="ON22", res=0.5, flags=(True, None), tags={"a", "b"}, raw=b"\x00\xff"),
        "scalar": np.float64(2.5),
        "structured": np.zeros(2, dtype=[("x", "<f4"), ("id", "<i8")]),
        "frozen": frozenset([1]),
        "complex": 1 + 2j,
    }
    back = safe_loads(pickle.dumps(obj, protocol=protocol))
    assert back["meta"] == obj["meta"] and back["scalar"] == 2.5 and back["complex"] == 1 + 2j
    np.testing.assert_array_equal(back["positives"][1], obj["positives"][1])
    assert back["positives"][0].dtype == np.int32 and back["structured"].dtype == obj["structured"].dtype


def test_object_arrays_are_refused() -> None:
    with pytest.raises(DatasetError, match="object array"):
        safe_loads(pickle.dumps({"a": np.array([1, "x"], dtype=object)}))


def test_safe_dump_refuses_what_it_could_not_read_back(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="refusing to unpickle pathlib"):
        safe_dump({"path": Path("x")}, tmp_path / "out.pkl")
    assert list(tmp_path.iterdir()) == []


def test_a_corrupt_pickle_is_a_dataset_error(tmp_path: Path) -> None:
    path = tmp_path / "eval.pkl"
    path.write_bytes(pickle.dumps({"anchors": [1, 2, 3]})[:-5])
    with pytest.raises(DatasetError, match="not a valid pickle"):
        safe_load(path)


# --- row boxes ---------------------------------------------------------------------------------


def test_row_boxes_rotate_shift_and_let_later_boxes_win() -> None:
    # Raw positions; rotating 90 deg CCW about any point and shifting the first to the origin maps
    # p to R(p - p0): (5,7) -> (-2,0), (3,5) -> (0,-2), (8,5) -> (0,3), (7,5) -> (0,2).
    raw = np.array([[5, 5, 0], [5, 7, 0], [3, 5, 0], [8, 5, 0], [7, 5, 0], [105, 105, 0]], dtype=float)
    boxes = RowBoxes(90, [[-3, -1, -1, 1], [-1, 1, -3, 4], [-0.5, 0.5, 2.5, 4]])
    np.testing.assert_allclose(boxes.to_frame(raw)[:5], [[0, 0], [-2, 0], [0, -2], [0, 3], [0, 2]], atol=1e-12)
    # (0, 3) lies in boxes 1 and 2: the later box wins; (0, 2) only in box 1; the far point in none.
    assert boxes.label(raw).tolist() == [1, 0, 1, 2, 1, -1]
    named = RowBoxes(90, boxes.boxes, ids=[10, 20, 30])
    assert named.label(raw).tolist() == [20, 10, 20, 30, 20, -1]


def test_row_boxes_are_half_open_and_the_transform_is_homogeneous() -> None:
    boxes = RowBoxes(0, [[0, 1, 0, 1]])
    assert boxes.label_in_frame(np.array([[0, 0], [1, 0.5], [0.5, 1], [0.999, 0.999]])).tolist() == [0, -1, -1, 0]
    raw = np.array([[2.0, 1.0], [4.0, 3.0], [0.0, 5.0]])
    t = RowBoxes(30, [[0, 1, 0, 1]]).frame_transform(raw)
    assert t.shape == (3, 3) and np.allclose(t[2], [0, 0, 1])
    moved = (np.c_[raw, np.ones(3)] @ t.T)[:, :2]
    np.testing.assert_allclose(moved, RowBoxes(30, [[0, 1, 0, 1]]).to_frame(raw))
    np.testing.assert_allclose(moved[0], [0, 0], atol=1e-12)


def test_row_boxes_survive_json_and_read_the_reference_form() -> None:
    boxes = RowBoxes(-112.5, [[-25, -17, -3, 90], [-25, 5, -2, 3]], ids=[3, 4])
    again = RowBoxes.from_dict(json.loads(json.dumps(boxes.to_dict())))
    assert again.angle_deg == -112.5 and again.ids.tolist() == [3, 4]
    np.testing.assert_array_equal(again.boxes, boxes.boxes)
    ref = RowBoxes.from_dict({"angle": 88, "rows": [[-1, 0.5, 1, 37], [1, 3, 1, 37]]})
    assert ref.segment_ids.tolist() == [0, 1]
    with pytest.raises(DatasetError, match="malformed row boxes"):
        RowBoxes.from_dict({"angle": 1})
