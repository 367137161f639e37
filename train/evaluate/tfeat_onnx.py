"""TFeat's network on onnxruntime, MRDesc's engine: the engine-for-engine speed baseline of
``benchmarks/bench_compute.py`` (#13 names TFeat in torch, :mod:`train.evaluate.tfeat`)."""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from cvmrdesc.patches import keypoint_geometry
from cvmrdesc.runtime import load_onnx, run_in_batches, session_options
from train.describe import TorchDescriber
from train.evaluate.tfeat import PATCH_SIZE
from train.export import export_graph


class OnnxTFeat:
    """A TFeat describer's network exported to ONNX and run by onnxruntime's CPU provider, on the patches the
    describer cuts (descriptors within 1e-5 of torch's, by test).

    Args:
        describer: the torch describer (``train.evaluate.descriptors.make("tfeat", ...)``), its model in eval mode.
        threads: onnxruntime's intra-op threads (0 = one per core).
    """

    def __init__(self, describer: TorchDescriber, threads: int = 0):
        self.describer = describer
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / "tfeat.onnx"
            export_graph(describer.model, path, {}, PATCH_SIZE, ("patches", "descriptors"), "TFeat")
            self.session = load_onnx(path, session_options(threads), ["CPUExecutionProvider"])
        self.width = self.session.get_outputs()[0].shape[1]

    def __call__(self, image: np.ndarray, keypoints: Sequence[cv2.KeyPoint]) -> np.ndarray:
        """(N, width) float32 descriptors of ``keypoints`` on ``image`` (grey or BGR), row i for keypoint i."""
        patches = self.describer.patches(image, keypoint_geometry(keypoints))[:, None]
        return run_in_batches(self._run, patches, self.describer.batch_size, self.width)

    def _run(self, patches: np.ndarray) -> np.ndarray:
        return self.session.run(None, {"patches": patches})[0]
