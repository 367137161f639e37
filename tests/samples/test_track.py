"""track.py on bad inputs and outputs: clear errors before the work, inputs never replaced, "wrote"
only for a file that was written, featureless frames counted as lost."""

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "samples"))
from synthetic import bundled_photo, planar_target_video  # noqa: E402
from track import track  # noqa: E402


def run(*args, cwd):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    command = [sys.executable, str(ROOT / "samples" / "track.py"), "--descriptor", "sift", "--keypoints", "300"]
    return subprocess.run([*command, *map(str, args)], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> tuple[Path, Path]:
    """A short MJPG video of a moving target, and an image of the target."""
    folder = tmp_path_factory.mktemp("track")
    target = bundled_photo("coffee")
    frames, _ = planar_target_video(target, frames=6, hidden=(3, 4))
    video, reference = folder / "video.avi", folder / "target.jpg"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, frames[0].shape[1::-1])
    assert writer.isOpened()
    for frame in frames:
        writer.write(frame)
    writer.release()
    assert cv2.imwrite(str(reference), target)
    return video, reference


@pytest.mark.parametrize("link", [False, True], ids=["same-file", "symlink"])
def test_an_output_that_is_an_input_is_refused(tmp_path, inputs, link):
    video, reference = inputs
    out = video
    if link:
        out = tmp_path / "link.avi"
        out.symlink_to(video)
    before = video.read_bytes(), reference.read_bytes()
    for args in (["--out", out], ["--out", out, "--overwrite"], ["--reference", reference, "--snapshot", reference]):
        result = run(video, *args, cwd=tmp_path)
        assert (video.read_bytes(), reference.read_bytes()) == before and "wrote" not in result.stdout
        assert result.returncode == 2 and "is, or holds, the input" in result.stderr


def test_existing_outputs_are_replaced_only_with_overwrite(tmp_path, inputs):
    video, _ = inputs
    out, snapshot = tmp_path / "tracked.avi", tmp_path / "tracked.jpg"
    for path in (out, snapshot):
        path.write_bytes(b"keep me")
        result = run(
            video, "--out", out if path == out else tmp_path / "other.avi", "--snapshot", snapshot, cwd=tmp_path
        )
        assert result.returncode == 2 and "--overwrite" in result.stderr and path.read_bytes() == b"keep me"
    result = run(video, "--out", out, "--snapshot", snapshot, "--overwrite", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert cv2.VideoCapture(str(out)).get(cv2.CAP_PROP_FRAME_COUNT) == 6 and cv2.imread(str(snapshot)) is not None
    assert f"wrote {out}" in result.stdout and f"wrote {snapshot}" in result.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tracked.avi", "tracked.jpg"]  # no temporary file


def test_the_output_folders_are_created(tmp_path, inputs):
    out, snapshot = tmp_path / "a" / "tracked.avi", tmp_path / "b" / "tracked.jpg"
    result = run(inputs[0], "--out", out, "--snapshot", snapshot, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert cv2.VideoCapture(str(out)).get(cv2.CAP_PROP_FRAME_COUNT) == 6 and cv2.imread(str(snapshot)) is not None


@pytest.mark.parametrize(
    "args, message",
    [
        (["--out", "tracked"], "--out tracked: give a video file name with an extension"),
        (["--snapshot", "strip"], "--snapshot strip: OpenCV has no image writer"),
        (["--snapshot", "strip.xyz"], "--snapshot strip.xyz: OpenCV has no image writer"),
    ],
)
def test_an_output_without_a_writer_is_refused_before_the_work(tmp_path, inputs, args, message):
    result = run(inputs[0], *args, cwd=tmp_path)
    assert result.returncode == 2 and message in result.stderr and "Traceback" not in result.stderr
    assert "frames/s" not in result.stdout and not any(tmp_path.iterdir())


def test_a_video_writer_that_does_not_open_is_an_error(tmp_path, inputs):
    result = run(inputs[0], "--out", "tracked.xyz", cwd=tmp_path)
    assert result.returncode == 1 and "cannot write an MJPG video named tracked.xyz" in result.stderr
    assert "wrote" not in result.stdout and "frames/s" not in result.stdout and not any(tmp_path.iterdir())


def test_a_truncated_reference_is_refused_naming_it(tmp_path, inputs):
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(inputs[1].read_bytes()[: inputs[1].stat().st_size // 2])
    result = run(inputs[0], "--reference", cut, cwd=tmp_path)
    assert result.returncode == 2 and f"--reference {cut}: truncated JPEG" in result.stderr
    assert not (tmp_path / "tracked.avi").exists()


@pytest.mark.parametrize("args", [["missing.avi"], ["VIDEO", "--reference", "missing.jpg"]])
def test_a_missing_input_is_refused_naming_it(tmp_path, inputs, args):
    result = run(*[inputs[0] if a == "VIDEO" else a for a in args], cwd=tmp_path)
    assert result.returncode == 2 and "missing" in result.stderr and "no such file" in result.stderr


def test_a_featureless_reference_is_refused(tmp_path, inputs):
    grey = tmp_path / "grey.png"
    cv2.imwrite(str(grey), np.full((200, 300, 3), 128, np.uint8))
    result = run(inputs[0], "--reference", grey, cwd=tmp_path)
    assert result.returncode == 1 and f"{grey}: the reference has 0 keypoints" in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "tracked.avi").exists()


def test_featureless_frames_count_as_lost():
    reference = bundled_photo("coffee")
    frames = [np.full((360, 480, 3), 128, np.uint8), np.zeros((360, 480, 3), np.uint8)]
    frames.append(cv2.circle(frames[0].copy(), (240, 180), 40, (0, 0, 0), -1))  # a few keypoints, no target
    assert [quad for quad, _ in track(frames, reference, "sift", 300)] == [None, None, None]


@pytest.mark.parametrize("roi", [(0, 0, -10, -10), (-20, 0, 100, 100), (0, 0, 0, 50), (400, 300, 200, 100)], ids=str)
def test_a_roi_outside_the_first_frame_is_refused(tmp_path, inputs, roi):
    result = run(inputs[0], "--roi", *roi, cwd=tmp_path)
    assert result.returncode == 2 and f"--roi {' '.join(map(str, roi))}" in result.stderr
    assert "frames/s" not in result.stdout and not (tmp_path / "tracked.avi").exists()
