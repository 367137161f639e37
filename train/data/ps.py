"""The PS scene format (Mitra et al.; close to the Brown/MVS layout), one folder per scene:

- ``patches.npy``: (N, 96, 96) uint8 patches, memory-mapped on reading;
- ``info.txt``: one line per patch: ``point_id image_id x y scale angle`` (pixels, degrees);
- ``matches.txt``: matching patch pairs ``i j`` (patches of one 3D point);
- ``test_pairs.txt`` (test scenes): ``i j label`` with label 1 for matching, 0 for non-matching;
- ``scene.json``: how the scene was built and what it holds (:class:`SceneInfo`): ``kind``
  (``"multi-view"`` from SfM, ``"single-image"`` from warped photos), ``support`` (patch side in units of
  ``kp.size``) and ``max_anisotropy`` (affine shape cap, 1 = square regions; absent in scenes from before
  it, meaning 1), ``source`` (the image or photo folder), for multi-view scenes ``images`` (the readable
  images in order: ``image_id`` indexes it), for single-image scenes ``holdout_every`` and ``max_side``
  (the photo hold-out rule and size, which validation repeats); then counts, build options and
  statistics. Every tool reads it through :meth:`SceneInfo.read`.

Written by :func:`write_ps` into a folder that the builders move into place only when complete.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cvmrdesc.files import atomic_dir

INFO_COLUMNS = ("point_id", "image_id", "x", "y", "scale", "angle")


@dataclass
class PSScene:
    """A PS scene.

    Attributes:
        patches: (N, S, S) uint8, a read-only memory map when read from disk.
        info: (N, 6) float64 columns ``INFO_COLUMNS``.
        matches: (M, 2) int64 matching patch pairs.
        test_pairs: (P, 3) int64 ``i j label`` rows, or None.
    """

    patches: np.ndarray
    info: np.ndarray
    matches: np.ndarray
    test_pairs: np.ndarray | None = None

    @property
    def point_ids(self) -> np.ndarray:
        return self.info[:, 0].astype(np.int64)


KINDS = ("multi-view", "single-image")


@dataclass
class SceneInfo:
    """The ``scene.json`` of a PS scene (module docstring).

    Attributes:
        kind: ``"multi-view"`` or ``"single-image"``.
        support: patch side in units of ``kp.size``; training must use the support it was cut at.
        max_anisotropy: affine shape normalisation cap of the patches (1 = none).
        source: the folder the scene was built from.
        images: multi-view scenes: the source images in ``image_id`` order.
        holdout_every, max_side: single-image scenes: every n-th photo held out, photos shrunk to this side.
        stats: every other entry (counts, build options, statistics), written as given.
    """

    kind: str
    support: float
    max_anisotropy: float = 1.0
    source: str | None = None
    images: list[str] | None = None
    holdout_every: int | None = None
    max_side: int | None = None
    stats: dict = field(default_factory=dict)

    NAMED = ("kind", "support", "max_anisotropy", "source", "images", "holdout_every", "max_side")

    @property
    def geometry(self) -> tuple[float, float]:
        """``(support, max_anisotropy)``: the patch geometry the scene was cut with."""
        return float(self.support), float(self.max_anisotropy)

    def to_dict(self) -> dict:
        """The JSON object: the named entries (those set) first, then ``stats``."""
        named = {key: getattr(self, key) for key in self.NAMED if getattr(self, key) is not None}
        return {**named, **self.stats}

    @classmethod
    def from_dict(cls, entries: dict) -> SceneInfo:
        """Parse a ``scene.json`` object; ``kind`` defaults to multi-view and ``max_anisotropy`` to 1 (older scenes).

        Raises:
            ValueError: not an object, no ``support``, or an unknown ``kind``.
        """
        if not isinstance(entries, dict) or "support" not in entries:
            raise ValueError("not a scene description (no support)")
        named = {key: entries[key] for key in cls.NAMED if key in entries}
        named.setdefault("kind", "multi-view")
        if named["kind"] not in KINDS:
            raise ValueError(f"unknown scene kind {named['kind']!r}: one of {KINDS}")
        return cls(**named, stats={k: v for k, v in entries.items() if k not in cls.NAMED})

    @classmethod
    def read(cls, folder: str | Path) -> SceneInfo:
        """The ``scene.json`` of ``folder``.

        Raises:
            FileNotFoundError: no such folder or no ``scene.json`` in it. NotADirectoryError: not a folder.
            ValueError: ``scene.json`` cannot be read or is not a scene description (names the file).
        """
        folder = Path(folder)
        if not folder.exists():
            raise FileNotFoundError(f"scene folder not found: {folder}")
        if not folder.is_dir():
            raise NotADirectoryError(f"not a scene folder: {folder}")
        path = folder / "scene.json"
        if not path.is_file():
            raise FileNotFoundError(f"{folder} is not a PS scene (no scene.json): build it with python -m train scene")
        try:
            return cls.from_dict(json.loads(path.read_text()))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, ValueError) as error:
            raise ValueError(f"{path} cannot be read ({error})") from None


def split_tracks(point_ids: np.ndarray) -> list[np.ndarray]:
    """Index arrays of the runs of equal ids in sorted (N,) ``point_ids``: one track per 3D point."""
    starts = np.flatnonzero(np.r_[True, point_ids[1:] != point_ids[:-1]])
    return np.split(np.arange(len(point_ids)), starts[1:])


def track_pairs(track: np.ndarray) -> np.ndarray:
    """(K, 2) all index pairs i < j of a track's patch indices: the matching pairs of one 3D point."""
    i, j = np.triu_indices(len(track), k=1)
    return np.stack([track[i], track[j]], axis=1)


