"""hloc-compatible feature and match files (HDF5), written resumably and never left half written.

Layout (hloc's, so its matchers, localisation and COLMAP import read them as they are):

- features file: one group per image name (a name with ``/`` makes nested groups), holding
  ``keypoints`` (N, 2) float32 in pixels with the centre of the top-left pixel at (0, 0) (OpenCV's
  and hloc's convention; COLMAP's is 0.5 more), ``descriptors`` (D, N) float32 (hloc stores them
  transposed), ``scores`` (N,) float32 (the detector's response), ``image_size`` (2,) int (width,
  height), and ours beside them: ``sizes`` (N,) and ``angles`` (N,) float32, OpenCV's ``kp.size``
  (pixels) and ``kp.angle`` (degrees, clockwise on screen), so the keypoints can be rebuilt whole; with
  several geometries a keypoint (``hypotheses``), ``hypotheses`` (N, K, D) float32 as well, the descriptors at
  each geometry, ``descriptors`` being the second of them (``[:, 1]``, the refined one) for hloc's matchers.
- matches file: one group per pair, named by :func:`names_to_pair`, holding ``matches0`` (N0,) int32
  (the index in image 1 of each keypoint of image 0's match, -1 for none) and ``matching_scores0``
  (N0,) float32.

Both files are written through :class:`ResumableH5`: new entries go to small part files beside the
HDF5 file (one per image, one per chunk of pairs), and the HDF5 file is only ever replaced whole, so
a kill loses at most the work in flight and never corrupts the file, and a new run skips what is
done. Each entry carries a stamp of what it was made from (the image file's size and modification
time; for a pair, both images' stamps), so a changed image is described again and its pairs matched
again.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np

from cvmrdesc.files import OutputExistsError, OutputLock, atomic_file

CONFIG_ATTR = "cvmrdesc_config"
STAMP_ATTR = "cvmrdesc_stamp"


def names_to_pair(name0: str, name1: str) -> str:
    """hloc's key of an image pair in a matches file."""
    return "/".join((name0.replace("/", "-"), name1.replace("/", "-")))


@dataclass
class Features:
    """Local features of one image.

    Attributes:
        keypoints: (N, 2) float32 pixel positions, top-left pixel centre at (0, 0).
        descriptors: (N, D) float32, row i for keypoint i (stored transposed, as hloc does).
        scores: (N,) float32 detector responses.
        image_size: (width, height) in pixels.
        sizes: (N,) float32 keypoint diameters in pixels (``kp.size``).
        angles: (N,) float32 keypoint orientations in degrees (``kp.angle``; -1 = none).
        hypotheses: (N, K, D) float32 descriptors at K geometries a keypoint
            (:meth:`cvmrdesc.MRDescExtractor.compute_hypotheses`), matched by their nearest pair; None when
            each keypoint has one.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray
    image_size: tuple[int, int]
    sizes: np.ndarray
    angles: np.ndarray
    hypotheses: np.ndarray | None = None

    @classmethod
    def from_keypoints(
        cls, keypoints, descriptors: np.ndarray, image_shape: tuple[int, ...], hypotheses: np.ndarray | None = None
    ) -> Features:
        """From OpenCV keypoints, their (N, D) descriptors, the (H, W[, C]) image shape and, where described at
        several geometries, their (N, K, D) ``hypotheses``."""
        keypoints = tuple(keypoints)
        return cls(
            np.array([k.pt for k in keypoints], np.float32).reshape(-1, 2),
            np.ascontiguousarray(descriptors, np.float32).reshape(len(keypoints), np.shape(descriptors)[-1]),
            np.array([k.response for k in keypoints], np.float32),
            (int(image_shape[1]), int(image_shape[0])),
            np.array([k.size for k in keypoints], np.float32),
            np.array([k.angle for k in keypoints], np.float32),
            None if hypotheses is None else np.ascontiguousarray(hypotheses, np.float32),
        )

    @property
    def matching_descriptors(self) -> np.ndarray:
        """What a pair is matched on: the (N, K, D) ``hypotheses`` where there are, else the (N, D) descriptors."""
        return self.descriptors if self.hypotheses is None else self.hypotheses

    def to_keypoints(self) -> list[cv2.KeyPoint]:
        """The keypoints as ``cv2.KeyPoint`` (position, size, angle, response)."""
        return [
            cv2.KeyPoint(float(x), float(y), float(s), float(a), float(r))
            for (x, y), s, a, r in zip(self.keypoints, self.sizes, self.angles, self.scores)
        ]

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The datasets of the image's group in a features file."""
        arrays = {
            "keypoints": self.keypoints,
            "descriptors": np.ascontiguousarray(self.descriptors.T),
            "scores": self.scores,
            "image_size": np.array(self.image_size, np.int64),
            "sizes": self.sizes,
            "angles": self.angles,
        }
        if self.hypotheses is not None:
            arrays["hypotheses"] = self.hypotheses
        return arrays

    @classmethod
    def from_arrays(cls, group: h5py.Group | dict) -> Features:
        return cls(
            np.asarray(group["keypoints"], np.float32),
            np.ascontiguousarray(np.asarray(group["descriptors"], np.float32).T),
            np.asarray(group["scores"], np.float32),
            tuple(int(v) for v in np.asarray(group["image_size"])),
            np.asarray(group["sizes"], np.float32),
            np.asarray(group["angles"], np.float32),
            np.asarray(group["hypotheses"], np.float32) if "hypotheses" in group else None,
        )


