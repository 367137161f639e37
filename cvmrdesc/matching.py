"""Descriptor matching: mutual nearest neighbours and Lowe's ratio test, by one matrix product.

Used by the COLMAP pipeline (:mod:`cvmrdesc.sfm`), scene building and evaluation, so they all match
the same way; for L2 descriptors the same pairs as ``cv2.BFMatcher(cv2.NORM_L2, crossCheck=True)``, except
that all-zero rows (keypoints whose region shows none of the image) and rows that are not finite match
nothing, and at exact ties (twin descriptors, see :func:`mutual_nearest`).
"""

from __future__ import annotations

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
        desc1: (N, D) descriptors of image 1 (float, or uint8 for binary descriptors).
        desc2: (M, D) descriptors of image 2.
        norm: ``cv2.NORM_L2``, or ``cv2.NORM_HAMMING`` for binary descriptors (through BFMatcher).
        ratio: with L2, also keep only pairs whose nearest distance is below ``ratio`` times the second
            nearest in image 2 (Lowe's test; 0.8 is his value); None keeps every mutual pair.

    With L2, all-zero rows and rows that are not finite take no part: the pairs are the mutual nearest
    neighbours among the other rows, with their original indices (so a zero row cannot take a real row's
    partner either). Where several rows of ``desc1`` are exactly as near to a column as it gets, the
    first of those whose own nearest is that column is its partner (BFMatcher would take the first of
    them all, and so match none if that one's nearest were elsewhere).

    Raises:
        ValueError: ``ratio`` is not in (0, 1], or is given for binary descriptors.

    Returns:
        (K, 2) int64.
    """
    if norm != cv2.NORM_L2:
        if ratio is not None:
            raise ValueError("the ratio test is implemented for NORM_L2 descriptors only")
        matches = cv2.BFMatcher(norm, crossCheck=True).match(desc1, desc2)
        return np.array([(m.queryIdx, m.trainIdx) for m in matches], np.int64).reshape(-1, 2)
    if ratio is not None and not 0 < ratio <= 1:
        raise ValueError(f"ratio must be in (0, 1], got {ratio}")
    a, b = np.asarray(desc1, np.float32), np.asarray(desc2, np.float32)
    # zero rows (regions outside the image) take no part: a unit-length descriptor is 1 from each of them;
    # nor do non-finite ones, as one NaN would spread through every column's best
    rows1 = np.flatnonzero(a.any(axis=1) & np.isfinite(a).all(axis=1))
    rows2 = np.flatnonzero(b.any(axis=1) & np.isfinite(b).all(axis=1))
    if len(rows1) == 0 or len(rows2) == 0:
        return np.zeros((0, 2), np.int64)
    i, j = _mutual_rows(a[rows1], b[rows2], ratio)
    return np.c_[rows1[i], rows2[j]].astype(np.int64)


ROWS_PER_BLOCK = 1024  # 1,024 x 24,000 float32 distances: 98 MB, where one 24,000 x 24,000 matrix is 2.3 GB


def _mutual_rows(a: np.ndarray, b: np.ndarray, ratio: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``i`` of ``a`` and ``j`` of ``b`` that are each other's nearest (and pass the ratio test),
    ordered by ``i``; of rows tied at a column's best distance whose nearest it is, the first.

    One matrix product per block of rows gives minus half the squared distances,
    ``[a, -|a|^2/2, 1] . [b, 1, -|b|^2/2]``, so no N x M matrix is ever allocated whole and no pass
    over a block is spent on adding norms. A column's best is kept as a value, not an index: numpy's
    ``max(axis=0)`` is about 6x faster than ``argmax(axis=0)`` (3.4 against 22 ms for 1,024 x 12,000);
    a row is mutual when its best value is its column's best."""
    ones_a, ones_b = np.ones((len(a), 1), np.float32), np.ones((len(b), 1), np.float32)
    a_aug = np.hstack([a, -0.5 * (a * a).sum(1, keepdims=True), ones_a])
    b_aug = np.ascontiguousarray(np.hstack([b, ones_b, -0.5 * (b * b).sum(1, keepdims=True)]).T)
    nearest = np.empty(len(a), np.int64)
    row_best = np.empty(len(a), np.float32)
    column_best = np.full(len(b), -np.inf, np.float32)
    ratio_ok = np.ones(len(a), bool)
    for start in range(0, len(a), ROWS_PER_BLOCK):
        half_negative = a_aug[start : start + ROWS_PER_BLOCK] @ b_aug
        block = slice(start, start + len(half_negative))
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


def _passes_ratio_test(best: np.ndarray, second: np.ndarray, ratio: float) -> np.ndarray:
    """(K,) bool: Lowe's test on minus half the squared distances to the nearest and the second nearest
    (``-inf`` where there is no second, which passes)."""
    return np.maximum(-2.0 * best, 0.0) < ratio**2 * np.maximum(-2.0 * second, 0.0)
