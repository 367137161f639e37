import cv2
import numpy as np
import pytest

from cvmrdesc.matching import mutual_nearest, nearest_neighbours


def test_mutual_nearest_neighbours_of_known_points():
    a = np.array([[0, 0], [10, 0], [0, 10], [50, 50]], np.float32) + 1  # + 1: no all-zero row (they match nothing)
    b = np.array([[0.5, 0], [10, 0.4], [25, 25], [0, 9]], np.float32) + 1
    assert mutual_nearest(a, b).tolist() == [[0, 0], [1, 1], [2, 3]]  # (50, 50)'s nearest, (25, 25), prefers (10, 0)
    assert mutual_nearest(a, b[:0]).shape == (0, 2)


def test_ratio_test_drops_ambiguous_matches():
    a = np.array([[1, 1], [10, 1]], np.float32)
    b = np.array([[1, 1.1], [10, 1], [10, 1.5]], np.float32)  # a[1] has two candidates at 0 and 0.5
    assert mutual_nearest(a, b, ratio=0.8).tolist() == [[0, 0], [1, 1]]
    b[1:] = [[10, 1.5], [10, 0.5]]  # now two equally near candidates
    assert mutual_nearest(a, b).tolist() == [[0, 0], [1, 1]]
    assert mutual_nearest(a, b, ratio=0.8).tolist() == [[0, 0]]
    assert mutual_nearest(a, b[:1], ratio=0.8).tolist() == [[0, 0]]  # one candidate: nothing to compare


def test_binary_descriptors_use_hamming():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (20, 32), dtype=np.uint8)
    found = mutual_nearest(a, a[::-1].copy(), cv2.NORM_HAMMING)
    assert sorted(found.tolist()) == [[i, 19 - i] for i in range(20)]


def test_blocks_of_rows_give_the_pairs_of_one_whole_matrix():
    rng = np.random.default_rng(1)
    a = rng.standard_normal((2500, 16)).astype(np.float32)  # three blocks of rows, the last one short
    b = np.concatenate([a[:1200] + 0.05 * rng.standard_normal((1200, 16)), rng.standard_normal((800, 16))])
    b = b.astype(np.float32)
    d = ((a[:, None] - b[None]) ** 2).sum(-1)
    nearest2, nearest1 = d.argmin(1), d.argmin(0)
    i = np.flatnonzero(nearest1[nearest2] == np.arange(len(a)))
    assert mutual_nearest(a, b).tolist() == np.c_[i, nearest2[i]].tolist()
    second = np.partition(d, 1, axis=1)[:, 1]
    keep = i[d[i, nearest2[i]] < 0.8**2 * second[i]]
    assert mutual_nearest(a, b, ratio=0.8).tolist() == np.c_[keep, nearest2[keep]].tolist()


def test_zero_rows_match_nothing_and_the_others_keep_their_indices():
    rng = np.random.default_rng(2)
    a = rng.standard_normal((6, 8)).astype(np.float32)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = a[::-1].copy()
    b[0] = 0  # a[5]'s twin gone: a region outside image 2
    far = -a[0]  # unit length, 2 from a[0]: a zero row (1 from it) would be its nearest
    a[1], b[4] = 0, far  # b[4] was a[1]'s twin
    crossed = {(m.queryIdx, m.trainIdx) for m in cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(a, b)}
    assert (1, 0) in crossed  # BFMatcher pairs the two zero rows
    assert mutual_nearest(a, b).tolist() == [[0, 5], [2, 3], [3, 2], [4, 1]]
    assert mutual_nearest(a, np.zeros_like(b)).shape == (0, 2)


def test_of_rows_tied_at_a_columns_best_only_the_first_is_matched():
    a = np.array([[5, 5], [1, 0], [1, 0]], np.float32)  # rows 1 and 2 are twins, both nearest to b[0]
    b = np.array([[1, 0.1], [5, 5.2]], np.float32)
    assert mutual_nearest(a, b).tolist() == [[0, 1], [1, 0]]
    assert mutual_nearest(a[[1, 2, 0]], b).tolist() == [[0, 0], [2, 1]]
    # rows 0 and 1 are both 1 from b[0]; row 0 fails the ratio test (b[1] is 1.05 from it): b[0] stays
    # unmatched, as with one argmin over all rows, instead of going to row 1
    a = np.array([[1, 1], [-1, 1]], np.float32)
    b = np.array([[0, 1], [2.05, 1]], np.float32)
    assert mutual_nearest(a, b).tolist() == [[0, 0]]
    assert mutual_nearest(a, b, ratio=0.8).tolist() == []


