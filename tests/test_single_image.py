import numpy as np

from tests.conftest import warp_about_centre
from train.evaluate.homography import project
from train.single_image import correspondences, local_similarity, make_scene, random_homography


def test_local_similarity_of_rotation_and_scale():
    H = warp_about_centre((400, 400), 30, 1.5)
    scale, rotation = local_similarity(H, np.array([[100.0, 50.0], [300, 300]]))
    np.testing.assert_allclose(scale, 1.5, rtol=1e-4)
    np.testing.assert_allclose(rotation, 30, atol=1e-3)  # clockwise on screen, like kp.angle


def test_correspondences_planted():
    H = warp_about_centre((400, 400), 20, 1.2)
    rng = np.random.default_rng(0)
    src = np.c_[rng.uniform(50, 350, (30, 2)), rng.uniform(2, 6, 30), rng.uniform(0, 340, 30)].astype(np.float32)
    dst = src.copy()
    dst[:, :2] = project(H, src[:, :2]) + rng.normal(0, 0.5, (30, 2))
    dst[:, 2] *= 1.2
    dst[:, 3] += 20
    dst[5, 3] += 90  # orientation off: not a correspondence
    dst[7, 2] *= 3  # scale off
    dst[9, :2] += 10  # position off
    order = rng.permutation(30)
    i, j = correspondences(src, dst[order], H)
    found = dict(zip(i.tolist(), order[j].tolist()))
    assert {5, 7, 9}.isdisjoint(found) and len(found) == 27
    assert all(a == b for a, b in found.items())


def test_random_homography_is_a_bounded_viewpoint_change():
    rng = np.random.default_rng(3)
    for _ in range(50):
        H = random_homography(rng, 640, 480)
        scale, rotation = local_similarity(H, np.array([[320.0, 240.0]]))
        assert np.exp(-0.5) * 0.75 < scale[0] < np.exp(0.5) / 0.75
        assert abs(rotation[0]) < 22.5 + 10


def test_make_scene_finds_detected_correspondences(photo):
    scene = make_scene("astronaut", photo, np.random.default_rng(0), num_views=2, num_keypoints=500)
    assert scene is not None and len(scene.views) >= 1
    for view in scene.views:
        assert len(view.source_geometry) >= 16
        err = np.linalg.norm(
            project(view.homography, view.source_geometry[:, :2].astype(np.float64)) - view.warped_geometry[:, :2],
            axis=1,
        )
        assert err.max() < 3.0
