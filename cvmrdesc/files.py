"""Reading images and writing outputs safely: the file rules every tool, sample and builder follows.

- An image that cannot be read, or whose file is cut short (a JPEG without its end marker, a PNG
  without its IEND chunk), is an :class:`ImageReadError` naming the file: OpenCV would decode the
  front of a truncated JPEG and fill the rest with grey, and say so only on stderr.
- An output is built under a temporary name beside its target and moved into place only when it is
  complete (:func:`atomic_file`, :func:`atomic_dir`), so a target is never half written.
- An existing output is replaced only with ``overwrite=True``, and never when it is, or holds, an
  input (:func:`check_output`).
- An output built over several calls is held by one run at a time (:class:`OutputLock`).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

import cv2
import numpy as np

try:
    import fcntl
except ImportError:  # Windows: no advisory locks, so concurrent runs on one output are not detected
    fcntl = None

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".ppm", ".pgm", ".pbm", ".tif", ".tiff", ".webp")


class ImageReadError(ValueError):
    """An image file is missing, unreadable, undecodable or truncated; ``path`` names it."""

    def __init__(self, path: str | Path, reason: str):
        self.path, self.reason = Path(path), reason
        super().__init__(f"{path}: {reason}")


class OutputExistsError(FileExistsError):
    """An output already exists (pass ``overwrite``), or would replace an input (never allowed)."""


class OutputBusyError(OSError):
    """Another run (another process, or another writer in this one) is writing the same output now."""


class OutputLock:
    """Holds ``path`` for one writer until :meth:`release`: an exclusive lock on the file ``.<name>.lock``
    beside it (its folder created), which the system also releases when the process ends, killed or not.
    The lock file is removed on release. Where the system has no ``fcntl`` (Windows) nothing is locked.

    Raises:
        OutputBusyError: another writer holds it; the message names the output and the lock file.
        OSError: the lock cannot be taken (e.g. a file system without locks), naming the output.
    """

    def __init__(self, path: str | Path):
        path = Path(path)
        self.file = path.with_name(f".{path.name}.lock")
        self._handle: IO | None = None
        if fcntl is None:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        while self._handle is None:
            handle = open(self.file, "a")
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as error:
                handle.close()
                if isinstance(error, BlockingIOError):
                    raise OutputBusyError(
                        f"{path} is being written by another run now (it holds {self.file}): wait for it, "
                        "or choose another output"
                    ) from None
                raise OSError(f"{path}: cannot lock {self.file} against other runs ({error})") from error
            if self._is_current(handle):
                self._handle = handle
            else:  # locked a lock file its holder removed on release: take the new one
                handle.close()

    def _is_current(self, handle: IO) -> bool:
        try:
            return os.stat(self.file).st_ino == os.fstat(handle.fileno()).st_ino
        except FileNotFoundError:
            return False

    def release(self) -> None:
        """Remove the lock file and let the output go (again: nothing). Removed while still locked, so
        that a writer which opened it meanwhile sees, by its inode, that it is no longer current."""
        if self._handle is not None and not self._handle.closed:
            self.file.unlink(missing_ok=True)
            self._handle.close()


def _jpeg_is_whole(data: bytes) -> bool | None:
    """Walk a JPEG's segments from its start-of-image marker: True at its end-of-image marker, False
    when the data ends first, None when the structure is not one this walk understands (then the
    decoder judges). Data appended after the end marker (phone "motion photo" trailers) is ignored."""
    position, size = 2, len(data)
    while position + 1 < size:
        if data[position] != 0xFF:
            return None
        marker = data[position + 1]
        if marker == 0xFF:  # fill byte before a marker
            position += 1
        elif marker == 0xD9:
            return True
        elif 0xD0 <= marker <= 0xD7 or marker == 0x01:  # restart markers and TEM stand alone
            position += 2
        elif position + 4 > size:
            return False
        else:
            position += 2 + int.from_bytes(data[position + 2 : position + 4], "big")
            if marker == 0xDA:
                # entropy-coded data: 0xFF in it is followed by 0x00 (stuffing) or a restart marker
                while True:
                    position = data.find(b"\xff", position)
                    if position < 0 or position + 1 >= size:
                        return False
                    following = data[position + 1]
                    if following == 0x00 or 0xD0 <= following <= 0xD7:
                        position += 2
                    else:
                        break
    return False


def _truncation(data: bytes) -> str | None:
    """Why an encoded image is cut short, or None when its format's end marker is where it must be."""
    if data[:2] == b"\xff\xd8":
        if _jpeg_is_whole(data) is False:
            return "truncated JPEG (the data ends before its end-of-image marker)"
    elif data[:8] == b"\x89PNG\r\n\x1a\n" and data.rfind(b"IEND") < 0:
        return "truncated PNG (no IEND chunk)"
    return None


