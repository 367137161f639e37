"""onnxruntime session for the descriptor network: providers, threads and the model's metadata.

The exported model carries what inference needs (patch size, support factor, descriptor size,
version) in its ONNX metadata, so the runtime never hard-codes the training set-up.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import onnxruntime as ort

MODEL_FILE = "mrdesc.onnx"
META_PREFIX = "cvmrdesc."


def default_model_path() -> Path:
    """The fp32 model shipped inside the package."""
    return Path(str(resources.files("cvmrdesc") / "models" / MODEL_FILE))


@dataclass(frozen=True)
class ModelInfo:
    """What the runtime reads from a model file's metadata.

    Attributes:
        version: model version string.
        patch_size: side of the input patch in pixels.
        support: side of the support region in units of ``kp.size``.
        descriptor_size: length of the output descriptor.
        metadata: every ``cvmrdesc.*`` entry, JSON values decoded.
    """

    version: str
    patch_size: int
    support: float
    descriptor_size: int
    metadata: dict


def default_providers() -> list[str]:
    """CUDA first when this onnxruntime build has it, then the CPU."""
    available = ort.get_available_providers()
    return [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in available]


class DescriptorSession:
    """An onnxruntime session over a descriptor model.

    Args:
        model_path: ONNX file; the shipped model when None.
        providers: onnxruntime execution providers, in priority order; :func:`default_providers` when None.
        num_threads: intra-op threads for the CPU provider; 0 lets onnxruntime choose (one per core).

    Raises:
        FileNotFoundError: the model file does not exist.
        ValueError: the file lacks the cvmrdesc metadata or has an unexpected input shape.
    """

    def __init__(self, model_path: str | Path | None = None, providers: list[str] | None = None, num_threads: int = 0):
        path = Path(model_path) if model_path is not None else default_model_path()
        if not path.is_file():
            raise FileNotFoundError(f"descriptor model not found: {path}")
        options = ort.SessionOptions()
        options.intra_op_num_threads = num_threads
        options.inter_op_num_threads = 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.path = path
        self.session = ort.InferenceSession(str(path), options, providers=providers or default_providers())
        self.info = self._read_info()
        self._input = self.session.get_inputs()[0].name

    def _read_info(self) -> ModelInfo:
        raw = self.session.get_modelmeta().custom_metadata_map
        meta = {}
        for key, value in raw.items():
            if key.startswith(META_PREFIX):
                try:
                    meta[key[len(META_PREFIX) :]] = json.loads(value)
                except json.JSONDecodeError:
                    meta[key[len(META_PREFIX) :]] = value
        missing = {"version", "patch_size", "support", "descriptor_size"} - meta.keys()
        if missing:
            raise ValueError(f"{self.path} is not a cvmrdesc model: metadata lacks {sorted(missing)}")
        shape = self.session.get_inputs()[0].shape
        if list(shape[1:]) != [1, meta["patch_size"], meta["patch_size"]]:
            raise ValueError(f"{self.path}: input shape {shape} does not match patch_size {meta['patch_size']}")
        return ModelInfo(
            str(meta["version"]), int(meta["patch_size"]), float(meta["support"]), int(meta["descriptor_size"]), meta
        )

    @property
    def providers(self) -> list[str]:
        return self.session.get_providers()

    def run(self, patches: np.ndarray) -> np.ndarray:
        """(B, P, P) float32 patches -> (B, D) float32 descriptors."""
        return self.session.run(None, {self._input: patches[:, None]})[0]
