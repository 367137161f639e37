import json

import cv2
import numpy as np
import pytest
from skimage import data

from cvmrdesc.patches import PatchSampler, keypoint_geometry, to_gray_float
from train.data.ps import PSScene, read_ps, to_uint8, write_ps
from train.data.recut import recut_scene


@pytest.fixture()
def multiview_scene(tmp_path):
    """A two-image multi-view scene as the SfM builder writes it (patches at SIFT keypoints)."""
    images = tmp_path / "images"
    images.mkdir()
    grays = [cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2GRAY), data.camera()]
    rows, patches = [], []
    for image_id, gray in enumerate(grays):
        cv2.imwrite(str(images / f"{image_id}.png"), gray)
        geometry = keypoint_geometry(cv2.SIFT_create(40).detect(gray, None))
        geometry[:, :4] = np.round(geometry[:, :4], 3)  # as info.txt stores them
        patches.append(to_uint8(PatchSampler(to_gray_float(gray), 9)(geometry)))
        rows.append(np.c_[np.arange(len(geometry)), np.full(len(geometry), image_id), geometry])
    info = np.concatenate(rows)
    count = min(len(rows[0]), len(rows[1]))
    matches = np.c_[np.arange(count), len(rows[0]) + np.arange(count)]
    test_pairs = np.c_[matches, np.ones(count, np.int64)]
    scene_dir = tmp_path / "scene"
    write_ps(scene_dir, PSScene(np.concatenate(patches), info, matches, test_pairs))
    stats = {"kind": "multi-view", "source": str(images), "images": ["0.png", "1.png"], "support": 9.0}
    (scene_dir / "scene.json").write_text(json.dumps(stats))
    return scene_dir, grays


def test_recut_keeps_the_scene_and_cuts_with_the_new_geometry(multiview_scene, tmp_path):
    scene_dir, grays = multiview_scene
    original = read_ps(scene_dir)
    recut_scene(scene_dir, tmp_path / "same")
    np.testing.assert_array_equal(read_ps(tmp_path / "same").patches, original.patches)

    stats = recut_scene(scene_dir, tmp_path / "affine", max_anisotropy=3).to_dict()
    affine = read_ps(tmp_path / "affine")
    assert stats["max_anisotropy"] == 3 and stats["support"] == 9.0 and stats["recut_from"] == str(scene_dir)
    np.testing.assert_array_equal(affine.info, original.info)
    np.testing.assert_array_equal(affine.matches, original.matches)
    np.testing.assert_array_equal(affine.test_pairs, original.test_pairs)
    first = original.info[:, 1] == 0
    expected = to_uint8(PatchSampler(to_gray_float(grays[0]), 9, max_anisotropy=3)(original.info[first, 2:6]))
    np.testing.assert_array_equal(affine.patches[first], expected)
    assert np.abs(affine.patches.astype(int) - original.patches).mean() > 1


def test_recut_cuts_with_the_shape_iterations_asked_for_and_records_them(multiview_scene, tmp_path):
    scene_dir, grays = multiview_scene
    original = read_ps(scene_dir)
    stats = recut_scene(scene_dir, tmp_path / "one", max_anisotropy=3, shape_iterations=1).to_dict()
    assert stats["shape_iterations"] == 1
    first = original.info[:, 1] == 0
    sampler = PatchSampler(to_gray_float(grays[0]), 9, max_anisotropy=3, shape_iterations=1)
    one = read_ps(tmp_path / "one").patches
    np.testing.assert_array_equal(one[first], to_uint8(sampler(original.info[first, 2:6])))
    three = recut_scene(scene_dir, tmp_path / "three", max_anisotropy=3)
    assert three.stats["shape_iterations"] == 3
    assert (one != read_ps(tmp_path / "three").patches).any()  # the count reaches the sampler
    with pytest.raises(ValueError, match="shape_iterations must be >= 1"):
        recut_scene(scene_dir, tmp_path / "zero", max_anisotropy=3, shape_iterations=0)
    assert not (tmp_path / "zero").exists()


def test_recut_refuses_single_image_scenes_and_changed_sources(multiview_scene, tmp_path):
    scene_dir, _ = multiview_scene
    stats = json.loads((scene_dir / "scene.json").read_text())
    (scene_dir / "scene.json").write_text(json.dumps({**stats, "images": ["0.png", "2.png"]}))
    with pytest.raises(ValueError, match="not those"):
        recut_scene(scene_dir, tmp_path / "out")
    (scene_dir / "scene.json").write_text(json.dumps({**stats, "kind": "single-image"}))
    with pytest.raises(ValueError, match="only multi-view"):
        recut_scene(scene_dir, tmp_path / "out")


def test_recut_refuses_an_existing_output_and_rebuilds_it_afresh(multiview_scene, tmp_path):
    scene_dir, _ = multiview_scene
    out = tmp_path / "out"
    out.mkdir()
    (out / "stale.txt").write_text("an earlier scene")
    with pytest.raises(FileExistsError, match="--overwrite"):
        recut_scene(scene_dir, out)
    assert (out / "stale.txt").exists()
    recut_scene(scene_dir, out, overwrite=True)
    assert not (out / "stale.txt").exists() and len(read_ps(out).patches) == len(read_ps(scene_dir).patches)
    with pytest.raises(FileExistsError, match="input"):  # never onto the scene it reads
        recut_scene(scene_dir, scene_dir, overwrite=True)


def test_recut_cli_names_a_missing_scene(tmp_path, capsys):
    from tests.helpers import train_command

    with pytest.raises(SystemExit) as exit_info:
        train_command(["recut", str(tmp_path / "missing"), "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2 and "missing" in capsys.readouterr().err
