"""Classic descriptors shared by scene building and evaluation. A leaf module (numpy only)."""

from __future__ import annotations

import numpy as np


def rootsift(descriptors: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelovic and Zisserman 2012) of (N, 128) SIFT descriptors: L1-normalise, then take the
    square root; (N, 128) float32, compared with L2 like SIFT but more reliable."""
    d = descriptors / np.maximum(np.abs(descriptors).sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d).astype(np.float32)