def read_image(path: str | Path, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """Read an image with ``cv2.imdecode``, refusing what OpenCV would read only in part.

    Args:
        path: image file (any name, non-ASCII too).
        flags: ``cv2.IMREAD_*`` flags (colour BGR by default; ``cv2.IMREAD_GRAYSCALE`` for grey).

    Returns:
        The decoded image (uint8 for 8-bit files).

    Raises:
        ImageReadError: the file is missing, not a file, empty, undecodable or truncated.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageReadError(path, "no such file" if not path.exists() else "not a file")
    try:
        data = path.read_bytes()
    except OSError as error:
        raise ImageReadError(path, f"cannot be read ({error.strerror or error})") from error
    if not data:
        raise ImageReadError(path, "empty file")
    reason = _truncation(data)
    if reason:
        raise ImageReadError(path, reason)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if image is None or image.size == 0:
        raise ImageReadError(path, "not an image OpenCV can decode")
    return image


def list_images(folder: str | Path, recursive: bool = False) -> list[Path]:
    """Image files (by suffix, :data:`IMAGE_SUFFIXES`) in ``folder``, sorted by path.

    Raises:
        FileNotFoundError: ``folder`` does not exist.
        NotADirectoryError: ``folder`` is not a folder.
    """
    folder = Path(folder)
    if not folder.exists():
        raise FileNotFoundError(f"image folder not found: {folder}")
    if not folder.is_dir():
        raise NotADirectoryError(f"not a folder of images: {folder}")
    found = folder.rglob("*") if recursive else folder.iterdir()
    return sorted(p for p in found if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def read_images(paths: Iterable[str | Path], flags: int = cv2.IMREAD_COLOR) -> tuple[list, list[ImageReadError]]:
    """Read every image that is whole and collect the errors of the others, for the caller to report
    (each names its file).

    Returns:
        ``(read, skipped)``: ``(path, image)`` pairs in input order, and the errors of the skipped files.
    """
    read, skipped = [], []
    for path in paths:
        try:
            read.append((Path(path), read_image(path, flags)))
        except ImageReadError as error:
            skipped.append(error)
    return read, skipped


def _holds(outer: Path, inner: Path) -> bool:
    return outer == inner or outer in inner.parents


def check_output(path: str | Path, inputs: Iterable[str | Path] = (), overwrite: bool = False) -> Path:
    """Check, before any work, that ``path`` may be written; create its parent folder.

    Args:
        path: the output file or folder.
        inputs: the files and folders the job reads: an output that is, or holds, one is refused.
        overwrite: allow replacing an existing output (a non-empty folder, or a file).

    Returns:
        ``path`` resolved.

    Raises:
        OutputExistsError: the output is or holds an input, or exists and ``overwrite`` is False.
        OSError: the parent folder cannot be created.
    """
    target = Path(path).expanduser().resolve()
    for item in inputs:
        source = Path(item).expanduser().resolve()
        if _holds(target, source) or (target.exists() and source.exists() and os.path.samefile(target, source)):
            raise OutputExistsError(f"output {path} is, or holds, the input {item}: choose another output")
        if source.is_dir() and target.exists() and _holds(source, target) and target.suffix.lower() in IMAGE_SUFFIXES:
            raise OutputExistsError(f"output {path} is an image inside the input folder {item}: choose another output")
    exists = target.is_file() or (target.is_dir() and any(target.iterdir()))
    if exists and not overwrite:
        raise OutputExistsError(f"output {path} already exists: pass --overwrite to replace it")
    target.parent.mkdir(parents=True, exist_ok=True)
    return target


def _temporary_name(target: Path, kind: str) -> Path:
    handle, name = tempfile.mkstemp(prefix=f".{target.stem}.{kind}-", suffix=target.suffix, dir=target.parent)
    os.close(handle)
    os.unlink(name)
    return Path(name)


@contextmanager
def atomic_file(path: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix, so writers pick the right format); on
    success, check that a non-empty file was written there and move it onto ``path``.

    Raises:
        OutputExistsError: ``path`` exists and ``overwrite`` is False (checked before and after).
        OSError: nothing was written to the temporary path.
    """
    target = check_output(path, overwrite=overwrite)
    partial = _temporary_name(target, "partial")
    try:
        yield partial
        if not partial.is_file() or partial.stat().st_size == 0:
            raise OSError(f"nothing was written to {path}")
        check_output(target, overwrite=overwrite)
        os.replace(partial, target)
    finally:
        partial.unlink(missing_ok=True)


def write_image(path: str | Path, image: np.ndarray, overwrite: bool = False) -> None:
    """``cv2.imwrite`` through :func:`atomic_file`: the picture is in place whole, or not at all.

    Raises:
        OutputExistsError: ``path`` exists and ``overwrite`` is False.
        OSError: OpenCV wrote nothing or refused the image (no writer for the extension, a failed encode).
    """
    with atomic_file(path, overwrite) as partial:
        try:
            written = cv2.imwrite(str(partial), image)
        except cv2.error as error:  # e.g. a channel count the format cannot hold
            raise OSError(f"OpenCV could not write {path}: {error.err}") from error
        if not written:
            raise OSError(f"OpenCV could not write {path}")


@contextmanager
def atomic_dir(path: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a fresh empty folder beside ``path``; on success, put it in the place of ``path``.

    The folder is built from nothing every time, so the output never mixes a new run with an old
    one; on an error it is removed and ``path`` is left as it was.

    Raises:
        OutputExistsError: ``path`` is a non-empty folder or a file and ``overwrite`` is False.
    """
    target = check_output(path, overwrite=overwrite)
    partial = Path(tempfile.mkdtemp(prefix=f".{target.name}.partial-", dir=target.parent))
    umask = os.umask(0)
    os.umask(umask)
    partial.chmod(0o777 & ~umask)  # mkdtemp's 0700 would outlive the rename
    try:
        yield partial
        check_output(target, overwrite=overwrite)
        if target.exists():
            old = _temporary_name(target, "old")
            os.replace(target, old)
            os.replace(partial, target)
            if old.is_dir():
                shutil.rmtree(old)
            else:
                old.unlink()
        else:
            os.replace(partial, target)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
