"""The descriptors the samples offer (``--descriptor``): MRDesc's two shipped networks and SIFT's own."""

from __future__ import annotations

import cv2
import numpy as np

from cvmrdesc import MRDescExtractor

DESCRIPTORS = {"mrdesc": "standard", "mrdesc-fast": "fast", "sift": None}  # name -> MRDesc variant


def describer(name: str, sift: cv2.Feature2D) -> cv2.Feature2D | MRDescExtractor:
    """What describes keypoints for ``--descriptor name``: an MRDesc extractor, or ``sift`` itself."""
    if name not in DESCRIPTORS:
        raise ValueError(f"descriptor must be one of {tuple(DESCRIPTORS)}, got {name!r}")
    variant = DESCRIPTORS[name]
    return sift if variant is None else MRDescExtractor.create(variant=variant)


def in_one_pass(detector: cv2.Feature2D, extractor: cv2.Feature2D | MRDescExtractor) -> bool:
    """Whether ``extractor`` describes ``detector``'s own keypoints (SIFT's), so that both run in one pass."""
    return extractor is detector


def detect_and_describe(
    detector: cv2.Feature2D, extractor: cv2.Feature2D | MRDescExtractor, image: np.ndarray
) -> tuple[tuple[cv2.KeyPoint, ...], np.ndarray]:
    """``detector``'s keypoints on ``image`` and their descriptors from ``extractor`` (what :func:`describer`
    gave). SIFT describing its own keypoints does both in one pass, as a SIFT user would: detect then compute
    builds its scale space twice, for the same keypoints and descriptors (docs/RESULTS.md, Speed, "SIFT's
    tracker in one pass")."""
    if in_one_pass(detector, extractor):
        return detector.detectAndCompute(image, None)
    return extractor.compute(image, detector.detect(image, None))
