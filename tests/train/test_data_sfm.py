import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from cvmrdesc.sfm import image_pairs
from tests.helpers import DATA, truncated_jpeg
from train.data.ps import read_ps, track_pairs
from train.data.sfm import build_scene, labelled_test_pairs, readable_images

KERMIT = DATA / "train" / "multiview" / "kermit" / "images"


def test_track_pairs_are_all_pairs_of_a_track():
    pairs = track_pairs(np.array([7, 8, 9]))
    assert sorted(map(tuple, pairs.tolist())) == [(7, 8), (7, 9), (8, 9)]
    assert len(track_pairs(np.array([4]))) == 0


def test_image_pairs_exhaustive_and_sequential():
    names = list("abcde")
    assert len(image_pairs(names, "exhaustive")) == 10
    assert image_pairs(names, "sequential:1") == [("a", "b"), ("b", "c"), ("c", "d"), ("d", "e")]
    assert len(image_pairs(names, "sequential:2")) == 7


def test_test_pairs_are_balanced_labelled_by_point_and_half_near_negatives():
    rng = np.random.default_rng(0)
    point_ids = np.repeat(np.arange(100), 3)
    image_ids = np.tile(np.arange(3), 100)
    xy = np.c_[np.repeat(np.arange(100) * 10.0, 3), np.zeros(300)]  # points 10 px apart along a line
    info = np.c_[point_ids, image_ids, xy, np.full(300, 4.0), np.zeros(300)]
    matches = np.concatenate([track_pairs(np.arange(3 * p, 3 * p + 3)) for p in range(100)])
    rows = labelled_test_pairs(matches, info, rng, 200)
    labels = rows[:, 2]
    assert len(rows) == 400 and labels.sum() == 200
    same = point_ids[rows[:, 0]] == point_ids[rows[:, 1]]
    np.testing.assert_array_equal(same, labels == 1)
    negatives = rows[labels == 0]
    near = (image_ids[negatives[:, 0]] == image_ids[negatives[:, 1]]) & (
        np.abs(xy[negatives[:, 0], 0] - xy[negatives[:, 1], 0]) <= 30
    )
    assert near.sum() >= 100  # the nearest-neighbour half (random pairs are rarely this close)


def test_unreadable_images_are_skipped_with_a_warning(tmp_path, photo, caplog):
    cv2.imwrite(str(tmp_path / "a.png"), photo)
    (tmp_path / "b.jpg").write_text("not an image")
    (tmp_path / "notes.txt").write_text("ignored: not an image suffix")
    names, images = readable_images(tmp_path)
    assert names == ["a.png"] and images["a.png"].shape == photo.shape
    assert "b.jpg" in caplog.text


@pytest.mark.slow
@pytest.mark.skipif(
    not KERMIT.is_dir(), reason=f"multi-view scene kermit not found at {KERMIT} (set CVMRDESC_DATA to the data folder)"
)
def test_kermit_scene_is_consistent_and_deterministic(tmp_path):
    stats = build_scene(KERMIT, tmp_path / "a", support=9.0, num_keypoints=2000, max_points=800).to_dict()
    assert stats["num_registered"] == stats["num_images"] == 11 and stats["num_points"] == 800
    scene = read_ps(tmp_path / "a")
    pid = scene.point_ids
    assert scene.patches.shape == (stats["num_patches"], 96, 96) and scene.patches.dtype == np.uint8
    np.testing.assert_array_equal(pid[scene.matches[:, 0]], pid[scene.matches[:, 1]])
    assert (scene.info[scene.matches[:, 0], 1] != scene.info[scene.matches[:, 1], 1]).all()  # two different images
    assert np.bincount(np.unique(pid, return_inverse=True)[1]).max() <= 6  # max_track
    # matching patches look alike far more than random pairs do
    a, b = scene.patches[scene.matches[:300, 0]].astype(float), scene.patches[scene.matches[:300, 1]].astype(float)
    c = scene.patches[np.random.default_rng(0).permutation(len(pid))[:300]].astype(float)

    def ncc(x, y):
        x = x.reshape(len(x), -1) - x.reshape(len(x), -1).mean(1, keepdims=True)
        y = y.reshape(len(y), -1) - y.reshape(len(y), -1).mean(1, keepdims=True)
        return (x * y).sum(1) / np.sqrt((x * x).sum(1) * (y * y).sum(1) + 1e-9)

    assert np.median(ncc(a, b)) > np.median(ncc(a, c)) + 0.3
    assert 0 < stats["viewpoint_angle_deg"]["median"] < 90 and stats["log2_scale_ratio"]["median"] >= 0
    assert json.loads((tmp_path / "a" / "scene.json").read_text())["kind"] == "multi-view"
    # more threads than cores changes the timing of COLMAP's workers, which must not change the scene
    threads = cv2.getNumThreads()
    cv2.setNumThreads(8)
    try:
        build_scene(KERMIT, tmp_path / "b", support=9.0, num_keypoints=2000, max_points=800)
    finally:
        cv2.setNumThreads(threads)
    np.testing.assert_array_equal(read_ps(tmp_path / "b").info, scene.info)


