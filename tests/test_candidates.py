"""Loop candidates with the same-segment constraint: exact and faiss backends."""

from __future__ import annotations

import numpy as np
import pytest

from pr_model.horto import OUTSIDE
from slam_pr.errors import ConfigError
from slam_pr.config_io import load_model
from slam_pr.mapping.candidates import Candidate, CandidateIndex, CandidateParams


def _unit(v):
    v = np.asarray(v, dtype=np.float32)
    return v / np.linalg.norm(v)


@pytest.fixture()
def decoy_case():
    """Keyposes 3 m apart. The query (last) lies in segment 1; its true match (index 2, segment 1)
    is further in descriptor space than a decoy (index 5, segment 2). Index 40 (segment 1) is a
    near-copy of the query, but only 3 m of path before it."""
    rng = np.random.default_rng(1)
    d = 16
    base = rng.normal(size=d)
    n = 42
    desc = [_unit(rng.normal(size=d)) for _ in range(n)]
    labels = np.full(n, 2, dtype=np.int64)
    labels[:4] = 1
    labels[40:] = 1
    desc[2] = _unit(base + 0.30 * rng.normal(size=d))  # true match, same segment
    desc[5] = _unit(base + 0.10 * rng.normal(size=d))  # decoy, another segment
    desc[40] = _unit(base + 0.01 * rng.normal(size=d))  # too recent
    desc[41] = _unit(base)  # the query
    index = CandidateIndex()
    for i, v in enumerate(desc):
        assert index.add(v, 3.0 * i) == i
    return index, labels, n - 1


@pytest.mark.parametrize("backend", ["exact", "faiss"])
def test_segment_constraint_beats_the_decoy(decoy_case, backend):
    index, labels, q = decoy_case
    on = index.query(q, labels, CandidateParams(backend=backend))
    assert len(on) == 3 and on[0].match == 2 and on[0].rank == 0
    assert {c.match for c in on} <= {0, 1, 2, 3}  # segment 1 and not recent
    assert all(c.match_segment == c.query_segment == 1 for c in on)
    off = index.query(q, labels, CandidateParams(backend=backend, same_segment=False))
    assert off[0].match == 5 and off[0].match_segment == 2 and off[0].query_segment == 1
    assert [c.rank for c in off] == [0, 1, 2] and len(off) == 3
    assert all(np.diff([c.distance for c in off]) >= 0)
    # the constraint removed the decoy and whatever else of the global top 3 lies elsewhere
    found, removed = index.query_with_stats(q, labels, CandidateParams(backend=backend))
    assert found == on
    assert removed == sum(c.match_segment != 1 for c in off) >= 1
    assert index.query_with_stats(q, labels, CandidateParams(backend=backend, same_segment=False))[1] == 0


@pytest.mark.parametrize("backend", ["exact", "faiss"])
def test_recent_entries_are_never_returned(decoy_case, backend):
    index, labels, q = decoy_case
    for same in (True, False):
        for exclude in (0.0, 10.0, 30.0, 100.0):
            params = CandidateParams(backend=backend, same_segment=same, exclude_recent=exclude, top_k=50)
            found = index.query(q, labels, params)
            assert all(index.path_lengths[q] - index.path_lengths[c.match] >= exclude for c in found)
            assert all(c.match < q for c in found)
    # 40 is the nearest of all, but 3 m before the query
    assert index.query(q, labels, CandidateParams(exclude_recent=0.0))[0].match == 40
    assert 40 not in [c.match for c in index.query(q, labels, CandidateParams(exclude_recent=30.0, top_k=50))]
    # 121 m: only entry 0 (123 m before) remains; 124 m: none
    assert [c.match for c in index.query(q, labels, CandidateParams(exclude_recent=121.0))] == [0]
    assert index.query(q, labels, CandidateParams(exclude_recent=124.0, same_segment=False)) == []


@pytest.mark.parametrize("backend", ["exact", "faiss"])
def test_a_withdrawn_keypose_is_never_returned_nor_queries(decoy_case, backend):
    """A sub-map withdrawn after it was added (an odometry jump right after it) drops out: the
    next best takes the true match's place, and its own query finds nothing."""
    index, labels, q = decoy_case
    params = CandidateParams(backend=backend)
    assert index.query(q, labels, params)[0].match == 2
    index.withdraw(2)
    found = index.query(q, labels, params)
    assert found and 2 not in {c.match for c in found} and found[0].rank == 0
    assert index.query(2, labels, CandidateParams(backend=backend, exclude_recent=0.0)) == []
    with pytest.raises(IndexError, match="keypose 42 is not in the index"):
        index.withdraw(len(index))


