"""onnxruntime session for the descriptor network: providers, threads, precision and the model's metadata.

The exported model carries what inference needs (patch size, support factor, descriptor size,
version) in its ONNX metadata, so the runtime never hard-codes the training set-up.

The package ships the network three times, all with float32 input and output: ``mrdesc.onnx``
(fp32), ``mrdesc-fp16.onnx`` (fp16 weights and arithmetic, for GPUs) and ``mrdesc-int8.onnx``
(statically quantized, QDQ). ``precision="auto"`` takes fp16 under the CUDA provider and fp32 on the
CPU, where int8 measured slower (``benchmarks/bench_compute.py``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import onnxruntime as ort

MODEL_FILES = {"fp32": "mrdesc.onnx", "fp16": "mrdesc-fp16.onnx", "int8": "mrdesc-int8.onnx"}
PRECISIONS = ("auto", *MODEL_FILES)
META_PREFIX = "cvmrdesc."


def default_model_path(precision: str = "fp32") -> Path:
    """The model of ``precision`` (fp32, fp16 or int8) shipped inside the package."""
    if precision not in MODEL_FILES:
        raise ValueError(f"precision must be one of {sorted(MODEL_FILES)}, got {precision!r}")
    return Path(str(resources.files("cvmrdesc") / "models" / MODEL_FILES[precision]))


def resolve_precision(precision: str, providers: list[str]) -> str:
    """``auto`` -> fp16 when the CUDA provider leads ``providers``, else fp32; other values pass through."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision != "auto":
        return precision
    return "fp16" if providers and providers[0] == "CUDAExecutionProvider" else "fp32"


@dataclass(frozen=True)
class ModelInfo:
    """What the runtime reads from a model file's metadata.

    Attributes:
        version: model version string.
        patch_size: side of the input patch in pixels.
        support: side of the support region in units of ``kp.size``.
        descriptor_size: length of the output descriptor.
        metadata: every ``cvmrdesc.*`` entry, JSON values decoded.
        max_anisotropy: affine shape normalisation the model was trained with (1 = none; models from
            before it lack the entry).
    """

    version: str
    patch_size: int
    support: float
    descriptor_size: int
    metadata: dict
    max_anisotropy: float = 1.0


def default_providers() -> list[str]:
    """CUDA first when this onnxruntime build has it, then the CPU."""
    available = ort.get_available_providers()
    return [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in available]


class DescriptorSession:
    """An onnxruntime session over a descriptor model.

    Args:
        model_path: ONNX file; the shipped model of ``precision`` when None.
        providers: onnxruntime execution providers, in priority order; :func:`default_providers` when None.
        num_threads: intra-op threads for the CPU provider; 0 lets onnxruntime choose (one per core).
        precision: which shipped model to load when ``model_path`` is None: fp32, fp16, int8, or auto
            (:func:`resolve_precision`).

    Raises:
        FileNotFoundError: the model file does not exist.
        ValueError: the file lacks the cvmrdesc metadata or has an unexpected input shape.
    """

    def __init__(
        self,
        model_path: str | Path | None = None,
        providers: list[str] | None = None,
        num_threads: int = 0,
        precision: str = "auto",
    ):
        providers = providers or default_providers()
        resolved = resolve_precision(precision, providers)
        path = Path(model_path) if model_path is not None else default_model_path(resolved)
        if not path.is_file():
            raise FileNotFoundError(f"descriptor model not found: {path}")
        options = ort.SessionOptions()
        options.intra_op_num_threads = num_threads
        options.inter_op_num_threads = 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(str(path), options, providers=providers)
        if model_path is None and precision == "auto" and self.session.get_providers()[0] != providers[0]:
            # the CUDA provider was asked for but did not load: the CPU runs the fp32 model instead
            resolved, path = "fp32", default_model_path("fp32")
            self.session = ort.InferenceSession(str(path), options, providers=providers)
        self.path, self.precision = path, resolved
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
            str(meta["version"]),
            int(meta["patch_size"]),
            float(meta["support"]),
            int(meta["descriptor_size"]),
            meta,
            float(meta.get("max_anisotropy", 1.0)),
        )

    @property
    def providers(self) -> list[str]:
        return self.session.get_providers()

    def run(self, patches: np.ndarray) -> np.ndarray:
        """(B, P, P) float32 patches -> (B, D) float32 descriptors."""
        return self.session.run(None, {self._input: patches[:, None]})[0]

    def run_batched(self, patches: np.ndarray, batch_size: int) -> np.ndarray:
        """(N, P, P) float32 patches -> (N, D) float32 descriptors, ``batch_size`` patches per call."""
        out = np.empty((len(patches), self.info.descriptor_size), np.float32)
        for start in range(0, len(patches), batch_size):
            out[start : start + batch_size] = self.run(patches[start : start + batch_size])
        return out