def match_arrays(matches: np.ndarray, num_keypoints0: int, scores: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """(M, 2) index pairs -> hloc's ``matches0`` and ``matching_scores0`` for a pair's group."""
    matches0 = np.full(num_keypoints0, -1, np.int32)
    matching_scores0 = np.zeros(num_keypoints0, np.float32)
    matches0[matches[:, 0]] = matches[:, 1]
    matching_scores0[matches[:, 0]] = 1.0 if scores is None else scores
    return {"matches0": matches0, "matching_scores0": matching_scores0}


def _groups_with(f: h5py.File, dataset: str) -> list[str]:
    """Names of the groups of an open HDF5 file that hold ``dataset``, in the file's order."""
    found = []
    f.visititems(lambda name, item: found.append(name) if isinstance(item, h5py.Group) and dataset in item else None)
    return found


def _stamps_in(f: h5py.File) -> dict[str, str]:
    """The stamp of every group of an open file that holds datasets ('' for groups without one)."""
    stamps = {}

    def visit(name: str, item) -> None:
        if isinstance(item, h5py.Group) and any(isinstance(v, h5py.Dataset) for v in item.values()):
            stamps[name] = str(item.attrs.get(STAMP_ATTR, ""))

    f.visititems(visit)
    return stamps


def read_config(path: str | Path) -> str:
    """The settings (JSON) a features or matches file was made with ('' when it records none)."""
    with h5py.File(path, "r") as f:
        return str(f.attrs.get(CONFIG_ATTR, ""))


def read_stamps(path: str | Path) -> dict[str, str]:
    """Entry name -> stamp (what it was made from) of a features or matches file."""
    with h5py.File(path, "r") as f:
        return _stamps_in(f)


def read_datasets(path: str | Path) -> dict[str, np.ndarray]:
    """Every dataset of an HDF5 file by its path inside it (to compare two files whole)."""
    found = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, item: found.update({name: item[()]}) if isinstance(item, h5py.Dataset) else None)
    return found


def keypoint_counts(path: str | Path) -> dict[str, int]:
    """Keypoints per image of a features file, read without loading the descriptors."""
    with h5py.File(path, "r") as f:
        return {name: f[name]["keypoints"].shape[0] for name in _groups_with(f, "keypoints")}


def read_features(path: str | Path, name: str) -> Features:
    """The features of image ``name`` from a features file (KeyError naming it when absent)."""
    with h5py.File(path, "r") as f:
        if name not in f or "keypoints" not in f[name]:
            raise KeyError(f"{path} holds no features of {name!r}")
        return Features.from_arrays(f[name])


def read_matches(path: str | Path, name0: str, name1: str) -> np.ndarray:
    """(M, 2) index pairs (into image 0, image 1) of a pair from a matches file, in either order."""
    with h5py.File(path, "r") as f:
        for key, flip in ((names_to_pair(name0, name1), False), (names_to_pair(name1, name0), True)):
            if key in f and "matches0" in f[key]:
                matches0 = np.asarray(f[key]["matches0"])
                i = np.flatnonzero(matches0 >= 0)
                pairs = np.c_[i, matches0[i]].astype(np.int64)
                return pairs[:, ::-1][np.argsort(pairs[:, 1], kind="stable")] if flip else pairs
    raise KeyError(f"{path} holds no matches of {name0!r} and {name1!r}")


PARTS_RECORD = "config.json"  # beside the parts: the settings they were made with


def _parts_folder(path: Path) -> Path:
    """Where :class:`ResumableH5` keeps the unmerged parts of ``path``."""
    return path.with_name(path.name + ".parts")


def _parts_record(path: Path) -> dict | None:
    """``{"config": JSON text, "fresh": bool}`` of the unmerged parts of ``path``, None without parts."""
    record = _parts_folder(path) / PARTS_RECORD
    return json.loads(record.read_text()) if record.is_file() else None