def test_rows_that_are_not_finite_match_nothing_and_spoil_no_other_pair():
    rng = np.random.default_rng(3)
    a = rng.standard_normal((50, 8)).astype(np.float32)
    b = a + 0.01
    a[7, 2], b[9, 0] = np.nan, np.inf
    expected = [[i, i] for i in range(50) if i not in (7, 9)]
    assert mutual_nearest(a, b).tolist() == expected


def test_a_ratio_outside_0_1_is_refused():
    a = np.ones((2, 4), np.float32)
    for ratio in (0, -0.5, 1.5):
        with pytest.raises(ValueError, match="ratio must be in"):
            mutual_nearest(a, a, ratio=ratio)


def _least_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) least distance over the hypothesis pairs of (N, K, D) ``a`` and (M, L, D) ``b``, the slow way."""
    return np.sqrt(((a[:, :, None, None] - b[None, None]) ** 2).sum(-1)).min(axis=(1, 3))


def test_hypotheses_match_by_their_least_distance(monkeypatch):
    monkeypatch.setattr("cvmrdesc.matching.ROWS_PER_BLOCK", 24)  # blocks of 6 keypoints, the last one short
    rng = np.random.default_rng(2)
    a = rng.standard_normal((70, 2, 8)).astype(np.float32)
    b = np.concatenate([a[:40, ::-1] + 0.05 * rng.standard_normal((40, 2, 8)), rng.standard_normal((30, 2, 8))])
    b = b.astype(np.float32)
    b[:20, 1] = rng.standard_normal((20, 8))  # half the true partners keep only one hypothesis close
    d = _least_distances(a, b)
    nearest2, nearest1 = d.argmin(1), d.argmin(0)
    i = np.flatnonzero(nearest1[nearest2] == np.arange(len(a)))
    found = mutual_nearest(a, b)
    assert found.tolist() == np.c_[i, nearest2[i]].tolist()
    assert set(range(40)) <= set(found[:, 0].tolist()) and (found[:40, 1] == np.arange(40)).all()
    # neither hypothesis alone finds them all, and one hypothesis a keypoint is the plain matching
    assert all(len(mutual_nearest(a[:, k], b[:, k])) < 40 for k in (0, 1))
    assert mutual_nearest(a[:, :1], b[:, :1]).tolist() == mutual_nearest(a[:, 0], b[:, 0]).tolist()
    train, distance = nearest_neighbours(a, b)
    assert train.tolist() == nearest2.tolist()
    np.testing.assert_allclose(distance, d.min(1), rtol=1e-4, atol=1e-4)
    three = np.concatenate([b, rng.standard_normal((70, 1, 8)).astype(np.float32)], axis=1)  # L = 3 against K = 2
    d = _least_distances(a, three)
    nearest2, nearest1 = d.argmin(1), d.argmin(0)
    i = np.flatnonzero(nearest1[nearest2] == np.arange(len(a)))
    assert mutual_nearest(a, three).tolist() == np.c_[i, nearest2[i]].tolist()


def test_hypotheses_that_cannot_be_matched_are_refused():
    a = np.ones((3, 2, 8), np.float32)
    with pytest.raises(ValueError, match="descriptor lengths differ"):
        mutual_nearest(a, np.ones((3, 2, 4), np.float32))
    with pytest.raises(ValueError, match=r"\(N, D\) or \(N, K, D\)"):
        mutual_nearest(a[None], a)
    with pytest.raises(ValueError, match="NORM_L2 only"):
        mutual_nearest(a.astype(np.uint8), a.astype(np.uint8), cv2.NORM_HAMMING)
    zero = a.copy()
    zero[1] = 0.0  # a keypoint whose every hypothesis is zero (no region) takes no part
    assert 1 not in mutual_nearest(zero, a)[:, 0]


def test_an_unusable_hypothesis_stands_for_none():
    rng = np.random.default_rng(3)
    a = rng.standard_normal((30, 2, 8)).astype(np.float32)
    a /= np.linalg.norm(a, axis=2, keepdims=True)
    b = (a + 0.01 * rng.standard_normal(a.shape)).astype(np.float32)
    a[:10, 1] = 0.0  # regions outside the image at one geometry: two zero rows would be at distance 0
    b[20:, 1] = 0.0
    b[10:20, 0] = np.nan
    assert mutual_nearest(a, b).tolist() == [[i, i] for i in range(30)]
    train, distance = nearest_neighbours(a, b)
    assert train.tolist() == list(range(30)) and distance.max() < 0.1
    b[5] = 0.0  # no usable hypothesis left: no candidate
    assert 5 not in mutual_nearest(a, b)[:, 1] and 5 not in nearest_neighbours(a, b)[0]
