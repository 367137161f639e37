"""Descriptor matching: mutual nearest neighbours and Lowe's ratio test, by one matrix product.

Used by the COLMAP pipeline (:mod:`cvmrdesc.sfm`), scene building and evaluation, so they all match
the same way; for L2 descriptors the same pairs as ``cv2.BFMatcher(cv2.NORM_L2, crossCheck=True)``, except
that all-zero rows (keypoints whose region shows none of the image) match nothing.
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

    With L2, all-zero rows take no part: the pairs are the mutual nearest neighbours among the other rows,
    with their original indices (so a zero row cannot take a real row's partner either).

    Returns:
        (K, 2) int64.
    """
    if norm != cv2.NORM_L2:
        if ratio is not None:
            raise ValueError("the ratio test is implemented for NORM_L2 descriptors only")
        matches = cv2.BFMatcher(norm, crossCheck=True).match(desc1, desc2)
        return np.array([(m.queryIdx, m.trainIdx) for m in matches], np.int64).reshape(-1, 2)
    a, b = np.asarray(desc1, np.float32), np.asarray(desc2, np.float32)
    # zero rows (regions outside the image) take no part: a unit-length descriptor is 1 from each of them
    rows1, rows2 = np.flatnonzero(a.any(axis=1)), np.flatnonzero(b.any(axis=1))
    if len(rows1) == 0 or len(rows2) == 0:
        return np.zeros((0, 2), np.int64)
    nearest2, nearest1, ratio_ok = _nearest_both_ways(a[rows1], b[rows2], ratio)
    i = np.flatnonzero((nearest1[nearest2] == np.arange(len(rows1))) & ratio_ok)
    return np.c_[rows1[i], rows2[nearest2[i]]].astype(np.int64)


ROWS_PER_BLOCK = 1024  # 1,024 x 8,192 float32 distances: 32 MB, where one 8,192 x 8,192 matrix is 256 MB


def _nearest_both_ways(a: np.ndarray, b: np.ndarray, ratio: float | None) -> tuple[np.ndarray, ...]:
    """Nearest row of ``b`` for each row of ``a``, nearest row of ``a`` for each row of ``b``, and for
    each row of ``a`` whether it passes the ratio test (all True without one), from blocks of rows:
    one matrix product each instead of BFMatcher's pairwise loop (50x faster for 4,000 x 4,000 SIFT),
    in blocks of rows, so that no N x M matrix is ever allocated whole (8,192 x 8,192: 0.61 s instead of
    0.82 s, 2.1 s on a first call, measured on 2 cores; same pairs)."""
    b_norms = (b * b).sum(1)
    nearest2 = np.empty(len(a), np.int64)
    ratio_ok = np.ones(len(a), bool)
    column_best = np.full(len(b), np.inf, np.float32)
    nearest1 = np.zeros(len(b), np.int64)
    for start in range(0, len(a), ROWS_PER_BLOCK):
        block = a[start : start + ROWS_PER_BLOCK]
        d = squared_distances(block, b, b_norms)
        rows = d.argmin(axis=1)
        nearest2[start : start + len(block)] = rows
        if ratio is not None:
            ratio_ok[start : start + len(block)] = passes_ratio_test(d, rows, ratio)
        best_in_block = d.argmin(axis=0)
        values = d[best_in_block, np.arange(len(b))]
        better = values < column_best  # strictly: the first row wins ties, as one argmin over all rows
        column_best[better], nearest1[better] = values[better], best_in_block[better] + start
    return nearest2, nearest1, ratio_ok


def passes_ratio_test(squared: np.ndarray, nearest: np.ndarray, ratio: float) -> np.ndarray:
    """(K,) bool: the nearest distance of each row of (K, M) ``squared`` is below ``ratio`` times the
    second nearest (always True with a single candidate)."""
    if squared.shape[1] < 2:
        return np.ones(len(squared), bool)
    rows = np.arange(len(squared))
    best = np.maximum(squared[rows, nearest], 0.0)
    others = squared.copy()
    others[rows, nearest] = np.inf
    return best < ratio**2 * np.maximum(others.min(axis=1), 0.0)
