"""Descriptor matching: mutual nearest neighbours and Lowe's ratio test, by one matrix product.

Used by the COLMAP pipeline (:mod:`cvmrdesc.sfm`), scene building and evaluation, so they all match
the same way; for L2 descriptors the same pairs as ``cv2.BFMatcher(cv2.NORM_L2, crossCheck=True)``.
"""

from __future__ import annotations

import cv2
import numpy as np


def squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) squared Euclidean distances between the rows of (N, D) ``a`` and (M, D) ``b``, by one
    matrix product (may dip slightly below 0 by rounding)."""
    return (a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2 * a @ b.T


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

    Returns:
        (K, 2) int64.
    """
    if norm != cv2.NORM_L2:
        if ratio is not None:
            raise ValueError("the ratio test is implemented for NORM_L2 descriptors only")
        matches = cv2.BFMatcher(norm, crossCheck=True).match(desc1, desc2)
        return np.array([(m.queryIdx, m.trainIdx) for m in matches], np.int64).reshape(-1, 2)
    # one matrix product instead of BFMatcher's pairwise loop: 50x faster for 4,000 x 4,000 SIFT
    a, b = np.asarray(desc1, np.float32), np.asarray(desc2, np.float32)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2), np.int64)
    d = squared_distances(a, b)
    nearest2, nearest1 = d.argmin(axis=1), d.argmin(axis=0)
    i = np.flatnonzero(nearest1[nearest2] == np.arange(len(a)))
    if ratio is not None:
        i = i[passes_ratio_test(d[i], nearest2[i], ratio)]
    return np.c_[i, nearest2[i]].astype(np.int64)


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
