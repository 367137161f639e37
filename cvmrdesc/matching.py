"""Descriptor matching: mutual nearest neighbours and Lowe's ratio test, by one matrix product.

Used by the COLMAP pipeline (:mod:`cvmrdesc.sfm`), scene building and evaluation, so they all match
the same way; for L2 descriptors the same pairs as ``cv2.BFMatcher(cv2.NORM_L2, crossCheck=True)``, except
that all-zero rows (keypoints whose region shows none of the image) and rows that are not finite match
nothing, and at exact ties (twin descriptors, see :func:`mutual_nearest`).
"""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np


def squared_distances(a: np.ndarray, b: np.ndarray, b_norms: np.ndarray | None = None) -> np.ndarray:
    """(N, M) squared Euclidean distances between the rows of (N, D) ``a`` and (M, D) ``b``, by one
    matrix product and in-place sums (may dip slightly below 0 by rounding); ``b_norms`` are ``b``'s
    squared row norms, when already computed."""
    d = a @ b.T
    d *= -2
    d += (a * a).sum(1)[:, None]
    d += (b * b).sum(1)[None] if b_norms is None else b_norms[None]
    return d


def mutual_nearest(
    desc1: np.ndarray, desc2: np.ndarray, norm: int = cv2.NORM_L2, ratio: float | None = None
) -> np.ndarray:
    """Index pairs (i, j) of mutual nearest neighbours, ordered by i.

    Args:
        desc1: (N, D) descriptors of image 1 (float, or uint8 for binary descriptors), or (N, K, D): K
            descriptors a keypoint, one per geometry hypothesis
            (:meth:`cvmrdesc.MRDescExtractor.compute_hypotheses`), two keypoints then being as far apart
            as their nearest pair of hypotheses (L2 only).
        desc2: (M, D) descriptors of image 2, or (M, L, D) with (N, K, D) ``desc1``.
        norm: ``cv2.NORM_L2``, or ``cv2.NORM_HAMMING`` for binary descriptors (through BFMatcher).
        ratio: with L2, also keep only pairs whose nearest distance is below ``ratio`` times the second
            nearest in image 2 (Lowe's test; 0.8 is his value); None keeps every mutual pair.

    With L2, all-zero rows and rows that are not finite take no part: the pairs are the mutual nearest
    neighbours among the other rows, with their original indices (so a zero row cannot take a real row's
    partner either); with hypotheses such a row stands for none, and a keypoint with no other takes no
    part. Where several rows of ``desc1`` are exactly as near to a column as it gets, the first of those
    whose own nearest is that column is its partner (BFMatcher would take the first of them all, and so
    match none if that one's nearest were elsewhere).

    Raises:
        ValueError: ``ratio`` is not in (0, 1], or is given for binary descriptors; descriptors that are not
            (N, D) or (N, K, D), of different lengths, or with hypotheses under another norm than L2.

    Returns:
        (K, 2) int64.
    """
    if norm != cv2.NORM_L2:
        if ratio is not None:
            raise ValueError("the ratio test is implemented for NORM_L2 descriptors only")
        if np.ndim(desc1) == 3 or np.ndim(desc2) == 3:
            raise ValueError("descriptors with hypotheses (N, K, D) are matched under NORM_L2 only")
        matches = cv2.BFMatcher(norm, crossCheck=True).match(desc1, desc2)
        return np.array([(m.queryIdx, m.trainIdx) for m in matches], np.int64).reshape(-1, 2)
    if ratio is not None and not 0 < ratio <= 1:
        raise ValueError(f"ratio must be in (0, 1], got {ratio}")
    if len(desc1) == 0 or len(desc2) == 0:
        return np.zeros((0, 2), np.int64)
    (a, rows1), (b, rows2) = (_usable_keypoints(d) for d in _hypotheses(desc1, desc2))
    if len(rows1) == 0 or len(rows2) == 0:
        return np.zeros((0, 2), np.int64)
    i, j = _mutual_rows(a, b, ratio)
    return np.c_[rows1[i], rows2[j]].astype(np.int64)


