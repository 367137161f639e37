"""Knowledge distillation: an exported model's descriptors as targets for a network in training
(``python -m train train --teacher MODEL.onnx``), so that a leaner network can learn what a larger one
already knows. The teacher runs in onnxruntime on the CPU: the ONNX file is data, nothing in it runs as code.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from cvmrdesc.patches import PATCH_SIZE
from cvmrdesc.runtime import DescriptorSession
from train.checkpoint import file_sha256
from train.model import DESCRIPTOR_SIZE, Architecture


class Teacher:
    """An fp32 cvmrdesc model that describes the training batches' patches.

    Args:
        path: the teacher's ONNX file (``train export``'s output, e.g. ``cvmrdesc/models/mrdesc.onnx``).
        geometry: (support, max_anisotropy) of the training scenes; the teacher must have been trained on
            patches cut the same way, or its descriptors describe other regions.
        architecture: the student's; its descriptors must be of the teacher's kind (unit length or not).
        threads: onnxruntime intra-op threads.

    Attributes:
        sha256: the file's SHA-256 (checkpoints record it: a run resumes only with the same teacher).

    Raises:
        FileNotFoundError, ValueError: naming ``--teacher`` and the file, for a missing or non-cvmrdesc
            model, an int8 one, or one of another patch geometry or descriptor kind.
    """

    def __init__(self, path: str | Path, geometry: tuple[float, float], architecture: Architecture, threads: int = 1):
        try:
            self.session = DescriptorSession(path, ["CPUExecutionProvider"], num_threads=threads)
        except (FileNotFoundError, IsADirectoryError, ValueError) as error:
            raise type(error)(f"--teacher: {error}") from None
        info = self.session.info
        if info.metadata.get("precision", "fp32") != "fp32":
            raise ValueError(f"--teacher: {path} is an {info.metadata['precision']} model: distil from the fp32 one")
        if (info.patch_size, info.descriptor_size) != (PATCH_SIZE, DESCRIPTOR_SIZE):
            raise ValueError(
                f"--teacher: {path} takes {info.patch_size} px patches to {info.descriptor_size}-D descriptors, "
                f"not {PATCH_SIZE} px to {DESCRIPTOR_SIZE}-D"
            )
        # the support it was trained at: "support" may be one chosen later by measurement
        trained = (info.metadata.get("training_support") or info.support, info.max_anisotropy)
        if trained != tuple(geometry):
            raise ValueError(
                f"--teacher: {path} was trained on (support, max_anisotropy) {trained}, the scenes give {geometry}"
            )
        recorded = info.metadata.get("architecture")
        if not isinstance(recorded, dict):
            raise ValueError(f"--teacher: {path}: metadata architecture = {recorded!r} is not a dictionary")
        unit_length = bool(recorded.get("unit_length", False))
        if unit_length != architecture.unit_length:
            kind = {True: "of", False: "not of"}
            raise ValueError(
                f"--teacher: {path} gives descriptors {kind[unit_length]} unit length, the network's are "
                f"{kind[architecture.unit_length]} unit length: distil like to like (--unit-length)"
            )
        self.sha256 = file_sha256(path)

    def describe(self, patches: np.ndarray, device: str) -> torch.Tensor:
        """(N, 96, 96) float32 patches in [0, 1] -> (N, 128) float32 target descriptors on ``device``."""
        return torch.from_numpy(self.session.run(np.ascontiguousarray(patches, np.float32))).to(device)