class ResumableH5:
    """An HDF5 file of named groups of arrays, added a few groups at a time, safe to kill at any moment.

    Added groups are first written whole as ``<file>.parts/<hash>.npz`` (through a temporary name);
    :meth:`close` copies the existing file, adds the parts, and moves the copy onto the file. A run
    that was killed leaves its parts; the next run with the same configuration takes them as done.
    Each group may carry a stamp (a string saying what it was made from, e.g. an image's size and
    modification time), so a caller can tell a stale group from a current one.

    Args:
        path: the HDF5 file.
        config: the settings that made the groups (JSON-serialisable), kept in the file; a file or
            parts made with other settings are refused unless ``overwrite``, which starts afresh.
        overwrite: start from nothing even if the file exists (it is replaced on :meth:`close`; a
            killed run of that kind resumes when run again, with or without ``overwrite``).

    Raises:
        OutputExistsError: the file or its parts were made with another configuration.
        OutputBusyError: another run is writing the file now (:class:`cvmrdesc.files.OutputLock`); the
            lock is held from here until :meth:`close` or the end of a ``with`` block.
    """

    def __init__(self, path: str | Path, config: dict, overwrite: bool = False):
        self.path = Path(path)
        self._lock = OutputLock(self.path)
        try:
            self._begin(config, overwrite)
        except BaseException:
            self._lock.release()
            raise

    def _begin(self, config: dict, overwrite: bool) -> None:
        self.parts = _parts_folder(self.path)
        self.config = json.dumps(config, sort_keys=True)
        recorded = _parts_record(self.path)
        if recorded is not None and json.loads(recorded["config"]) != config:
            if not overwrite:
                self._refuse(recorded["config"], self.parts / PARTS_RECORD)
            shutil.rmtree(self.parts)
            recorded = None
        # a fresh run replaces the file; a killed fresh run's parts still say so
        self.fresh = overwrite or bool(recorded and recorded["fresh"]) or not self.path.exists()
        self.stamps: dict[str, str] = {}
        if not self.fresh:
            with h5py.File(self.path, "r") as f:
                if json.loads(f.attrs.get(CONFIG_ATTR, "{}")) != config:
                    self._refuse(f.attrs.get(CONFIG_ATTR, "{}"), self.path)
                self.stamps.update(_stamps_in(f))
        for keys, stamps, _ in self._read_parts():
            self.stamps.update(zip(keys, stamps))

    @staticmethod
    def recorded_config(path: str | Path) -> dict | None:
        """The settings a run on ``path`` would resume with: its unmerged parts' or the file's (None if
        neither records any)."""
        path = Path(path)
        record = _parts_record(path)
        if record is not None:
            return json.loads(record["config"])
        if path.is_file():
            stored = read_config(path)
            return json.loads(stored) if stored else None
        return None

    def _refuse(self, stored: str, where: Path) -> None:
        raise OutputExistsError(
            f"{where} was made with other settings ({stored}, now {self.config}): pass --overwrite to start again"
        )

    def _read_parts(self) -> Iterator[tuple[list[str], list[str], list[dict[str, np.ndarray]]]]:
        parts = sorted(p for p in self.parts.glob("*.npz") if not p.name.startswith("."))  # not temporaries
        for part in parts:
            with np.load(part, allow_pickle=False) as data:
                keys, stamps = [str(k) for k in data["__keys__"]], [str(v) for v in data["__stamps__"]]
                groups = [{} for _ in keys]
                for member in data.files:
                    if not member.startswith("__"):
                        index, name = member.split("/", 1)
                        groups[int(index)][name] = data[member]
            yield keys, stamps, groups

    def __contains__(self, key: str) -> bool:
        return key in self.stamps

    def add(self, groups: list[tuple[str, dict[str, np.ndarray], str]]) -> None:
        """Store ``(key, arrays, stamp)`` groups as one part (whole, until :meth:`close` merges it)."""
        if not groups:
            return
        if not (self.parts / PARTS_RECORD).is_file():
            self.parts.mkdir(parents=True, exist_ok=True)
            with atomic_file(self.parts / PARTS_RECORD, overwrite=True) as partial:
                partial.write_text(json.dumps({"config": self.config, "fresh": self.fresh}))
        arrays = {f"{i}/{name}": array for i, (_, group, _) in enumerate(groups) for name, array in group.items()}
        keys = [key for key, _, _ in groups]
        name = hashlib.sha1("\n".join(keys).encode()).hexdigest() + ".npz"
        with atomic_file(self.parts / name, overwrite=True) as partial:
            with open(partial, "wb") as f:
                np.savez(f, __keys__=np.array(keys), __stamps__=np.array([s for _, _, s in groups]), **arrays)
                f.flush()
                os.fsync(f.fileno())
        self.stamps.update((key, stamp) for key, _, stamp in groups)

    def close(self) -> None:
        """Merge the parts into the file (replaced whole) and remove them, and let the file go to other runs."""
        try:
            self._merge()
        finally:
            self._lock.release()

    def _merge(self) -> None:
        if not self.parts.exists():
            return
        with atomic_file(self.path, overwrite=True) as partial:
            if not self.fresh:
                shutil.copyfile(self.path, partial)
            with h5py.File(partial, "a") as f:
                f.attrs[CONFIG_ATTR] = self.config
                for keys, stamps, groups in self._read_parts():
                    for key, stamp, arrays in zip(keys, stamps, groups):
                        if key in f:
                            del f[key]
                        group = f.create_group(key)
                        group.attrs[STAMP_ATTR] = stamp
                        for name, array in arrays.items():
                            group.create_dataset(name, data=array)
        shutil.rmtree(self.parts)

    def __enter__(self) -> ResumableH5:
        return self

    def __exit__(self, kind, error, trace) -> None:
        if kind is None:
            self.close()
        else:
            self._lock.release()  # the parts stay, for the next run to resume from