def test_truncated_images_are_skipped_with_a_warning_naming_them(tmp_path, photo, caplog):
    cv2.imwrite(str(tmp_path / "a.png"), photo)
    truncated_jpeg(tmp_path / "b.jpg", photo)
    assert cv2.imread(str(tmp_path / "b.jpg")) is not None  # what the builder used to take as a whole image
    names, _ = readable_images(tmp_path)
    assert names == ["a.png"] and "b.jpg" in caplog.text and "truncated" in caplog.text


def corner_images(folder: Path) -> Path:
    from tests.helpers import render_corner_scene

    render_corner_scene(folder, num_views=4)
    return folder / "images"


def test_existing_work_and_scene_folders_are_refused_before_any_work(tmp_path, photo):
    images = tmp_path / "images"
    images.mkdir()
    for k in range(2):
        cv2.imwrite(str(images / f"{k}.png"), photo)
    work = tmp_path / "work"
    (work / "sparse" / "1").mkdir(parents=True)
    (work / "database.db").write_bytes(b"someone's COLMAP database")
    with pytest.raises(FileExistsError, match="--overwrite"):
        build_scene(images, tmp_path / "scene", support=9.0, work_dir=work)
    assert (work / "database.db").read_bytes() == b"someone's COLMAP database" and (work / "sparse" / "1").is_dir()
    (tmp_path / "scene").mkdir()
    (tmp_path / "scene" / "test_pairs.txt").write_text("0 1 1\n")
    with pytest.raises(FileExistsError, match="--overwrite"):
        build_scene(images, tmp_path / "scene", support=9.0)
    assert (tmp_path / "scene" / "test_pairs.txt").read_text() == "0 1 1\n"


def test_cli_errors_name_the_folder(tmp_path, photo, capsys):
    from tests.helpers import train_command

    with pytest.raises(SystemExit) as exit_info:
        train_command(["scene", "sfm", str(tmp_path / "missing"), "--out", str(tmp_path / "scene")])
    assert exit_info.value.code == 2 and "missing" in capsys.readouterr().err
    (tmp_path / "scene").mkdir()
    (tmp_path / "scene" / "patches.npy").write_bytes(b"old")
    cv2.imwrite(str(tmp_path / "a.png"), photo)
    with pytest.raises(SystemExit) as exit_info:
        train_command(["scene", "sfm", str(tmp_path), "--out", str(tmp_path / "scene")])
    assert exit_info.value.code == 2 and "--overwrite" in capsys.readouterr().err


def test_rebuilt_scene_and_work_folder_hold_nothing_of_the_old_ones(tmp_path):
    images = corner_images(tmp_path / "corner")
    scene, work = tmp_path / "scene", tmp_path / "work"
    for folder in (scene, work / "sparse" / "1"):
        folder.mkdir(parents=True)
    (scene / "test_pairs.txt").write_text("0 99999 1\n")  # a stale file of an earlier build
    (work / "database.db").write_bytes(b"stale")
    stats = build_scene(images, scene, support=9.0, num_keypoints=800, work_dir=work, overwrite=True).to_dict()
    assert sorted(p.name for p in scene.iterdir()) == [
        "info.txt",
        "matches.txt",
        "patches.npy",
        "scene.json",
        "test_pairs.txt",
    ]
    rebuilt = read_ps(scene)  # the new test pairs, consistent with the new patches
    assert len(rebuilt.test_pairs) == stats["num_test_pairs"] and rebuilt.test_pairs[:, :2].max() < len(rebuilt.patches)
    assert stats["num_registered"] == 4 and not (work / "sparse" / "1").exists()
    assert (work / "database.db").read_bytes()[:6] == b"SQLite" and (work / "sparse" / "0").is_dir()
    assert not [p for p in tmp_path.iterdir() if ".partial-" in p.name]