def to_uint8(patches: np.ndarray) -> np.ndarray:
    """Float patches in [0, 1] -> uint8, the PS storage type."""
    return np.clip(np.rint(patches * 255.0), 0, 255).astype(np.uint8)


def write_ps(folder: str | Path, scene: PSScene, info: SceneInfo | None = None) -> None:
    """Write ``scene`` into ``folder`` (created), with its ``scene.json`` when ``info`` is given."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if scene.patches.dtype != np.uint8 or scene.patches.ndim != 3 or len(scene.info) != len(scene.patches):
        raise ValueError("patches must be (N, S, S) uint8 with one info row each")
    np.save(folder / "patches.npy", np.ascontiguousarray(scene.patches))
    np.savetxt(
        folder / "info.txt", scene.info, fmt=["%d", "%d", "%.3f", "%.3f", "%.4f", "%.3f"], header=" ".join(INFO_COLUMNS)
    )
    np.savetxt(folder / "matches.txt", scene.matches.reshape(-1, 2), fmt="%d")
    if scene.test_pairs is not None:
        np.savetxt(folder / "test_pairs.txt", scene.test_pairs.reshape(-1, 3), fmt="%d")
    if info is not None:
        (folder / "scene.json").write_text(json.dumps(info.to_dict(), indent=1))


def save_scene(out: str | Path, scene: PSScene, info: SceneInfo, overwrite: bool = False) -> None:
    """Write ``scene`` and its ``scene.json`` into a fresh temporary folder beside ``out`` and move it into
    place when complete (:func:`cvmrdesc.files.atomic_dir`), so nothing of an earlier scene stays in it."""
    with atomic_dir(out, overwrite) as partial:
        write_ps(partial, scene, info)


def _load_table(path: Path, columns: int, dtype=np.float64) -> np.ndarray:
    """(R, columns) rows of a text table, or a ValueError naming the file."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (a PS scene needs it)")
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "loadtxt: input contained no data")  # a scene without pairs
            table = np.loadtxt(path, dtype=dtype, ndmin=2)
    except (ValueError, OSError) as error:
        raise ValueError(f"{path}: not a table of numbers ({error})") from None
    if table.size == 0:
        return np.zeros((0, columns), dtype)
    if table.shape[1] != columns:
        raise ValueError(f"{path}: {table.shape[1]} columns, expected {columns}")
    return table


def _check_indices(path: Path, pairs: np.ndarray, count: int) -> None:
    if len(pairs) and (pairs.min() < 0 or pairs.max() >= count):
        bad = pairs[(pairs < 0) | (pairs >= count)][0]
        raise ValueError(f"{path}: patch index {bad} outside the scene's {count} patches: rebuild the scene")


def read_ps(folder: str | Path) -> PSScene:
    """Read a PS scene; the patches stay on disk (memory map) until used.

    Raises:
        FileNotFoundError: no such scene, or one of its files is missing.
        ValueError: the files disagree (info rows and patch count, match or test-pair indices outside the
            patches, labels other than 0 and 1) or cannot be read; the message names the file.
    """
    folder = Path(folder)
    if not (folder / "patches.npy").is_file():
        raise FileNotFoundError(f"no PS scene (patches.npy) in {folder}")
    try:
        patches = np.load(folder / "patches.npy", mmap_mode="r")
    except (ValueError, OSError) as error:
        raise ValueError(f"{folder / 'patches.npy'}: not a numpy array file ({error})") from None
    if patches.dtype != np.uint8 or patches.ndim != 3:
        raise ValueError(f"{folder / 'patches.npy'}: {patches.dtype} {patches.shape}, expected (N, S, S) uint8")
    info = _load_table(folder / "info.txt", len(INFO_COLUMNS))
    matches = _load_table(folder / "matches.txt", 2, np.int64)
    test_path = folder / "test_pairs.txt"
    test_pairs = _load_table(test_path, 3, np.int64) if test_path.exists() else None
    if len(info) != len(patches):
        raise ValueError(f"{folder / 'info.txt'}: {len(info)} info rows but {len(patches)} patches in patches.npy")
    _check_indices(folder / "matches.txt", matches, len(patches))
    if test_pairs is not None:
        _check_indices(test_path, test_pairs[:, :2], len(patches))
        if not np.isin(test_pairs[:, 2], (0, 1)).all():
            raise ValueError(f"{test_path}: labels must be 0 or 1")
    return PSScene(patches, info, matches, test_pairs)
