import warnings

import cv2
import numpy as np
import pytest

from train.evaluate.homography import load_sequence, summary
from train.geometry import corner_error
from train.metrics import PairResult, average_precision, match_pair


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
    assert result.corner_error == float("inf")  # no image shape given: no homography estimate


def test_average_precision_known_ranking():
    # Ranked: hit, miss, hit, miss; 4 relevant items in all -> (1/1 + 2/3) / 4.
    assert average_precision(np.array([0.1, 0.2, 0.3, 0.4]), np.array([1, 0, 1, 0]), 4) == pytest.approx(
        (1 + 2 / 3) / 4
    )
    assert average_precision(np.array([0.5]), np.array([True]), 0) == 0.0


def test_corner_error_and_summary():
    H = np.eye(3)
    shifted = np.array([[1.0, 0, 3], [0, 1, 4], [0, 0, 1]])
    assert corner_error(shifted, H, (10, 20)) == pytest.approx(5.0)
    results = [PairResult(1, 1, 2, 0.5, 0.5), PairResult(1, 0, 1, 0.0, 4.0), PairResult(0, 0, 0, 0.0, np.inf)]
    s = summary(results)
    assert s["mean_matching_score"] == pytest.approx(0.5 / 3) and s["mAP"] == pytest.approx(0.5 / 3)
    assert (s["H_accuracy@1px"], s["H_accuracy@3px"], s["H_accuracy@5px"]) == pytest.approx((1 / 3, 1 / 3, 2 / 3))


def test_hpatches_layout(tmp_path, photo):
    bgr = cv2.cvtColor(photo, cv2.COLOR_GRAY2BGR)  # HPatches ships colour PPMs
    cv2.imwrite(str(tmp_path / "1.ppm"), bgr)
    cv2.imwrite(str(tmp_path / "2.ppm"), np.ascontiguousarray(bgr[::-1]))
    np.savetxt(tmp_path / "H_1_2", np.eye(3))
    images, homographies = load_sequence(tmp_path)
    assert len(images) == 2 and images[1].shape == photo.shape and np.allclose(homographies[0], np.eye(3))


def test_homography_cli_on_a_generated_sequence(tmp_path, photo):
    import json

    from tests.helpers import train_command, warp_about_centre

    cv2.imwrite(str(tmp_path / "img1.png"), photo)
    for k, angle in ((2, 10), (3, 25)):
        H = warp_about_centre(photo.shape, angle, 0.9)
        cv2.imwrite(str(tmp_path / f"img{k}.png"), cv2.warpPerspective(photo, H, photo.shape[::-1]))
        np.savetxt(tmp_path / f"H1to{k}p", H)
    out = tmp_path / "out"
    train_command(
        [
            "evaluate",
            "homography",
            str(tmp_path),
            "--descriptors",
            "sift",
            "mrdesc",
            "teblid",
            "--keypoints",
            "500",
            "--patches",
            "normalized",
            "unnormalized",
            "--out",
            str(out),
        ]
    )
    results = json.loads((out / "results.json").read_text())["results"]
    for name in ("sift", "mrdesc", "teblid"):
        entry = results[f"{name} (normalized)"]
        assert len(entry["matching_score"]) == 2 and 0.3 < entry["mean_matching_score"] <= 1.0
        assert 0 < entry["mAP"] <= 1 and entry["H_accuracy@5px"] == 1.0  # mild warps: both homographies found
    # Upright patches lose to oriented ones under a 25-degree rotation.
    assert results["mrdesc (unnormalized)"]["matching_score"][1] < results["mrdesc (normalized)"]["matching_score"][1]
    assert (out / "matching_score.png").exists() and "| mrdesc (normalized) |" in (out / "table.md").read_text()


def test_registry_passes_the_patch_geometry_to_mrdesc(photo):
    """max_anisotropy and shape_iterations reach the extractor of every MRDesc describer."""
    from cvmrdesc import MRDescExtractor
    from train.evaluate.descriptors import make

    keypoints = cv2.SIFT_create(50).detect(photo, None)
    for name, precision, variant in (
        ("mrdesc", "fp32", "standard"),
        ("mrdesc-int8", "int8", "standard"),
        ("mrdesc-fast", "fp32", "fast"),
        ("mrdesc-fast-int8", "int8", "fast"),
    ):
        square = make(name, max_anisotropy=1.0)(photo, keypoints)
        shaped = make(name, max_anisotropy=2.5)(photo, keypoints)
        with warnings.catch_warnings():  # int8 runs unfused, with a warning, where its fused kernels saturate
            warnings.simplefilter("ignore", RuntimeWarning)
            extractor = MRDescExtractor.create(precision=precision, max_anisotropy=2.5, variant=variant)
        np.testing.assert_allclose(shaped, extractor.compute(photo, keypoints)[1], atol=1e-5)
        assert np.abs(square - shaped).max() > 1e-3
        twice = make(name, shape_iterations=2)(photo, keypoints)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            extractor = MRDescExtractor.create(precision=precision, shape_iterations=2, variant=variant)
        np.testing.assert_allclose(twice, extractor.compute(photo, keypoints)[1], atol=1e-5)
        assert np.abs(twice - make(name)(photo, keypoints)).max() > 1e-3  # the model's own count differs from 2


@pytest.mark.parametrize("name", ["mrdesc", "mrdesc-int8"])
def test_keypoint_describers_honour_the_model_option(tmp_path, name):
    from train.evaluate.descriptors import make

    missing = tmp_path / "other.onnx"  # a model that is not there: the describer must look for it
    with pytest.raises(FileNotFoundError, match="other.onnx"):
        make(name, model_path=str(missing))


@pytest.mark.parametrize("bad", ["unreadable", "truncated"])
def test_homography_cli_stops_on_a_bad_image_before_describing(tmp_path, photo, bad, capsys, monkeypatch):
    import train.evaluate.homography as module
    from tests.helpers import train_command, truncated_jpeg

    cv2.imwrite(str(tmp_path / "img1.jpg"), photo)
    cv2.imwrite(str(tmp_path / "img2.jpg"), photo)
    if bad == "truncated":
        truncated_jpeg(tmp_path / "img3.jpg", photo)
    else:
        (tmp_path / "img3.jpg").write_bytes(b"not an image")
    for k in (2, 3):
        np.savetxt(tmp_path / f"H1to{k}p", np.eye(3))
    monkeypatch.setattr(
        module, "make_available", lambda *a, **k: pytest.fail("described before the images were checked")
    )
    with pytest.raises(SystemExit) as exit_info:
        train_command(
            ["evaluate", "homography", str(tmp_path), "--descriptors", "sift", "--out", str(tmp_path / "out")]
        )
    assert exit_info.value.code == 2 and "img3.jpg" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_homography_cli_names_a_missing_folder_or_homography(tmp_path, photo, capsys):
    from tests.helpers import train_command

    with pytest.raises(SystemExit) as exit_info:
        train_command(["evaluate", "homography", str(tmp_path / "missing"), "--descriptors", "sift"])
    assert exit_info.value.code == 2 and "missing" in capsys.readouterr().err
    cv2.imwrite(str(tmp_path / "img1.png"), photo)
    cv2.imwrite(str(tmp_path / "img2.png"), photo)
    (tmp_path / "H1to2p").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(SystemExit) as exit_info:
        train_command(["evaluate", "homography", str(tmp_path), "--descriptors", "sift"])
    assert exit_info.value.code == 2 and "H1to2p" in capsys.readouterr().err
