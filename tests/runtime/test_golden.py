"""Golden test of the shipped model: its descriptors of fixed keypoints on a scikit-image photo are the
stored ones (tests/data/golden-mrdesc.npy), so a change of the model file, the patch sampler or the
runtime that moves a descriptor shows here."""

from pathlib import Path

import cv2
import numpy as np

import cvmrdesc
from cvmrdesc import MRDescExtractor

GOLDEN = Path(__file__).resolve().parents[1] / "data" / "golden-mrdesc.npy"
# (x, y, size, angle): a 4 x 4 grid over the astronaut's face, suit and background, sizes 4 to 16 px
KEYPOINTS = [(96.0 + 96 * (k % 4), 80.0 + 110 * (k // 4), 4.0 + 4 * (k % 4), 22.5 * k) for k in range(16)]


def golden_descriptors(photo: np.ndarray) -> np.ndarray:
    """(16, 128) float32 descriptors of ``KEYPOINTS`` by the shipped fp32 model."""
    keypoints = [cv2.KeyPoint(x, y, size, angle) for x, y, size, angle in KEYPOINTS]
    kept, descriptors = MRDescExtractor.create(precision="fp32", num_threads=1).compute(photo, keypoints)
    assert len(kept) == len(keypoints)
    return descriptors


def test_shipped_model_gives_the_stored_descriptors(photo):
    want = np.load(GOLDEN, allow_pickle=False)
    got = golden_descriptors(photo)
    assert got.shape == want.shape == (16, 128) and got.dtype == want.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)
    assert MRDescExtractor.create().model_info.version == cvmrdesc.__version__
