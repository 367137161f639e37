"""match_demo.py on bad inputs and outputs: clear errors before the work, the input never replaced,
"wrote" only for a file that was written."""

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "samples"))
from synthetic import bundled_photo  # noqa: E402


def run(*args, cwd):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    command = [sys.executable, str(ROOT / "samples" / "match_demo.py"), "--keypoints", "300", *map(str, args)]
    return subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def photo(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("match") / "photo.jpg"
    assert cv2.imwrite(str(path), cv2.resize(bundled_photo(), (256, 256), interpolation=cv2.INTER_AREA))
    return path


@pytest.mark.parametrize("link", [False, True], ids=["same-file", "symlink"])
def test_an_output_that_is_an_input_is_refused(tmp_path, photo, link):
    out = photo
    if link:
        out = tmp_path / "link.jpg"
        out.symlink_to(photo)
    before = photo.read_bytes()
    for overwrite in ([], ["--overwrite"]):  # not even with --overwrite
        result = run(photo, "--out", out, *overwrite, cwd=tmp_path)
        assert photo.read_bytes() == before and "wrote" not in result.stdout
        assert result.returncode == 2 and "is, or holds, the input" in result.stderr


def test_an_existing_output_is_replaced_only_with_overwrite(tmp_path, photo):
    out = tmp_path / "matches.jpg"
    out.write_bytes(b"keep me")
    result = run(photo, "--out", out, cwd=tmp_path)
    assert result.returncode == 2 and "--overwrite" in result.stderr and out.read_bytes() == b"keep me"
    result = run(photo, "--out", out, "--overwrite", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert cv2.imread(str(out)).shape[1] == 2 * 256 and f"wrote {out}" in result.stdout
    assert [p.name for p in tmp_path.iterdir()] == ["matches.jpg"]  # no temporary file left


def test_the_output_folder_is_created(tmp_path, photo):
    out = tmp_path / "new" / "folder" / "matches.png"
    result = run(photo, "--out", out, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert cv2.imread(str(out)) is not None and f"wrote {out}" in result.stdout


@pytest.mark.parametrize("name", ["matches", "matches.xyz"])
def test_an_output_without_an_image_writer_is_refused_before_the_work(tmp_path, photo, name):
    result = run(photo, "--out", name, cwd=tmp_path)
    assert result.returncode == 2 and f"--out {name}" in result.stderr and "Traceback" not in result.stderr
    assert "keypoints described" not in result.stdout and not any(tmp_path.iterdir())


def test_a_truncated_image_is_refused_naming_it(tmp_path, photo):
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(photo.read_bytes()[: photo.stat().st_size // 2])
    result = run(cut, cwd=tmp_path)
    assert result.returncode == 2 and f"{cut}: truncated JPEG" in result.stderr
    assert "keypoints described" not in result.stdout


def test_a_missing_image_is_refused_naming_it(tmp_path):
    result = run(tmp_path / "missing.jpg", cwd=tmp_path)
    assert result.returncode == 2 and "missing.jpg: no such file" in result.stderr


def test_a_featureless_image_gives_a_message_not_a_traceback(tmp_path):
    grey = tmp_path / "grey.png"
    cv2.imwrite(str(grey), np.full((256, 256), 128, np.uint8))
    result = run(grey, "--out", tmp_path / "matches.jpg", cwd=tmp_path)
    assert result.returncode == 1 and "too featureless" in result.stderr and str(grey) in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "matches.jpg").exists()


def test_every_descriptor_of_the_samples_recovers_the_homography(tmp_path, photo):
    from describers import DESCRIPTORS

    result = run(photo, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    lines = {line.split()[0]: line for line in result.stdout.splitlines() if "keypoints described" in line}
    assert list(lines) == [*DESCRIPTORS, "mrdesc-tilted"]  # mrdesc, mrdesc-fast, sift, then the hypotheses
    for line in lines.values():
        assert float(line.rsplit("corner error ", 1)[1].split()[0]) < 2.0, line
