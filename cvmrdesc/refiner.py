"""Keypoint geometry refinement: a small network reads each keypoint's region in the affine-normalised frame
and corrects the keypoint's orientation and size before it is described (docs/MODEL.md, "Geometry refiner").

SIFT's orientation is a gradient histogram's peak and its size a DoG scale; between wide-baseline views both
disagree with what the view change predicts (in 0.5.0's validation a median of 6.9 degrees in the normalised
frame, and 26% of keypoints off by more than 15). The refiner was trained (``python -m train refiner``) on
pairs of independently detected SIFT keypoints in warped photos to turn and scale each region so that the
two regions of a pair agree. Its ONNX file says the region it reads in its metadata: ``cvmrdesc.support``
(region side in ``kp.size``), ``cvmrdesc.patch_size``, and ``cvmrdesc.max_anisotropy`` and
``cvmrdesc.shape_iterations`` (the affine shapes it reads, which must be the descriptor's; 3 iterations
when absent). ``cvmrdesc.turn_gain`` and ``cvmrdesc.size_gain`` (1 when absent) scale its predicted turn
and log-size before they are applied: chosen on validation, as a partial correction matches better than
a full one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cvmrdesc.patches import SHAPE_ITERATIONS, PatchSampler, image_angles, normalised_angles
from cvmrdesc.runtime import META_PREFIX, load_onnx, model_metadata, run_in_batches, session_options

REFINER_FILE = "geometry-refiner.onnx"
REFINER_KIND = "geometry-refiner"
_MODELS = Path(__file__).parent / "models"
# patches per inference call: a chunk's 256 in one call took 64.3 us a patch, batches of 32 53.3 (16: 54.0,
# 8: 57.1; one thread, least of 30 interleaved rounds, AVX-512 EPYC)
BATCH_SIZE = 32
OUTPUTS = 3  # per patch: the (cos, sin) of the normalised frame's turn, and the log-size factor


class GeometryRefiner:
    """An onnxruntime session over a geometry refiner model.

    Args:
        model_path: ONNX file; the shipped ``models/geometry-refiner.onnx`` when None.
        num_threads: intra-op threads (0: one per core).
        providers: onnxruntime execution providers; the CPU when None (the network is small).

    Attributes:
        support, patch_size, max_anisotropy, shape_iterations: the region the model reads (its metadata).
        turn_gain, size_gain: the factors its predicted turn and log-size are applied with (its metadata).
        version: the model's version (metadata ``cvmrdesc.version``), or None.

    Raises:
        FileNotFoundError: the model file does not exist.
        ValueError: the file is not a loadable ONNX model, is not a geometry refiner (metadata
            ``cvmrdesc.kind``), its metadata is out of range, or its input or output shape disagrees with
            its metadata.
    """

    def __init__(self, model_path: str | Path | None = None, num_threads: int = 1, providers: list[str] | None = None):
        self.path = Path(model_path) if model_path is not None else _MODELS / REFINER_FILE
        if not self.path.is_file():
            raise FileNotFoundError(f"geometry refiner model not found: {self.path}")
        self.session = load_onnx(self.path, session_options(num_threads), providers or ["CPUExecutionProvider"])
        meta = model_metadata(self.session)
        if meta.get("kind") != REFINER_KIND:
            raise ValueError(
                f"{self.path} is not a geometry refiner: metadata {META_PREFIX}kind is {meta.get('kind')!r}"
            )
        self._read_region(meta)
        self.version = meta.get("version")
        self._input = self.session.get_inputs()[0].name
        blank = np.zeros((1, 1, self.patch_size, self.patch_size), np.float32)
        try:
            shape = np.shape(self.session.run(None, {self._input: blank})[0])
        except Exception as error:  # onnxruntime's own errors: the graph does not take such patches
            raise ValueError(f"{self.path}: does not run on one {self.patch_size}-pixel patch ({error})") from None
        if shape != (1, OUTPUTS):
            raise ValueError(
                f"{self.path}: output shape {shape} for one {self.patch_size}-pixel patch, not (1, {OUTPUTS})"
            )

    def _read_region(self, meta: dict) -> None:
        """The region and gains of the metadata, each checked (ValueError naming the file and the entry)."""
        try:
            self.support = float(meta["support"])
            self.patch_size = int(meta["patch_size"])
            self.max_anisotropy = float(meta["max_anisotropy"])
            self.shape_iterations = int(meta.get("shape_iterations", SHAPE_ITERATIONS))
            self.turn_gain = float(meta.get("turn_gain", 1.0))
            self.size_gain = float(meta.get("size_gain", 1.0))
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"{self.path}: refiner metadata unreadable ({error!r})") from None
        ranges = {
            "support": self.support > 0,
            "patch_size": self.patch_size >= 1,
            "max_anisotropy": self.max_anisotropy >= 1,
            "shape_iterations": self.shape_iterations >= 1,
            "turn_gain": 0 <= self.turn_gain <= 1,
            "size_gain": 0 <= self.size_gain <= 1,
        }
        for name in (name for name, ok in ranges.items() if not ok):
            raise ValueError(f"{self.path}: metadata {META_PREFIX}{name} = {getattr(self, name)} is out of range")

    def sampler(self, gray: np.ndarray) -> PatchSampler:
        """The sampler of the refiner's regions on an (H, W) float32 grey image (one per image, thread-safe)."""
        return PatchSampler(
            gray,
            self.support,
            patch_size=self.patch_size,
            max_anisotropy=self.max_anisotropy,
            shape_iterations=self.shape_iterations,
        )

    def refine(self, sampler: PatchSampler, geometry: np.ndarray, shapes: np.ndarray) -> np.ndarray:
        """Refined keypoint geometry.

        Args:
            sampler: :meth:`sampler` of the image.
            geometry: (N, 4) float64 ``x y size angle`` (pixels, degrees; angle -1 is read as 0).
            shapes: (N, 2, 2) affine shapes of these keypoints (:meth:`PatchSampler.affine_shapes` with
                the refiner's ``max_anisotropy``), reused for the refined keypoints' patches.

        Returns:
            (N, 4) float64: the same points; sizes scaled by the predicted factor (0.5x to 2x) to the power
            ``size_gain`` and angles (degrees in [0, 360)) turned by ``turn_gain`` times the predicted
            rotation of the normalised frame.
        """
        geometry = np.array(geometry, np.float64).reshape(-1, 4)
        if len(geometry) == 0:
            return geometry
        geometry[:, 3] = np.where(geometry[:, 3] == -1, 0.0, geometry[:, 3])

        def run(patches: np.ndarray) -> np.ndarray:
            return self.session.run(None, {self._input: patches[:, None]})[0]

        out = run_in_batches(run, sampler(geometry, shapes), BATCH_SIZE, OUTPUTS).astype(np.float64)
        turn = self.turn_gain * np.arctan2(out[:, 1], out[:, 0])
        omega = normalised_angles(np.deg2rad(geometry[:, 3]), shapes) + turn
        geometry[:, 3] = np.degrees(image_angles(omega, shapes)) % 360.0
        geometry[:, 2] *= np.exp(self.size_gain * out[:, 2])
        return geometry
