"""The file rules: whole images only, outputs never half written, inputs never replaced."""

import cv2
import numpy as np
import pytest
from skimage import data

from cvmrdesc.files import (
    ImageReadError,
    OutputExistsError,
    atomic_dir,
    atomic_file,
    check_output,
    list_images,
    read_image,
    read_images,
    write_image,
)


@pytest.fixture
def jpeg(tmp_path):
    path = tmp_path / "camera.jpg"
    assert cv2.imwrite(str(path), data.camera())
    return path


def test_whole_images_read(jpeg, tmp_path):
    png = tmp_path / "camera.png"
    assert cv2.imwrite(str(png), data.camera())
    assert read_image(jpeg, cv2.IMREAD_GRAYSCALE).shape == (512, 512)
    assert np.array_equal(read_image(png, cv2.IMREAD_GRAYSCALE), data.camera())


def test_jpeg_with_data_after_its_end_is_whole(jpeg, tmp_path):
    trailer = np.random.default_rng(0).integers(0, 256, 300_000, dtype=np.uint8).tobytes()
    assert b"\xff\xda" in trailer  # the bytes of a start-of-scan marker, outside the image
    (tmp_path / "motion.jpg").write_bytes(jpeg.read_bytes() + trailer)
    assert read_image(tmp_path / "motion.jpg").shape == (512, 512, 3)


@pytest.mark.parametrize("keep", [0.3, 0.9, 0.999])
def test_truncated_jpeg_refused(jpeg, tmp_path, keep):
    raw = jpeg.read_bytes()
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(raw[: int(len(raw) * keep)])
    assert cv2.imread(str(cut)) is not None  # OpenCV itself returns the grey-filled picture
    with pytest.raises(ImageReadError, match="cut.jpg: truncated JPEG"):
        read_image(cut)


def test_truncated_png_and_junk_refused(tmp_path):
    png = tmp_path / "a.png"
    assert cv2.imwrite(str(png), data.camera())
    png.write_bytes(png.read_bytes()[:-20])
    with pytest.raises(ImageReadError, match="a.png: truncated PNG"):
        read_image(png)
    junk = tmp_path / "junk.jpg"
    junk.write_bytes(b"not an image at all")
    with pytest.raises(ImageReadError, match="junk.jpg: not an image"):
        read_image(junk)
    with pytest.raises(ImageReadError, match="missing.png: no such file"):
        read_image(tmp_path / "missing.png")
    with pytest.raises(ImageReadError, match="not a file"):
        read_image(tmp_path)


def test_read_images_skips_and_names_what_it_skipped(jpeg, tmp_path):
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(jpeg.read_bytes()[:1000])
    read, skipped = read_images([cut, jpeg])
    assert [p for p, _ in read] == [jpeg] and [e.path for e in skipped] == [cut]
    assert "cut.jpg: truncated JPEG" in str(skipped[0])


def test_list_images(jpeg, tmp_path):
    (tmp_path / "notes.txt").write_text("x")
    assert list_images(tmp_path) == [jpeg]
    with pytest.raises(FileNotFoundError, match="image folder not found: .*nope"):
        list_images(tmp_path / "nope")
    with pytest.raises(NotADirectoryError, match="camera.jpg"):
        list_images(jpeg)


def test_output_never_replaces_an_input(jpeg, tmp_path):
    with pytest.raises(OutputExistsError, match="is, or holds, the input"):
        check_output(jpeg, inputs=[jpeg], overwrite=True)
    with pytest.raises(OutputExistsError, match="is, or holds, the input"):
        check_output(tmp_path, inputs=[jpeg], overwrite=True)  # a folder holding an input
    link = tmp_path / "link.jpg"
    link.symlink_to(jpeg)
    with pytest.raises(OutputExistsError, match="is, or holds, the input"):
        check_output(link, inputs=[jpeg], overwrite=True)
    with pytest.raises(OutputExistsError, match="image inside the input folder"):
        check_output(jpeg, inputs=[tmp_path], overwrite=True)
    with pytest.raises(OutputExistsError, match="--overwrite"):
        check_output(jpeg)
    assert check_output(tmp_path / "new" / "deep" / "out.jpg").parent.is_dir()


