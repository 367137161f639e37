import cv2
import numpy as np

from train.evaluate.homography import match_pair


def test_matching_score_with_planted_matches():
    H = np.array([[1.0, 0, 10], [0, 1, -5], [0, 0, 1]])
    pts1 = np.array([[10.0 * i, 20.0] for i in range(10)])
    pts2 = pts1 + [10, -5]
    pts2[8:] += 50  # two keypoints of image 1 have no counterpart within 3 px
    kp1 = [cv2.KeyPoint(float(x), float(y), 3) for x, y in pts1]
    kp2 = [cv2.KeyPoint(float(x), float(y), 3) for x, y in pts2]
    desc = np.eye(10, dtype=np.float32)
    d2 = desc.copy()
    d2[[0, 1]] = d2[[1, 0]]  # descriptors 0 and 1 swapped: two wrong matches
    result = match_pair(kp1, desc, kp2, d2, H)
    assert result.matches == 10 and result.correspondences == 8
    assert result.correct == 6  # 2..7 right; 0, 1 swapped; 8, 9 out of reach
    assert result.matching_score == 6 / 8
