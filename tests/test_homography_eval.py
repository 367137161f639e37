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


def test_homography_cli_on_a_generated_sequence(tmp_path, photo):
    import json

    from tests.conftest import warp_about_centre
    from train.evaluate.homography import main

    cv2.imwrite(str(tmp_path / "img1.png"), photo)
    for k, angle in ((2, 10), (3, 25)):
        H = warp_about_centre(photo.shape, angle, 0.9)
        cv2.imwrite(str(tmp_path / f"img{k}.png"), cv2.warpPerspective(photo, H, photo.shape[::-1]))
        np.savetxt(tmp_path / f"H1to{k}p", H)
    out = tmp_path / "r.json"
    main([str(tmp_path), "--descriptors", "sift", "mrdesc", "--keypoints", "500", "--json", str(out)])
    results = json.loads(out.read_text())["results"]
    for name in ("sift", "mrdesc"):
        assert len(results[name]["matching_score"]) == 2
        assert 0.3 < results[name]["mean"] <= 1.0