def test_faiss_equals_exact_on_random_data():
    rng = np.random.default_rng(7)
    n, d = 600, 32
    desc = rng.normal(size=(n, d)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    labels = rng.integers(-1, 5, size=n)
    index = CandidateIndex()
    for i in range(n):
        index.add(None if i % 97 == 13 else desc[i], 2.5 * i)
    for same in (True, False):
        for max_d in (None, 1.2):
            for q in range(0, n, 23):
                kw = dict(top_k=5, same_segment=same, max_distance=max_d)
                exact = index.query(q, labels, CandidateParams(backend="exact", **kw))
                fast = index.query(q, labels, CandidateParams(backend="faiss", **kw))
                assert exact == fast
                if max_d is not None:
                    assert all(c.distance <= max_d for c in exact)
                if same and labels[q] == OUTSIDE:
                    assert exact == []
                for c in exact:
                    assert c.match % 97 != 13 and (not same or labels[c.match] == labels[q])
                    assert c.distance == pytest.approx(np.linalg.norm(desc[q] - desc[c.match]), abs=1e-6)


def test_custom_distance_fn_is_used(decoy_case):
    index, labels, q = decoy_case
    calls = []

    def reversed_distance(query, database):
        """Descriptor index 0 decides: the larger, the nearer. Returns (1, M) as pr_model does."""
        calls.append(len(database))
        return (10.0 - database[:, 0].astype(np.float64))[None, :]

    params = CandidateParams(same_segment=False, top_k=4)
    found = index.query(q, labels, params, distance_fn=reversed_distance)
    eligible = index.eligible(q, labels, params)
    assert calls == [len(eligible)]  # called once, with only the eligible entries
    expected = eligible[np.argsort(-index.descriptors[eligible, 0], kind="stable")][:4]
    assert [c.match for c in found] == expected.tolist()
    assert [c.distance for c in found] == pytest.approx(10.0 - index.descriptors[expected, 0])
    with pytest.raises(ValueError, match="faiss"):
        index.query(q, labels, CandidateParams(backend="faiss"), distance_fn=reversed_distance)
    with pytest.raises(ValueError, match="distances"):
        index.query(q, labels, params, distance_fn=lambda a, b: np.zeros(3))


def test_empty_and_degenerate_queries():
    index = CandidateIndex()
    with pytest.raises(IndexError):
        index.query(0, np.zeros(0, np.int64), CandidateParams())
    index.add(_unit([1.0, 0.0]), 0.0)
    assert index.query(0, np.zeros(1, np.int64), CandidateParams(exclude_recent=0.0)) == []
    assert index.query(0, np.zeros(1, np.int64), CandidateParams(backend="faiss", exclude_recent=0.0)) == []
    index.add(None, 40.0)  # no descriptor: never a query, never a match
    index.add(_unit([1.0, 0.1]), 80.0)
    labels = np.array([0, 0, 0])
    assert index.query(1, labels, CandidateParams()) == []
    found = index.query(2, labels, CandidateParams())
    assert found == [Candidate(2, 0, pytest.approx(found[0].distance), 0, 0, 0)]
    assert index.query(2, np.array([0, 0, OUTSIDE]), CandidateParams()) == []  # OUTSIDE query: nothing
    assert index.query_with_stats(2, np.array([0, 0, OUTSIDE]), CandidateParams()) == ([], 1)
    assert index.query(2, None, CandidateParams(same_segment=False))[0].match_segment == OUTSIDE
    with pytest.raises(ValueError):
        index.query(2, None, CandidateParams())
    with pytest.raises(ValueError):
        index.query(2, np.array([0, 0]), CandidateParams())
    assert index.query(2, labels, CandidateParams(max_distance=1e-6)) == []
    with pytest.raises(ValueError):
        index.add(np.zeros(3, np.float32), 90.0)  # another shape
    with pytest.raises(ValueError):
        index.add(_unit([1.0, 0.0]), 10.0)  # path going backwards
    # an index that has no descriptor at all
    bare = CandidateIndex()
    bare.add(None, 0.0)
    bare.add(None, 50.0)
    assert bare.query(1, np.zeros(2, np.int64), CandidateParams(backend="faiss")) == []


def test_params_are_strict():
    assert CandidateParams().top_k == 3 and CandidateParams().same_segment
    with pytest.raises(ConfigError):
        load_model(CandidateParams, {"topk": 3})
    with pytest.raises(ConfigError):
        load_model(CandidateParams, {"backend": "annoy"})
