"""Matching figures shared by training (validation) and evaluation: the matching score and AP of an
image pair under a known homography, and ROC / FPR95 of labelled patch pairs. A leaf module: numpy,
OpenCV, :mod:`cvmrdesc.matching` and :mod:`train.geometry`.

Matching score of a pair (1 -> 2): mutual nearest neighbours in descriptor space whose keypoint in
image 1, mapped by H, lands within ``threshold`` pixels of its match in image 2, divided by the number
of keypoints in image 1 that have any keypoint of image 2 within ``threshold`` after the mapping (the
ground-truth correspondences).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from cvmrdesc.matching import mutual_nearest, nearest_neighbours
from train.geometry import corner_error, project


@dataclass
class PairResult:
    """Matching figures of one image pair.

    Attributes:
        matches: mutual nearest neighbours.
        correct: of those, within the threshold under the true homography.
        correspondences: keypoints of image 1 with a keypoint of image 2 within the threshold.
        average_precision: AP of the nearest-neighbour matches ranked by descriptor distance, recall taken
            over ``correspondences``.
        corner_error: mean distance (px) between the image-1 corners mapped by the RANSAC homography of
            the mutual matches and by the true one; inf when no homography was found.
    """

    matches: int
    correct: int
    correspondences: int
    average_precision: float
    corner_error: float

    @property
    def matching_score(self) -> float:
        return self.correct / max(self.correspondences, 1)


def average_precision(distances: np.ndarray, correct: np.ndarray, positives: int) -> float:
    """AP of matches ranked by ascending distance, with ``positives`` relevant items in all."""
    if positives == 0:
        return 0.0
    hits = np.asarray(correct, bool)[np.argsort(distances, kind="stable")]
    precision = np.cumsum(hits) / np.arange(1, len(hits) + 1)
    return float(precision[hits].sum() / positives)


def _nearest_distance(mapped: np.ndarray, points: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """(N,) distance (px) of each of (N, 2) ``mapped`` to its nearest of (M, 2) ``points``; chunks of rows
    bound the memory for large keypoint sets."""
    nearest = np.full(len(mapped), np.inf)
    for start in range(0, len(mapped), chunk):
        d = np.linalg.norm(mapped[start : start + chunk, None] - points[None], axis=2)
        nearest[start : start + chunk] = d.min(axis=1)
    return nearest


def match_pair(
    kp1: Sequence[cv2.KeyPoint],
    desc1: np.ndarray,
    kp2: Sequence[cv2.KeyPoint],
    desc2: np.ndarray,
    H: np.ndarray,
    threshold: float = 3.0,
    norm: int = cv2.NORM_L2,
    shape: tuple[int, int] | None = None,
) -> PairResult:
    """Score one pair against the homography ``H`` (image 1 -> image 2); ``shape`` (h, w) of image 1
    enables the homography estimate. ``desc1``, ``desc2``: (N1, D), (N2, D) descriptors, row i for keypoint i,
    or (N1, K, D), (N2, L, D) with geometry hypotheses (matched by their least distance)."""
    p1 = np.array([k.pt for k in kp1], np.float64).reshape(-1, 2)
    p2 = np.array([k.pt for k in kp2], np.float64).reshape(-1, 2)
    if len(p1) == 0 or len(p2) == 0:
        return PairResult(0, 0, 0, 0.0, float("inf"))
    mapped = project(H, p1)
    correspondences = int((_nearest_distance(mapped, p2) < threshold).sum())
    pairs = mutual_nearest(desc1, desc2, norm)
    err = np.linalg.norm(mapped[pairs[:, 0]] - p2[pairs[:, 1]], axis=1)
    query, train, distance = nearest_matches(desc1, desc2, norm)
    nn_err = np.linalg.norm(mapped[query] - p2[train], axis=1)
    ap = average_precision(distance, nn_err < threshold, correspondences)
    H_est = None
    if shape is not None and len(pairs) >= 4:
        H_est, _ = cv2.findHomography(p1[pairs[:, 0]], p2[pairs[:, 1]], cv2.RANSAC, threshold)
    return PairResult(
        len(pairs), int((err < threshold).sum()), correspondences, ap, corner_error(H_est, H, shape or (0, 0))
    )


def nearest_matches(desc1: np.ndarray, desc2: np.ndarray, norm: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every image-1 keypoint's nearest in image 2: (query, train, distance) arrays. Descriptors with
    hypotheses ((N, K, D), :func:`cvmrdesc.matching.nearest_neighbours`) by their least distance, others by
    ``cv2.BFMatcher``, whose figures the recorded tables have."""
    if np.ndim(desc1) == 3 or np.ndim(desc2) == 3:
        train, distance = nearest_neighbours(desc1, desc2)
        return np.arange(len(train)), train, distance
    nn = cv2.BFMatcher(norm).match(*(np.ascontiguousarray(d) for d in (desc1, desc2)))
    return (
        np.array([m.queryIdx for m in nn], np.int64),
        np.array([m.trainIdx for m in nn], np.int64),
        np.array([m.distance for m in nn], np.float64),
    )


def match_warped_pairs(
    pairs: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    describe: Callable[[np.ndarray, Sequence[cv2.KeyPoint]], np.ndarray],
    num_keypoints: int,
    norm: int = cv2.NORM_L2,
) -> list[PairResult]:
    """:func:`match_pair` of each (source, warped, H) pair, with SIFT (``num_keypoints``) detected
    independently in each view and ``describe(image, keypoints)`` giving their descriptors."""
    detector = cv2.SIFT_create(num_keypoints)
    results = []
    for image, warped, H in pairs:
        k1, k2 = detector.detect(image, None), detector.detect(warped, None)
        results.append(match_pair(k1, describe(image, k1), k2, describe(warped, k2), H, norm=norm))
    return results


def roc_curve(distances: np.ndarray, matching: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """False and true positive rates as the acceptance threshold sweeps over the sorted distances.

    Args:
        distances: (P,) descriptor distances of the pairs (smaller = more alike).
        matching: (P,) bool, True for matching pairs.

    Returns:
        (fpr, tpr), each (P,) float64, the rates when the k smallest distances are accepted.
    """
    matching = np.asarray(matching, bool)
    if matching.all() or not matching.any():
        raise ValueError("need both matching and non-matching pairs")
    order = np.argsort(distances, kind="stable")
    hits = matching[order]
    return np.cumsum(~hits) / (~hits).sum(), np.cumsum(hits) / hits.sum()


def fpr_at_recall(distances: np.ndarray, matching: np.ndarray, recall: float = 0.95) -> float:
    """False positive rate at the first threshold whose true positive rate reaches ``recall`` (FPR95)."""
    fpr, tpr = roc_curve(distances, matching)
    return float(fpr[np.searchsorted(tpr, recall - 1e-12)])


def pair_distances(descriptors: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(P,) Euclidean distances between the rows of (N, D) ``descriptors`` named by (P, 2) ``pairs``."""
    return np.linalg.norm(descriptors[pairs[:, 0]] - descriptors[pairs[:, 1]], axis=1)
