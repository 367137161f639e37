"""The PS scene format (Mitra et al.; close to the Brown/MVS layout), one folder per scene:

- ``patches.npy``: (N, 96, 96) uint8 patches, memory-mapped on reading;
- ``info.txt``: one line per patch: ``point_id image_id x y scale angle`` (pixels, degrees);
- ``matches.txt``: matching patch pairs ``i j`` (patches of one 3D point);
- ``test_pairs.txt`` (test scenes): ``i j label`` with label 1 for matching, 0 for non-matching.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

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


def to_uint8(patches: np.ndarray) -> np.ndarray:
    """Float patches in [0, 1] -> uint8, the PS storage type."""
    return np.clip(np.rint(patches * 255.0), 0, 255).astype(np.uint8)


def write_ps(folder: str | Path, scene: PSScene) -> None:
    """Write ``scene`` into ``folder`` (created)."""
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
