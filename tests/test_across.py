"""Place recognition across two sequences of one site (pr_model.eval.across, `pr-model evaluate
--database`): queries from one day or season looked up in all the scans of another."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pr_model.errors import DatasetError
from pr_model.eval.across import across_queries, evaluate_across
from pr_model.horto import write_sequence
from pr_model.models.base import PlaceRecognitionModel
from tests.conftest import run_pr_model

STEP, N_ROW = 0.5, 40  # scans 0.5 m apart along two 20 m rows, 3.5 m apart


class Given(PlaceRecognitionModel):
    """Descriptors are passed in; this only ranks them (Euclidean)."""

    name = "given"

    @property
    def descriptor_dim(self) -> int:
        return 2

    def describe_batch(self, clouds, batch_size: int = 16) -> np.ndarray:
        raise AssertionError("descriptors are given")


class GivenRanked(Given):
    """Same, with a distance of its own, so ranking goes through ``rank``'s other branch."""

    def distance(self, queries, database):
        return np.abs(np.atleast_2d(queries)[:, None] - np.atleast_2d(database)[None]).sum(axis=2)


def _site(root: Path, shift: float = 0.0, away: int = 0):
    """Row 0 (y = 0) then row 1 (y = 3.5), both driven +x; ``shift`` m along x (another day's
    scans fall between the first's); ``away`` more scans 100 m off, which the other never saw."""
    x = np.r_[np.arange(N_ROW), np.arange(N_ROW)] * STEP + shift
    y = np.r_[np.zeros(N_ROW), np.full(N_ROW, 3.5)]
    labels = np.r_[np.zeros(N_ROW), np.ones(N_ROW)].astype(np.int64)
    if away:
        x, y = np.r_[x, np.full(away, 100.0)], np.r_[y, np.arange(away) * STEP]
        labels = np.r_[labels, np.full(away, 2)]
    poses = np.tile(np.eye(4), (len(x), 1, 1))
    poses[:, 0, 3], poses[:, 1, 3] = x, y
    scans = [np.random.default_rng(i).normal(size=(30, 4)).astype(np.float32) for i in range(len(x))]
    return write_sequence(root, scans, poses, labels=labels), np.stack([x, y], 1)


@pytest.fixture
def site(tmp_path):
    db, db_xy = _site(tmp_path / "june")
    q, q_xy = _site(tmp_path / "november", shift=0.25, away=6)
    return db, db_xy, q, q_xy


@pytest.mark.parametrize("model", [Given(), GivenRanked()], ids=["euclidean", "own-distance"])
def test_a_descriptor_that_knows_the_place_finds_every_query_in_the_other_season(site, model):
    db, db_xy, q, q_xy = site
    res = evaluate_across(model, q, db, r_th=2.0, query_descriptors=q_xy, database_descriptors=db_xy)
    # the 6 scans 100 m away have no match in June, so they are not queried
    assert res["queries"] == 2 * N_ROW and res["database_scans"] == 2 * N_ROW and res["query_scans"] == 2 * N_ROW + 6
    assert res["recall@1"] == res["recall@1%"] == res["recall@5"] == 1.0 and res["labels"]


def test_the_same_place_in_the_next_row_is_a_miss(site):
    """A descriptor blind across the rows (it sees x only) ranks row 0's scan first for a row-1
    query at the same x (ties go to the earlier database scan): within r_th = 5 m, but of another
    segment, so a miss. Row 1's own scan at that x comes next, within the top 5."""
    db, db_xy, q, q_xy = site
    blind = lambda xy: np.stack([xy[:, 0], np.zeros(len(xy))], 1)  # noqa: E731
    res = evaluate_across(Given(), q, db, r_th=5.0, query_descriptors=blind(q_xy), database_descriptors=blind(db_xy))
    assert res["recall@1"] == pytest.approx(0.5) and res["recall@5"] == 1.0


def test_queries_follow_the_stride_and_sequences_that_do_not_overlap_are_an_error(site, tmp_path):
    db, _, q, _ = site
    assert np.array_equal(across_queries(q, db, r_th=2.0, stride=3), np.arange(0, 2 * N_ROW, 3))
    far, _ = _site(tmp_path / "elsewhere", shift=500.0)
    with pytest.raises(DatasetError, match="elsewhere against .*june: no queries"):
        across_queries(far, db, r_th=10.0)


def test_a_subset_of_queries_in_every_nth_database_scan_as_training_validates(site):
    """Validation on a budget: the queries of row 1 alone, looked up among every 4th June scan.
    A query is kept only if a June scan within r_th remains, and its 1 % is of those scans."""
    db, db_xy, q, q_xy = site
    row1 = np.arange(N_ROW, 2 * N_ROW)
    res = evaluate_across(Given(), q, db, r_th=0.3, subset=row1, database_stride=4, query_descriptors=q_xy,
                          database_descriptors=db_xy)
    kept = [i for i in row1 if np.min(np.linalg.norm(db_xy[::4] - q_xy[i], axis=1)) <= 0.3]
    assert res["database_scans"] == 2 * N_ROW // 4 and res["queries"] == len(kept) < N_ROW
    assert res["recall@1"] == 1.0
    none = evaluate_across(Given(), q, db, r_th=0.3, subset=[2 * N_ROW + 1], query_descriptors=q_xy,
                           database_descriptors=db_xy)  # a scan 100 m away is no query
    assert none["queries"] == 0 and np.isnan(none["recall@1"])


def test_pr_model_evaluate_with_a_database_looks_each_sequence_up_in_it(site, tmp_path):
    db, _, q, _ = site
    out = tmp_path / "e"
    res = run_pr_model("evaluate", str(q.root), "--database", str(db.root), "-m", "scancontext", "--r-th", "2", "-o", str(out))
    assert res.returncode == 0, res.stderr
    assert "november in june: recall@1" in res.stdout and f"({2 * N_ROW} queries, {2 * N_ROW} database scans)" in res.stdout
    report = json.loads((out / "evaluation.json").read_text())
    assert report["database"] == str(db.root) and report["database_name"] == "june" and report["window"] is None
    assert report["sequences"]["november"]["queries"] == 2 * N_ROW
    # two folders of one name are told apart in the report, as within sequences
    jun, _ = _site(tmp_path / "jun" / "horto")
    nov, _ = _site(tmp_path / "nov" / "horto", shift=0.25)
    named = run_pr_model("evaluate", str(nov.root), "--database", str(jun.root), "-m", "scancontext", "--r-th", "2", "-o", str(out))
    assert named.returncode == 0, named.stderr
    assert "nov/horto in jun/horto: recall@1" in named.stdout
    # the within-sequence settings do not apply: an error, not silently ignored
    for flag in (["--window", "50"], ["--sweep"]):
        bad = run_pr_model("evaluate", str(q.root), "--database", str(db.root), "-m", "scancontext", *flag, "-o", str(out))
        assert bad.returncode == 1 and flag[0] in bad.stderr and "Traceback" not in bad.stderr
