"""stitch_panorama.py on bad inputs and outputs: clear errors before the work, inputs never replaced,
"wrote" only for a file that was written, and no garbage panorama."""

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "samples"))
from stitch_panorama import camera_homography, stitch  # noqa: E402
from synthetic import bundled_photo, corner_error, rotating_camera_views  # noqa: E402


def run(*args, cwd):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    command = [sys.executable, str(ROOT / "samples" / "stitch_panorama.py"), *map(str, args)]
    return subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def views(tmp_path_factory) -> list[Path]:
    """Three views of a turning camera, as JPEG files."""
    folder = tmp_path_factory.mktemp("views")
    images, _ = rotating_camera_views(bundled_photo(), pans=[-12.0, 0.0, 12.0])
    paths = [folder / f"view{i}.jpg" for i in range(3)]
    for path, image in zip(paths, images):
        assert cv2.imwrite(str(path), image)
    return paths


def contents(paths):
    return [Path(p).read_bytes() for p in paths]


@pytest.mark.parametrize("link", [False, True], ids=["same-file", "symlink"])
def test_an_output_that_is_an_input_is_refused(tmp_path, views, link):
    out = views[1]
    if link:
        out = tmp_path / "link.jpg"
        out.symlink_to(views[1])
    before = contents(views)
    for overwrite in ([], ["--overwrite"]):  # not even with --overwrite
        result = run(*views, "--descriptor", "sift", "--out", out, *overwrite, cwd=tmp_path)
        assert contents(views) == before and "wrote" not in result.stdout
        assert result.returncode == 2 and "is, or holds, the input" in result.stderr