def test_atomic_file(tmp_path):
    target = tmp_path / "out.png"
    with atomic_file(target) as partial:
        assert partial.suffix == ".png" and partial.parent == tmp_path
        assert cv2.imwrite(str(partial), data.camera())
    assert np.array_equal(cv2.imread(str(target), cv2.IMREAD_GRAYSCALE), data.camera())
    before = target.read_bytes()
    with pytest.raises(OutputExistsError):
        with atomic_file(target):
            pass
    with pytest.raises(OSError, match="nothing was written"):
        with atomic_file(target, overwrite=True):
            pass  # the writer failed silently
    with pytest.raises(RuntimeError):
        with atomic_file(target, overwrite=True) as partial:
            partial.write_bytes(b"half")
            raise RuntimeError("check failed")
    assert target.read_bytes() == before and sorted(tmp_path.iterdir()) == [target]


def test_atomic_dir(tmp_path):
    target = tmp_path / "scene"
    with atomic_dir(target) as partial:
        (partial / "a.txt").write_text("first")
        assert not target.exists()
    with pytest.raises(OutputExistsError, match="--overwrite"):
        with atomic_dir(target):
            pass
    with pytest.raises(RuntimeError):
        with atomic_dir(target, overwrite=True) as partial:
            (partial / "b.txt").write_text("second")
            raise RuntimeError("build failed")
    assert [p.name for p in target.iterdir()] == ["a.txt"]
    with atomic_dir(target, overwrite=True) as partial:
        (partial / "b.txt").write_text("second")
    assert [p.name for p in target.iterdir()] == ["b.txt"]  # nothing stale from the first build
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]


def test_write_image(tmp_path):
    write_image(tmp_path / "a.png", data.camera())
    assert np.array_equal(cv2.imread(str(tmp_path / "a.png"), cv2.IMREAD_GRAYSCALE), data.camera())
    with pytest.raises(OutputExistsError):
        write_image(tmp_path / "a.png", data.camera())
    with pytest.raises(OSError, match="OpenCV could not write"):
        write_image(tmp_path / "b.png", np.zeros((4, 4, 7), np.uint8))  # 7 channels: PNG cannot hold them
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png"]


def test_output_lock_creates_its_folder_and_takes_over_a_lock_file_removed_under_it(tmp_path, monkeypatch):
    from cvmrdesc import files

    target = tmp_path / "new" / "f.h5"
    real_flock = files.fcntl.flock
    calls = []

    def flock_after_the_holder_released(handle, flags):  # the holder removes the file between open and lock
        calls.append(flags)
        if len(calls) == 1:
            (tmp_path / "new" / ".f.h5.lock").unlink()
        return real_flock(handle, flags)

    monkeypatch.setattr(files.fcntl, "flock", flock_after_the_holder_released)
    lock = files.OutputLock(target)
    monkeypatch.setattr(files.fcntl, "flock", real_flock)
    assert len(calls) == 2 and lock.file.is_file()  # it locked the current lock file, the second time
    with pytest.raises(files.OutputBusyError, match="f.h5 is being written"):
        files.OutputLock(target)
    lock.release()
    lock.release()  # again: nothing
    assert not lock.file.exists()
    files.OutputLock(target).release()


def test_output_lock_without_fcntl_writes_no_lock_file(tmp_path, monkeypatch):
    from cvmrdesc import files

    monkeypatch.setattr(files, "fcntl", None)
    first, second = files.OutputLock(tmp_path / "f.h5"), files.OutputLock(tmp_path / "f.h5")
    assert not first.file.exists()
    first.release()
    second.release()
