"""The core-slice acceptance check on Oxford graf; skipped where the shared data is absent."""

import cv2
import numpy as np
import pytest

from tests.helpers import DATA
from train.geometry import corner_error

GRAF = DATA / "eval" / "oxford-graf"
pytestmark = pytest.mark.skipif(
    not (GRAF / "img1.png").exists(), reason=f"Oxford graf not found at {GRAF} (set CVMRDESC_DATA to the data folder)"
)


@pytest.fixture(scope="module")
def described(extractor):
    sift = cv2.SIFT_create(2000)
    out = []
    for k in range(1, 7):
        image = cv2.imread(str(GRAF / f"img{k}.png"), cv2.IMREAD_GRAYSCALE)
        keypoints = sift.detect(image, None)
        kept, desc = extractor.compute(image, keypoints)
        assert len(kept) == len(keypoints) and desc.shape == (len(keypoints), 128) and desc.dtype == np.float32
        out.append((image, kept, desc))
    return out


@pytest.mark.parametrize("k", [2, 3])
def test_graf_homography_recovered(described, k):
    (image1, kp1, d1), (_, kp2, d2) = described[0], described[k - 1]
    matches = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(d1, d2)
    src = np.float32([kp1[m.queryIdx].pt for m in matches])
    dst = np.float32([kp2[m.trainIdx].pt for m in matches])
    H, _ = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
    assert corner_error(H, np.loadtxt(GRAF / f"H1to{k}p"), image1.shape) < 5.0


@pytest.mark.parametrize("name, floor", [("mrdesc", 0.465), ("mrdesc-fast", 0.45)])
def test_graf_matching_score_floor(name, floor):
    """The model card's figures (0.471 for 0.5.0, 0.457 for the fast network): 2,000 SIFT keypoints per
    image, mutual nearest neighbours, 3 px, averaged over graf 1-2 .. 1-6; a model or sampler change that
    loses quality fails here."""
    from train.evaluate.descriptors import make
    from train.evaluate.homography import load_sequence, sequence_scores, summary

    images, homographies = load_sequence(GRAF)
    score = summary(sequence_scores(images, homographies, make(name), num_keypoints=2000, threshold=3.0))
    assert score["mean_matching_score"] >= floor
