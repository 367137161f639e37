"""The descriptors the samples offer (``--descriptor``): MRDesc's two shipped networks and SIFT's own."""

from __future__ import annotations

import cv2

from cvmrdesc import MRDescExtractor

DESCRIPTORS = {"mrdesc": "standard", "mrdesc-fast": "fast", "sift": None}  # name -> MRDesc variant


def describer(name: str, sift: cv2.Feature2D) -> cv2.Feature2D | MRDescExtractor:
    """What describes keypoints for ``--descriptor name``: an MRDesc extractor, or ``sift`` itself."""
    if name not in DESCRIPTORS:
        raise ValueError(f"descriptor must be one of {tuple(DESCRIPTORS)}, got {name!r}")
    variant = DESCRIPTORS[name]
    return sift if variant is None else MRDescExtractor.create(variant=variant)