def _hypotheses(desc1: np.ndarray, desc2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both descriptor arrays as float32 (N, K, D) and (M, L, D): a plain (N, D) array is one hypothesis a
    keypoint.

    Raises:
        ValueError: not two or three dimensions, or descriptor lengths that differ.
    """
    a, b = (np.asarray(d, np.float32) for d in (desc1, desc2))
    for name, d in (("desc1", a), ("desc2", b)):
        if d.ndim not in (2, 3):
            raise ValueError(f"{name} must be (N, D) or (N, K, D), got shape {d.shape}")
    a, b = (d[:, None] if d.ndim == 2 else d for d in (a, b))
    if a.shape[2] != b.shape[2]:
        raise ValueError(f"descriptor lengths differ: {a.shape[2]} and {b.shape[2]}")
    return a, b


def _usable_keypoints(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The keypoints of (N, K, D) ``d`` that take part, and their indices. A hypothesis that is all zero (a region
    outside the image: a unit-length descriptor is 1 from it) or not finite (one NaN would spread through
    every column's best) is no hypothesis: the keypoint's first usable one stands in for it, and a keypoint
    with none takes no part."""
    usable = d.any(axis=2) & np.isfinite(d).all(axis=2)
    rows = np.flatnonzero(usable.any(axis=1))
    d, usable = d[rows], usable[rows]
    if not usable.all():
        keypoint, hypothesis = np.nonzero(~usable)
        d[keypoint, hypothesis] = d[keypoint, usable.argmax(axis=1)[keypoint]]
    return d, rows


ROWS_PER_BLOCK = 1024  # 1,024 x 24,000 float32 distances: 98 MB, where one 24,000 x 24,000 matrix is 2.3 GB


def _half_negative_blocks(a: np.ndarray, b: np.ndarray) -> Iterator[tuple[slice, np.ndarray]]:
    """Minus half the squared distances between the keypoints of (N, K, D) ``a`` and (M, L, D) ``b``, a block
    of ``a``'s keypoints at a time (:data:`ROWS_PER_BLOCK` x M distances in all): (their slice, (n, M)).

    One matrix product per block, ``[a, -|a|^2/2, 1] . [b, 1, -|b|^2/2]``, so no N x M matrix is ever allocated
    whole and no pass over a block is spent on adding norms; with hypotheses a keypoint pair's value is the
    largest over its K x L hypothesis pairs (the least distance)."""
    (n, per_a, dim), (m, per_b, _) = a.shape, b.shape
    # b hypothesis-major, so each hypothesis pair's distances below are whole contiguous rows of M
    a, b = a.reshape(n * per_a, dim), b.transpose(1, 0, 2).reshape(per_b * m, dim)
    a_aug = np.hstack([a, -0.5 * (a * a).sum(1, keepdims=True), np.ones((len(a), 1), np.float32)])
    b_aug = np.ascontiguousarray(
        np.hstack([b, np.ones((len(b), 1), np.float32), -0.5 * (b * b).sum(1, keepdims=True)]).T
    )
    step = max(1, ROWS_PER_BLOCK // (per_a * per_b))  # the block as large as without hypotheses
    for start in range(0, n, step):
        block = slice(start, min(start + step, n))
        half_negative = a_aug[block.start * per_a : block.stop * per_a] @ b_aug
        if per_a > 1 or per_b > 1:
            # pair by pair: numpy's max over two strided axes measured 14x slower than these maxima
            pairs = half_negative.reshape(-1, per_a, per_b, m)
            best = pairs[:, 0, 0].copy()
            for k, j in list(np.ndindex(per_a, per_b))[1:]:
                np.maximum(best, pairs[:, k, j], out=best)
            half_negative = best
        yield block, half_negative


def _mutual_rows(a: np.ndarray, b: np.ndarray, ratio: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints ``i`` of ``a`` and ``j`` of ``b`` ((N, K, D), (M, L, D)) that are each other's nearest (and pass
    the ratio test), ordered by ``i``; of keypoints tied at a column's best distance whose nearest it is, the
    first.

    A column's best is kept as a value, not an index: numpy's ``max(axis=0)`` is about 6x faster than
    ``argmax(axis=0)`` (3.4 against 22 ms for 1,024 x 12,000); a row is mutual when its best value is its
    column's best."""
    nearest = np.empty(len(a), np.int64)
    row_best = np.empty(len(a), np.float32)
    column_best = np.full(len(b), -np.inf, np.float32)
    ratio_ok = np.ones(len(a), bool)
    for block, half_negative in _half_negative_blocks(a, b):
        nearest[block] = half_negative.argmax(axis=1)
        at_nearest = np.arange(len(half_negative)), nearest[block]
        row_best[block] = half_negative[at_nearest]
        np.maximum(column_best, half_negative.max(axis=0), out=column_best)
        if ratio is not None:
            half_negative[at_nearest] = -np.inf
            ratio_ok[block] = _passes_ratio_test(row_best[block], half_negative.max(axis=1), ratio)
    i = np.flatnonzero(row_best >= column_best[nearest])
    _, first = np.unique(nearest[i], return_index=True)  # rows tied at a column's best: the first
    i = np.sort(i[first])
    i = i[ratio_ok[i]]  # after the ties, as before: a tied first row that fails leaves its column unmatched
    return i, nearest[i]


def nearest_neighbours(desc1: np.ndarray, desc2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each keypoint of image 1's nearest in image 2 under L2, and the distance, for (N, D) or (N, K, D)
    descriptors as :func:`mutual_nearest` takes them: unusable hypotheses are replaced as there, image 2's
    keypoints without a usable one are no candidates, and every keypoint of image 1 gets a nearest (one
    without a usable hypothesis is measured as all zero).

    Raises:
        ValueError: as :func:`mutual_nearest` for the shapes.

    Returns:
        (N,) int64 indices into ``desc2`` and (N,) float32 distances; empty when either side is empty or
        image 2 has no usable keypoint.
    """
    empty = np.zeros(0, np.int64), np.zeros(0, np.float32)
    if len(desc1) == 0 or len(desc2) == 0:
        return empty
    a, b = _hypotheses(desc1, desc2)
    b, candidates = _usable_keypoints(b)
    if len(candidates) == 0:
        return empty
    filled, rows = _usable_keypoints(a)
    a = np.zeros_like(a)
    a[rows] = filled
    nearest, distance = np.zeros(len(a), np.int64), np.zeros(len(a), np.float32)
    for block, half_negative in _half_negative_blocks(a, b):
        nearest[block] = half_negative.argmax(axis=1)
        distance[block] = np.sqrt(np.maximum(-2.0 * half_negative[np.arange(len(half_negative)), nearest[block]], 0.0))
    return candidates[nearest], distance


def _passes_ratio_test(best: np.ndarray, second: np.ndarray, ratio: float) -> np.ndarray:
    """(K,) bool: Lowe's test on minus half the squared distances to the nearest and the second nearest
    (``-inf`` where there is no second, which passes)."""
    return np.maximum(-2.0 * best, 0.0) < ratio**2 * np.maximum(-2.0 * second, 0.0)
