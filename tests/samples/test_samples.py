"""The samples on small synthetic inputs with known geometry."""

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "samples"))
from describers import describer, detect_and_describe  # noqa: E402
from stitch_panorama import camera_homography, pixel_homography, stitch  # noqa: E402
from synthetic import bundled_photo, corner_error, planar_target_video, rotating_camera_views  # noqa: E402
from track import track  # noqa: E402


@pytest.mark.parametrize("blend", ["multiband", "feather"])
def test_panorama_recovers_the_synthetic_homographies(blend):
    views, truth = rotating_camera_views(bundled_photo(), pans=[-12.0, 0.0, 12.0])
    panorama, pairwise, cameras, timings = stitch(views, "mrdesc", 1500, blend=blend)
    h, w = views[0].shape[:2]
    assert set(timings) == {"features", "matching", "cameras", "compositing"}
    assert panorama.ndim == 3 and panorama.shape[1] > 1.4 * w and panorama.std() > 20
    checked = 0
    for info in pairwise:
        i, j = info.src_img_idx, info.dst_img_idx
        if i < j and info.confidence > 1:
            H_true = truth[j] @ np.linalg.inv(truth[i])
            assert info.num_inliers > 50
            assert corner_error(pixel_homography(info, views), H_true, (h, w)) < 3.0
            assert corner_error(camera_homography(cameras, i, j), H_true, (h, w)) < 3.0
            checked += 1
    assert checked >= 2  # the neighbouring pairs at least


@pytest.mark.parametrize("descriptor", ["mrdesc", "mrdesc-fast"])
def test_tracking_follows_the_synthetic_path_and_reacquires(descriptor, monkeypatch):
    from cvmrdesc import runtime

    monkeypatch.setattr(runtime, "fastest_cpu_precision", lambda *args: "fp32")  # the thresholds are fp32's
    reference = bundled_photo("coffee")
    frames, truth = planar_target_video(reference, frames=14, hidden=(6, 9))
    results = track(frames, reference, descriptor, 800)
    h, w = reference.shape[:2]
    corners = np.float32([[[0, 0], [w, 0], [w, h], [0, h]]])
    for (quad, inliers), H in zip(results, truth):
        if H is None:
            assert quad is None  # hidden target: reported lost
        else:
            assert quad is not None and inliers >= 15  # visible target, re-acquired after the gap
            assert np.linalg.norm(quad - cv2.perspectiveTransform(corners, H)[0], axis=1).mean() < 3.0


def test_each_descriptor_name_gives_its_describer():
    sift = cv2.SIFT_create()
    assert describer("sift", sift) is sift
    standard, fast = (describer(name, sift).model_info.version for name in ("mrdesc", "mrdesc-fast"))
    assert fast.startswith("fast-") and not standard.startswith("fast-")
    with pytest.raises(ValueError, match="descriptor must be one of"):
        describer("orb", sift)


class CallLog:
    """SIFT, recording which of detect, compute and detectAndCompute were called."""

    def __init__(self, sift: cv2.Feature2D):
        self.sift, self.calls = sift, []

    def __getattr__(self, name: str):
        self.calls.append(name)
        return getattr(self.sift, name)


def test_sift_describes_its_own_keypoints_in_one_pass_with_the_two_pass_result():
    image = bundled_photo("coffee")
    sift = cv2.SIFT_create(500)
    logged = CallLog(sift)
    keypoints, descriptors = detect_and_describe(logged, describer("sift", logged), image)
    assert logged.calls == ["detectAndCompute"]  # one scale space, not one for detect and one for compute
    apart_keypoints, apart = sift.compute(image, sift.detect(image, None))
    assert [k.pt for k in keypoints] == [k.pt for k in apart_keypoints] and np.array_equal(descriptors, apart)
    fast = describer("mrdesc-fast", sift)
    keypoints, descriptors = detect_and_describe(sift, fast, image)
    assert [k.pt for k in keypoints] == [k.pt for k in apart_keypoints] and descriptors.shape == (len(apart), 128)