def test_an_existing_output_is_replaced_only_with_overwrite(tmp_path, views):
    out = tmp_path / "panorama.jpg"
    out.write_bytes(b"keep me")
    result = run(*views[:2], "--descriptor", "sift", "--out", out, cwd=tmp_path)
    assert result.returncode == 2 and "--overwrite" in result.stderr and out.read_bytes() == b"keep me"
    result = run(*views[:2], "--descriptor", "sift", "--out", out, "--overwrite", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert cv2.imread(str(out)) is not None and f"wrote {out}" in result.stdout
    assert [p.name for p in tmp_path.iterdir()] == ["panorama.jpg"]  # no temporary file left


def test_the_output_folder_is_created(tmp_path, views):
    out = tmp_path / "new" / "folder" / "panorama.png"
    result = run(*views[:2], "--descriptor", "sift", "--out", out, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert cv2.imread(str(out)).shape[1] > 320 and f"wrote {out}" in result.stdout


@pytest.mark.parametrize("name", ["panorama", "panorama.xyz"])
def test_an_output_without_an_image_writer_is_refused_before_the_work(tmp_path, views, name):
    result = run(*views[:2], "--descriptor", "sift", "--out", name, cwd=tmp_path)
    assert result.returncode == 2 and f"--out {name}" in result.stderr and "Traceback" not in result.stderr
    assert "time:" not in result.stdout and not any(tmp_path.iterdir())


def test_one_image_is_refused(tmp_path, views):
    result = run(views[0], "--descriptor", "sift", cwd=tmp_path)  # used to crash (SIGSEGV) in the estimator
    assert result.returncode == 2 and "at least 2 images" in result.stderr
    assert not (tmp_path / "panorama.jpg").exists()


@pytest.mark.parametrize("descriptor", ["mrdesc", "sift"])
def test_pairs_with_very_high_inlier_ratios_are_stitched(descriptor):
    # ~54% overlap between neighbours, on a richly textured photo: ~97% of the matches are inliers,
    # so inliers / (8 + 0.3 * matches) > 3, where BestOf2NearestMatcher zeroes the pair's confidence
    images, truth = rotating_camera_views(
        bundled_photo("immunohistochemistry"), pans=[-20.0, 0.0, 20.0], size=(400, 320), focal=500.0
    )
    panorama, pairwise, cameras, _ = stitch(images, descriptor, 3000)
    neighbours = [p for p in pairwise if (p.src_img_idx, p.dst_img_idx) in ((0, 1), (1, 2))]
    assert max(p.num_inliers / (8 + 0.3 * len(p.matches)) for p in neighbours) > 3  # the case tested
    for info in neighbours:
        i, j = info.src_img_idx, info.dst_img_idx
        assert info.confidence > 1
        assert corner_error(camera_homography(cameras, i, j), truth[j] @ np.linalg.inv(truth[i]), images[i].shape) < 3.0
    assert panorama.shape[1] > 1.6 * 400 and panorama.std() > 20


@pytest.fixture(scope="module")
def non_panoramas(tmp_path_factory) -> dict[str, list[Path]]:
    folder = tmp_path_factory.mktemp("non_panoramas")
    photo = bundled_photo()
    h, w = photo.shape[:2]
    others = {
        "mirror": photo[:, ::-1],  # a turning camera cannot mirror the scene
        "zoom": cv2.resize(photo[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4], (w, h)),  # not a rotation either
    }
    cv2.imwrite(str(folder / "photo.jpg"), photo)
    for name, image in others.items():
        cv2.imwrite(str(folder / f"{name}.jpg"), image)
    return {name: [folder / "photo.jpg", folder / f"{name}.jpg"] for name in others}


@pytest.mark.parametrize("case", ["mirror", "zoom"])
def test_a_pair_that_is_no_panorama_fails_and_writes_nothing(tmp_path, non_panoramas, case):
    result = run(*non_panoramas[case], "--out", "panorama.jpg", cwd=tmp_path)
    assert result.returncode == 1 and "nothing written" in result.stderr and "Traceback" not in result.stderr
    assert "wrote" not in result.stdout and not any(tmp_path.iterdir())


def truncate(source: Path, target: Path) -> Path:
    target.write_bytes(source.read_bytes()[: source.stat().st_size // 2])
    return target


def test_truncated_images_are_skipped_naming_the_file(tmp_path, views):
    folder = tmp_path / "photos"
    folder.mkdir()
    for path in views:
        (folder / path.name).write_bytes(path.read_bytes())
    cut = truncate(views[1], folder / "view1-cut.jpg")
    result = run(folder, "--descriptor", "sift", "--out", tmp_path / "panorama.jpg", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert f"skipping {cut}: truncated JPEG" in result.stderr and "(3 images)" in result.stdout


def test_fewer_than_two_whole_images_fail_cleanly(tmp_path, views):
    cut = truncate(views[1], tmp_path / "cut.jpg")
    result = run(views[0], cut, "--descriptor", "sift", cwd=tmp_path)
    assert result.returncode == 1 and f"skipping {cut}" in result.stderr and "need at least 2" in result.stderr
    assert not (tmp_path / "panorama.jpg").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["V0", "missing.jpg"], "missing.jpg: no such file or folder"),
        (["V0", "missing-folder/"], "missing-folder: no such file or folder"),
        (["V0", "V1", "--projection", "nope"], "argument --projection: invalid choice: 'nope'"),
        (["V0", "V1", "--keypoints", "-5"], "argument --keypoints"),
    ],
    ids=["missing-file", "missing-folder", "projection", "keypoints"],
)
def test_bad_arguments_give_a_message_not_a_traceback(tmp_path, views, args, message):
    named = {"V0": views[0], "V1": views[1]}
    result = run(*[named.get(a, a) for a in args], "--descriptor", "sift", cwd=tmp_path)
    assert result.returncode == 2 and message in result.stderr and "Traceback" not in result.stderr
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("descriptor", ["mrdesc", "sift"])
def test_a_featureless_image_fails_naming_it(tmp_path, views, descriptor):
    grey = tmp_path / "grey.png"
    cv2.imwrite(str(grey), np.full((280, 320, 3), 128, np.uint8))
    result = run(views[0], grey, "--descriptor", descriptor, cwd=tmp_path)
    assert result.returncode == 1 and f"{grey} (0 keypoints)" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "panorama.jpg").exists()
