import cv2
import numpy as np
import pytest

from tests.helpers import warp_about_centre
from train.data.single_image import (
    build_scene,
    correspondences,
    holdout_split,
    local_similarity,
    make_scene,
    random_homography,
    scene_patches,
)
from train.geometry import project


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


def test_random_homography_tilts_along_random_directions_and_keeps_area():
    rng = np.random.default_rng(4)
    still = {"max_angle": 0.0, "log_scale": 0.0, "anisotropy": 0.0, "perspective": 0.0, "shift": 0.0}
    np.testing.assert_allclose(random_homography(rng, 640, 480, **still), np.eye(3), atol=1e-12)
    tilts, directions = [], []
    for _ in range(200):
        H = random_homography(rng, 640, 480, max_tilt=2.5, **still)
        u, sv, _ = np.linalg.svd(H[:2, :2])
        assert np.isclose(sv[0] * sv[1], 1.0) and np.allclose(H[2], [0, 0, 1])
        tilts.append(sv[0] / sv[1])
        directions.append(np.arctan2(u[1, 0], u[0, 0]) % np.pi)
    assert 1.0 <= min(tilts) < 1.1 and 2.3 < max(tilts) <= 2.5 + 1e-9
    assert np.histogram(directions, bins=4, range=(0, np.pi))[0].min() > 25  # no preferred direction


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


def test_scene_patches_are_cut_with_the_shape_iterations_asked_for(photo):
    from cvmrdesc.patches import PatchSampler, to_gray_float
    from train.data.ps import to_uint8

    scene = make_scene("astronaut", photo, np.random.default_rng(0), num_views=1, num_keypoints=300)
    one, three = (
        scene_patches(scene, 9.0, 30, np.random.default_rng(1), max_anisotropy=3, shape_iterations=count)
        for count in (1, 3)
    )
    np.testing.assert_array_equal(one[1], three[1])  # the same points and keypoints
    assert np.abs(one[0].astype(int) - three[0]).mean() > 1  # other shapes, other pixels
    first = np.flatnonzero(np.diff(np.r_[-1, one[1][:, 0]]) != 0)  # each point's first row: the source photo
    sampler = PatchSampler(to_gray_float(scene.image), 9.0, max_anisotropy=3, shape_iterations=1)
    np.testing.assert_array_equal(one[0][first], to_uint8(sampler(one[1][first, 1:])))


def test_build_scene_refuses_a_shape_iteration_count_out_of_range(tmp_path):
    with pytest.raises(ValueError, match="shape_iterations"):
        build_scene(tmp_path, tmp_path / "scene", support=9.0, shape_iterations=0)


def test_holdout_split_keeps_every_nth_photo_out():
    photos = [f"p{i:02d}" for i in range(45)]
    train, held = holdout_split(photos, 20)
    assert held == ["p00", "p20", "p40"] and len(train) == 42 and not set(train) & set(held)


@pytest.mark.slow
def test_build_scene_writes_a_ps_scene_of_the_training_photos(tmp_path):
    import json

    from skimage import data

    from train.data.ps import read_ps

    photos = tmp_path / "photos"
    photos.mkdir()
    for name in ("astronaut", "coffee", "chelsea", "rocket"):
        cv2.imwrite(str(photos / f"{name}.png"), cv2.cvtColor(getattr(data, name)(), cv2.COLOR_RGB2BGR))
    (photos / "broken.png").write_text("not an image")
    stats = build_scene(photos, tmp_path / "scene", support=9.0, max_pairs=20, holdout_every=5).to_dict()
    # sorted: astronaut (held out), broken (skipped, unreadable), chelsea, coffee, rocket
    assert stats["num_photos"] == 4 and stats["num_scenes"] == 3 and stats["kind"] == "single-image"
    scene = read_ps(tmp_path / "scene")
    pid = scene.point_ids
    np.testing.assert_array_equal(pid[scene.matches[:, 0]], pid[scene.matches[:, 1]])
    image = scene.info[:, 1]
    assert set(np.unique(image)) == {1, 2, 3}  # photo indices: negatives are drawn within one photo
    # per photo: at most 20 source-warp pairs per warp, plus warp-warp pairs of points matched in both
    assert len(scene.matches) <= 3 * 3 * 20 and scene.patches.shape[1:] == (96, 96)
    assert json.loads((tmp_path / "scene" / "scene.json").read_text())["num_patches"] == len(pid)


def test_rebuild_refuses_an_existing_scene_and_starts_afresh_with_overwrite(tmp_path, caplog):
    import json

    from skimage import data

    from tests.helpers import truncated_jpeg
    from train.data.ps import read_ps

    photos = tmp_path / "photos"
    photos.mkdir()
    for name in ("astronaut", "coffee", "chelsea"):  # astronaut: index 0, held out
        cv2.imwrite(str(photos / f"{name}.png"), cv2.cvtColor(getattr(data, name)(), cv2.COLOR_RGB2BGR))
    truncated_jpeg(photos / "broken.jpg", data.camera())
    scene = tmp_path / "scene"
    scene.mkdir()
    (scene / "test_pairs.txt").write_text("0 99999 1\n")  # left by an earlier multi-view scene
    options = {"support": 9.0, "max_side": 200, "max_pairs": 12, "holdout_every": 100}
    with pytest.raises(FileExistsError, match="--overwrite"):
        build_scene(photos, scene, **options)
    assert (scene / "test_pairs.txt").read_text() == "0 99999 1\n"
    stats = build_scene(photos, scene, overwrite=True, **options).to_dict()
    # sorted: astronaut (held out), broken (truncated: skipped, named), chelsea, coffee
    assert stats["num_photos"] == 3 and stats["num_scenes"] == 2
    assert "broken.jpg" in caplog.text and "truncated" in caplog.text
    assert not (scene / "test_pairs.txt").exists() and read_ps(scene).test_pairs is None
    recorded = json.loads((scene / "scene.json").read_text())
    assert recorded["num_patches"] == len(read_ps(scene).patches) and recorded["shape_iterations"] == 3


def test_cli_names_a_missing_photo_folder(tmp_path, capsys):
    from tests.helpers import train_command

    with pytest.raises(SystemExit) as exit_info:
        train_command(["scene", "photos", str(tmp_path / "missing"), "--out", str(tmp_path / "scene")])
    assert exit_info.value.code == 2 and "missing" in capsys.readouterr().err
    assert not (tmp_path / "scene").exists()
