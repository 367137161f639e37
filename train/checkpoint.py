"""Loading weights and checkpoints without running code from the file.

``torch.load(..., weights_only=False)`` unpickles arbitrary objects, so a crafted ``.pt``/``.pth`` file
runs code when it is read. Every weights file and checkpoint of this project holds tensors and plain
containers (dicts, lists, tuples, strings, numbers, None) only, which ``weights_only=True`` reads.
"""

from __future__ import annotations

import hashlib
import pickle
import zipfile
from pathlib import Path

import torch


class CheckpointError(ValueError):
    """A weights file or checkpoint that is missing, corrupt, or holds more than tensors and plain data."""


def load_weights(path: str | Path, map_location: str | torch.device = "cpu", keys: tuple[str, ...] = ()) -> dict:
    """The dictionary saved in ``path``, read with ``weights_only=True`` (nothing in the file is run).

    Args:
        keys: entries the dictionary must hold.

    Raises:
        CheckpointError: the file is missing, is not a torch file, holds objects other than tensors and
            plain containers (a pickled payload is refused, not run), is not a dictionary, or lacks ``keys``;
            the message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: {'no such file' if not path.exists() else 'not a file'}")
    try:
        loaded = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as error:
        first = str(error).strip().splitlines()[-1] if str(error).strip() else type(error).__name__
        raise CheckpointError(
            f"{path}: refused, it holds more than tensors and plain data (weights-only load failed: {first})"
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile) as error:
        raise CheckpointError(f"{path}: not a torch weights file ({error})") from None
    if not isinstance(loaded, dict):
        raise CheckpointError(f"{path}: holds a {type(loaded).__name__}, not a dictionary of weights")
    missing = [key for key in keys if key not in loaded]
    if missing:
        raise CheckpointError(f"{path}: not a checkpoint of this kind (no {', '.join(map(repr, missing))})")
    return loaded


def file_sha256(path: str | Path) -> str:
    """The SHA-256 of a file: exported models record their checkpoint's (so a recipe knows them current),
    checkpoints their teacher's (so a run resumes with the teacher it started with)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
