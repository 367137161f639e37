"""MRDescExtractor: the learned multi-resolution descriptor behind OpenCV's Feature2D interface."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from pathlib import Path

import cv2
import numpy as np

from cvmrdesc.patches import PatchSampler, keypoint_geometry, tilt_stretches, to_gray_float
from cvmrdesc.refiner import GeometryRefiner
from cvmrdesc.runtime import (
    CPU_BATCH_SIZE,
    DEVICE_BATCH_SIZE,
    DescriptorSession,
    available_cores,
    check_flag,
    check_integer,
    check_real,
    check_shape_iterations,
    check_threads,
    open_session,
)

# most keypoints per unit of work of compute(): each chunk's affine shapes are estimated in one vectorised
# pass, then its batches sampled and described (128 to 1,024 measured alike)
CHUNK_KEYPOINTS = 256
# patches cut per sampler call (whole batches): sampling batch by batch between inference calls measured 3-7%
# slower; 128 and 256 measured alike, and 128 hold 4.7 MB per worker
SAMPLED_KEYPOINTS = 128
# compute_hypotheses' tilted regions, chosen on the validation photos with 0.5.1 (docs/MODEL.md, "Tilt hypotheses"):
# 6 directions at axis ratio 2 gave 0.5793 on the 48 pairs and 0.5714 on 153 new warps, 4 gave 0.5773 and
# 0.5681, the two geometries alone 0.5624 and 0.5487; ratios 1.5 and 2.5 (4 directions) 0.5742 and 0.5769
TILT_DIRECTIONS = 6
TILT = 2.0


def side_by_side(affine: np.ndarray, square: np.ndarray) -> np.ndarray:
    """(N, D) descriptors of the affine regions and (N, D) of the square ones -> (N, 2D) ``two_regions`` rows,
    each half scaled by 1/sqrt(2): unit-length halves give unit-length rows."""
    return np.concatenate([affine, square], axis=1) * np.float32(np.sqrt(0.5))


class MRDescExtractor:
    """Describe OpenCV keypoints with the multi-resolution descriptor network (Mitra et al.).

    A drop-in for ``cv2.SIFT_create().compute``: ``compute(image, keypoints)`` returns the keypoints
    it was given, unchanged and in order (with ``refine_geometry``, the same points with refined angles and
    sizes), and an (N, 128) float32 matrix (256 wide with ``two_regions``) whose row i describes keypoint i,
    to be matched with ``cv2.NORM_L2`` (``cv2.BFMatcher``, FLANN).

    Each keypoint's support region is a square of side ``support * kp.size`` pixels centred on
    ``kp.pt`` and turned by ``kp.angle``, first stretched to the region's affine shape when
    ``max_anisotropy`` > 1 (the model's own setting by default; see :mod:`cvmrdesc.patches`); parts
    outside the image are mirrored (``BORDER_REFLECT_101``). A region that shows none of the image
    (:meth:`cvmrdesc.patches.PatchSampler.describable`) gets a zero row, as SIFT gives.

    Args:
        model_path: ONNX model; the one shipped with the package for ``precision`` when None.
        support: support-region side in units of ``kp.size``; the value the model was trained with
            (stored in its metadata) when None.
        oriented: rectify patches by ``kp.angle``; False describes upright patches.
        fixed_size: when set, every support region is ``fixed_size`` pixels wide whatever
            ``kp.size`` is (with ``oriented=False``: the paper's "unnormalized patches"); the affine
            shape is then measured at that size too.
        batch_size: patches per inference call; bounds memory for any number of keypoints. None:
            :data:`cvmrdesc.runtime.CPU_BATCH_SIZE` (8) on the CPU, measured fastest there
            (benchmarks/bench_compute.py --sweep), :data:`cvmrdesc.runtime.DEVICE_BATCH_SIZE` (32, not
            measured) under another onnxruntime provider.
        num_threads: cores :meth:`compute` runs on; 0 = all (more than there are is clamped to them,
            with a warning). compute() samples and describes that many chunks of keypoints at once,
            each on one onnxruntime thread (OpenVINO: one stream each): onnxruntime's own threads
            scale 1.4x on 2 cores and patch sampling is serial, so this measured 1.2x faster than one
            session on 2 threads at 2,000 keypoints and more (OpenVINO 1.1-1.3x), with the same descriptors.
            The threads are started once and live as long as the extractor; calls from several threads at
            once share them. On a tracker's frames of 190 keypoints 2 workers measured 1.24x (fast) and
            1.44x (standard) the rate of 1 (docs/RESULTS.md, Speed).
        providers: onnxruntime execution providers; CUDA when available, else CPU, when None.
        detector: Feature2D used by :meth:`detect` and :meth:`detectAndCompute`; ``cv2.SIFT_create()``
            when None.
        precision: which shipped model to run when ``model_path`` is None: ``"fp32"``, ``"fp16"``,
            ``"int8"`` or ``"auto"`` (fp16 under CUDA; on the CPU the faster of fp32 and int8, timed
            once per process, fp32 on x86 CPUs without VNNI; see
            :func:`cvmrdesc.runtime.fastest_cpu_precision`). int8 on such CPUs runs unfused, slower than
            fp32, with a :class:`cvmrdesc.runtime.UnfusedInt8Warning` (a RuntimeWarning; their fused int8 kernels
            saturate: docs/MODEL.md, Precisions).
        max_anisotropy: affine shape normalisation of the support regions (see
            :class:`cvmrdesc.patches.PatchSampler`; 1 = square regions); the model's (its metadata) when None.
        backend: ``"onnxruntime"``, or ``"openvino"`` (extra ``cvmrdesc[openvino]``; the same model file;
            with ``precision="auto"`` bfloat16 on CPUs with AMX, see :class:`cvmrdesc.runtime.OpenVINOSession`).
        variant: which shipped network (leave it out with ``model_path``): ``"standard"`` (the most correct
            matches) or ``"fast"`` (a quarter of the multiply-adds, distilled from 0.5.0; docs/MODEL.md).
        shape_iterations: Baumberg iterations of the affine shape estimate (1 to 10; no effect with
            ``max_anisotropy`` 1); the model's (its metadata) when None: 1 for both shipped networks, chosen on
            validation (0.5.0's and the fast network's training patches had 3, 0.5.2's to 0.5.6's 1; docs/MODEL.md,
            "0.5.1" and "Shape iterations").
        refine_geometry: correct each keypoint's angle and size with the learned geometry refiner
            (:class:`cvmrdesc.refiner.GeometryRefiner`) before describing it; compute() then returns the
            refined keypoints. More correct matches across wide baselines (docs/MODEL.md, "Geometry
            refiner"), for a second, smaller network per keypoint. Needs ``oriented`` and no ``fixed_size``.
        refiner_path: the refiner's ONNX file with ``refine_geometry``; the shipped one when None.
        two_regions: describe each keypoint's affine region and its square region (the same keypoint without
            the shape normalisation), side by side: (N, 256) rows, each half scaled by 1/sqrt(2) (so the
            shipped models' unit-length descriptors make unit-length rows), matched with ``cv2.NORM_L2`` as
            usual (the distance is the root of the halved sum of the two squared distances). Each patch is cut
            and described twice, the affine shapes (and the refiner) once: 1.9-2.0x compute()'s time
            (measured). On sceaux-castle's validation pairs the FPR95 of 0.5.6 falls from 3.17% to 2.89%
            (docs/MODEL.md, "0.5.6" and "Two regions a keypoint"). Needs affine regions (``max_anisotropy`` > 1); a row
            is zero where the square region shows none of the image.

    Raises:
        TypeError, ValueError: an option of the wrong type or out of range (the message names it);
            see :class:`cvmrdesc.runtime.DescriptorSession` for the model file's own errors.
    """

    def __init__(
        self,
        model_path: str | Path | None = None,
        support: float | None = None,
        oriented: bool = True,
        fixed_size: float | None = None,
        batch_size: int | None = None,
        num_threads: int = 0,
        providers: list[str] | None = None,
        detector: cv2.Feature2D | None = None,
        precision: str = "auto",
        max_anisotropy: float | None = None,
        backend: str = "onnxruntime",
        variant: str = "standard",
        shape_iterations: int | None = None,
        refine_geometry: bool = False,
        refiner_path: str | Path | None = None,
        two_regions: bool = False,
    ):
        if batch_size is not None:
            batch_size = check_integer("batch_size", batch_size, minimum=1)
        check_flag("oriented", oriented)
        check_flag("two_regions", two_regions)
        if fixed_size is not None:
            fixed_size = check_real("fixed_size", fixed_size, "> 0 pixels", lambda v: v > 0)
        if support is not None:
            support = check_real("support", support, "> 0", lambda v: v > 0)
        if max_anisotropy is not None:
            max_anisotropy = check_real("max_anisotropy", max_anisotropy, ">= 1", lambda v: v >= 1)
        if shape_iterations is not None:
            shape_iterations = check_shape_iterations(shape_iterations)
        if detector is not None and not callable(getattr(detector, "detect", None)):
            raise TypeError(f"detector must be a cv2.Feature2D such as cv2.SIFT_create(), got {detector!r}")
        self.workers = check_threads(num_threads) or available_cores()
        self.batch_size = batch_size or CPU_BATCH_SIZE
        self._session = open_session(
            backend,
            model_path,
            providers,
            self.workers,
            precision,
            self.batch_size,  # OpenVINO's static batch; onnxruntime's is dynamic
            workers=self.workers,
            variant=variant,
        )
        if backend == "onnxruntime" and self._session.providers[0] != "CPUExecutionProvider":
            self.workers = 1  # one GPU session fed from several threads is untested: keep one caller
            self.batch_size = batch_size or DEVICE_BATCH_SIZE
        info = self._session.info
        self.support = support if support is not None else info.support
        self.max_anisotropy = max_anisotropy if max_anisotropy is not None else info.max_anisotropy
        self.shape_iterations = shape_iterations if shape_iterations is not None else info.shape_iterations
        self.oriented = bool(oriented)
        self.fixed_size = fixed_size
        self.patch_size = info.patch_size
        self.detector = detector if detector is not None else cv2.SIFT_create()
        self.refiner = self._geometry_refiner(refine_geometry, refiner_path)
        self.two_regions = bool(two_regions)
        if self.two_regions and self.max_anisotropy == 1:
            raise ValueError("two_regions adds the square region to the affine one: it needs max_anisotropy > 1")
        self._pool: tuple[ThreadPoolExecutor, int] | None = None  # and the process it was started in

    def _geometry_refiner(self, refine_geometry: bool, refiner_path: str | Path | None) -> GeometryRefiner | None:
        """The refiner asked for, checked against this extractor's patches; None without ``refine_geometry``."""
        if not check_flag("refine_geometry", refine_geometry):
            if refiner_path is not None:
                raise ValueError("refiner_path is used with refine_geometry=True only")
            return None
        if not self.oriented or self.fixed_size is not None:
            raise ValueError("refine_geometry corrects kp.angle and kp.size: it needs oriented=True and no fixed_size")
        refiner = GeometryRefiner(refiner_path)
        # it reads the descriptor's shapes (they are estimated once), so they must be the ones it was trained on
        for name in ("max_anisotropy", "shape_iterations"):
            if getattr(refiner, name) != getattr(self, name):
                raise ValueError(
                    f"refine_geometry: the refiner {refiner.path.name} reads affine shapes of {name} "
                    f"{getattr(refiner, name)}, this extractor's {name} is {getattr(self, name)}"
                )
        return refiner

    @classmethod
    def create(cls, **kwargs) -> MRDescExtractor:
        """OpenCV-style factory; takes the constructor's keyword arguments."""
        return cls(**kwargs)

    @property
    def model_info(self):
        """:class:`cvmrdesc.runtime.ModelInfo` of the loaded model (version, support, metadata)."""
        return self._session.info

    @property
    def session(self) -> DescriptorSession:
        """The onnxruntime session: ``session.run(patches)`` is the inference stage of :meth:`compute`,
        on one thread when :attr:`workers` > 1 (compute() calls it from that many threads at once)."""
        return self._session

    @property
    def providers(self) -> list[str]:
        """The onnxruntime execution providers in use."""
        return self._session.providers

    def descriptorSize(self) -> int:
        return self._session.info.descriptor_size * (2 if self.two_regions else 1)

    def descriptorType(self) -> int:
        return cv2.CV_32F

    def defaultNorm(self) -> int:
        return cv2.NORM_L2

    def getDefaultName(self) -> str:
        return "Feature2D.MRDesc"

    def empty(self) -> bool:
        return False

    def detect(self, image: np.ndarray, mask: np.ndarray | None = None) -> tuple[cv2.KeyPoint, ...]:
        """Keypoints of the configured detector (SIFT by default) on ``image``.

        uint8 images go to the detector as they are; uint16 and float32 images are first scaled to
        8 bits by their peak value, as :func:`cvmrdesc.patches.to_gray_float` scales them for
        :meth:`compute`, so any intensity scale finds the keypoints of the 8-bit rendering.
        """
        return tuple(self.detector.detect(self._detector_image(image), mask))

    def compute(
        self, image: np.ndarray, keypoints: Sequence[cv2.KeyPoint], descriptors: np.ndarray | None = None
    ) -> tuple[tuple[cv2.KeyPoint, ...], np.ndarray]:
        """Describe ``keypoints`` on ``image``.

        Args:
            image: (H, W), (H, W, 1), (H, W, 3) BGR or (H, W, 4) BGRA; uint8, uint16 or float32 (any
                intensity scale, see :func:`cvmrdesc.patches.to_gray_float`).
            keypoints: sequence of ``cv2.KeyPoint`` (pt and size in pixels, angle in degrees, -1 = none).
            descriptors: optional output buffer, used when it is a C-contiguous float32 (N, D) array
                (D = :meth:`descriptorSize`: 128, or 256 with ``two_regions``).

        Returns:
            ``(keypoints, descriptors)``: the same keypoints as a tuple (with ``refine_geometry``, new ones at
            the same points with the refined size and angle, where the region shows the image), and (N, D)
            float32 C-contiguous descriptors, row i for keypoint i ((0, D) for no keypoints, as SIFT returns).

        Raises:
            TypeError: ``image`` is not a numpy array of a supported dtype, or an item is not a cv2.KeyPoint.
            ValueError: empty image, wrong shape or channel count, non-finite values, size <= 0.
        """
        keypoints, out, _, _ = self._describe(image, keypoints, descriptors)
        return keypoints, out

    def compute_hypotheses(
        self, image: np.ndarray, keypoints: Sequence[cv2.KeyPoint], tilts: int = TILT_DIRECTIONS, tilt: float = TILT
    ) -> tuple[tuple[cv2.KeyPoint, ...], np.ndarray]:
        """Describe each keypoint at several geometries: its own angle and size, the refined ones, and the
        refined ones with the region tilted ``tilts`` ways.

        For two-view matching where the most correct matches matter more than time: match the pairs with
        :func:`cvmrdesc.matching.mutual_nearest`, which takes the least of the distances between two
        keypoints' hypotheses. On the validation photos (0.5.6, refiner 1.1; docs/MODEL.md, "0.5.6" and "Tilt
        hypotheses") the defaults gave a matching score of 0.5786, against 0.5712 without tilts, 0.5665 for
        :meth:`compute` with the refiner and 0.5582 without, for 2 + ``tilts`` descriptions a keypoint and
        (2 + ``tilts``) squared distances a pair, and 4 KiB of descriptors a keypoint at the defaults.
        ``cv2.BFMatcher`` cannot match them so.

        Args:
            image, keypoints: as :meth:`compute`.
            tilts: how many tilted hypotheses: the refined region stretched by ``tilt`` along that many
                directions spread over 180 degrees in its affine-normalised frame
                (:func:`cvmrdesc.patches.tilt_stretches`), as ASIFT simulates views of a tilted plane; 0 for
                the two geometries alone.
            tilt: the stretches' axis ratio (> 1; 2 is a plane seen 60 degrees off its normal).

        Returns:
            ``(keypoints, descriptors)``: the keypoints :meth:`compute` returns (the refined ones), and
            (N, 2 + tilts, 128) float32 descriptors: ``[:, 0]`` at the given keypoints' geometry, ``[:, 1]``
            at the refined one, ``[:, 2:]`` tilted. Where the refined region shows none of the image (a region
            that shrank), it and its tilts repeat the given geometry's descriptor (all zero where that shows
            none either).

        Raises:
            TypeError: ``tilts`` is not a whole number, or ``tilt`` not a real one; or as :meth:`compute`.
            ValueError: the extractor was made without ``refine_geometry``, or ``tilts`` with
                ``max_anisotropy`` 1 (square regions have no affine frame to tilt), or ``tilts`` or ``tilt``
                out of range; or as :meth:`compute`.
        """
        if self.two_regions:
            raise ValueError("compute_hypotheses describes affine regions only: make the extractor without two_regions")
        if self.refiner is None:
            raise ValueError("compute_hypotheses needs refine_geometry=True: its second geometry is the refined one")
        tilts = check_integer("tilts", tilts, minimum=0)
        tilt = check_real("tilt", tilt, "> 1", lambda v: v > 1)
        if tilts and self.max_anisotropy == 1:
            raise ValueError("tilts need affine regions: this extractor's max_anisotropy is 1 (square regions)")
        stretches = tilt_stretches(tilt, tilts)
        refined_keypoints, refined, own, tilted = self._describe(image, keypoints, None, True, stretches)
        # a region that shrank to show nothing at the refined size (its tilts were not cut); one that shows
        # nothing at the given geometry is not refined, so it is zero at all of them
        lost = ~refined.any(axis=1)
        refined[lost] = own[lost]
        tilted[lost] = own[lost][:, None]
        return refined_keypoints, np.concatenate([own[:, None], refined[:, None], tilted], axis=1)

    def _describe(
        self,
        image: np.ndarray,
        keypoints: Sequence[cv2.KeyPoint],
        descriptors: np.ndarray | None,
        keep_given: bool = False,
        stretches: np.ndarray | None = None,
    ) -> tuple[tuple[cv2.KeyPoint, ...], np.ndarray, np.ndarray | None, np.ndarray | None]:
        """:meth:`compute`, the refiner (where this extractor has one) correcting the geometry first; with
        ``keep_given`` also the (N, 128) descriptors at the given geometry, and with ``stretches`` ((T, 2, 2))
        the (N, T, 128) ones at the final geometry with each region stretched by each, from the same pass (the
        same grey image, pyramid and affine shapes), else None."""
        gray = to_gray_float(image)
        if keypoints is None:
            raise TypeError("keypoints must be a sequence of cv2.KeyPoint, got None")
        keypoints = tuple(keypoints)
        geometry = keypoint_geometry(keypoints)
        if self.fixed_size is not None:
            geometry[:, 2] = self.fixed_size / self.support
        n, dim = len(keypoints), self.descriptorSize()
        out = descriptors
        if not (
            isinstance(out, np.ndarray) and out.shape == (n, dim) and out.dtype == np.float32 and out.flags.c_contiguous
        ):
            out = np.empty((n, dim), np.float32)
        sampler = self.patch_sampler(gray)
        refiner = self.refiner
        refiner_sampler = refiner.sampler(gray) if refiner is not None else None
        cap = 1.0 if self.two_regions else None  # a pair of regions shows the image where its square one does
        shown = sampler.describable(geometry, cap)
        out[~shown] = 0.0  # regions that show none of the image: SIFT's zero rows, 1 from every unit-length one
        rows = np.flatnonzero(shown)
        # chunks of near-equal sizes, up to CHUNK_KEYPOINTS, at least one per worker where there are enough
        # keypoints: whole batches left a tracker's frames of 257 to 384 keypoints one chunk of 160 against 118
        count = max(-(-len(rows) // CHUNK_KEYPOINTS), min(self.workers, -(-len(rows) // self.batch_size)))
        chunks = np.array_split(rows, count) if len(rows) else []
        sampled = self.batch_size * max(1, SAMPLED_KEYPOINTS // self.batch_size)
        given = np.zeros((n, dim), np.float32) if keep_given else None
        tilted = np.zeros((n, len(stretches), dim), np.float32) if stretches is not None else None

        def describe_rows(into: np.ndarray, chunk: np.ndarray, shapes: np.ndarray) -> None:
            for start in range(0, len(chunk), sampled):
                part = slice(start, start + sampled)
                into[chunk[part]] = self._describe_regions(sampler, geometry[chunk[part]], shapes[part])

        def describe(chunk: np.ndarray) -> None:
            shapes = sampler.affine_shapes(geometry[chunk])  # each row on its own: any chunking gives the same
            if given is not None:
                describe_rows(given, chunk, shapes)  # before the refiner changes geometry[chunk]
            if refiner_sampler is not None:
                # the shapes are kept: estimating them again at the refined sizes doubles their cost, for 0.0013
                # of validation matching score (docs/MODEL.md, "Geometry refiner")
                geometry[chunk] = refiner.refine(refiner_sampler, geometry[chunk], shapes)
                shown[chunk] = kept = sampler.describable(geometry[chunk], cap)  # a shrunk region may show nothing
                out[chunk[~kept]] = 0.0
                chunk, shapes = chunk[kept], shapes[kept]
            describe_rows(out, chunk, shapes)
            if tilted is not None:  # a stretched region has the same centre, so it shows the image where this one does
                for index, stretch in enumerate(stretches):
                    describe_rows(tilted[:, index], chunk, shapes @ stretch)

        if self.workers == 1 or len(chunks) < 2:
            for chunk in chunks:
                describe(chunk)
        else:  # OpenCV and onnxruntime release the GIL: the chunks run on all the cores
            self._run_chunks(describe, chunks)
        if refiner is not None:
            keypoints = tuple(
                cv2.KeyPoint(k.pt[0], k.pt[1], g[2], g[3], k.response, k.octave, k.class_id) if ok else k
                for k, g, ok in zip(keypoints, geometry, shown)
            )
        return keypoints, out, given, tilted

    def _describe_regions(self, sampler: PatchSampler, geometry: np.ndarray, shapes: np.ndarray) -> np.ndarray:
        """(N, D) descriptors of the regions of ``geometry`` (N, 4) and affine ``shapes`` (N, 2, 2); with
        :attr:`two_regions` the square regions' beside them (identity shapes; :func:`side_by_side`)."""
        described = self._session.run_batched(sampler(geometry, shapes), self.batch_size)
        if not self.two_regions:
            return described
        square = sampler(geometry, np.broadcast_to(np.eye(2), shapes.shape))
        return side_by_side(described, self._session.run_batched(square, self.batch_size))

    def _run_chunks(self, describe: Callable[[np.ndarray], None], chunks: list[np.ndarray]) -> None:
        """``describe`` every chunk on the thread pool. After a chunk's error (or an interrupt of the wait) the
        chunks not started are dropped, and the error is raised once the running ones have ended: nothing
        writes into the caller's arrays after compute() returns or raises."""
        failed = threading.Event()  # set by the failing worker itself, before it can take another chunk

        def guarded(chunk: np.ndarray) -> None:
            if failed.is_set():
                return
            try:
                describe(chunk)
            except BaseException:
                failed.set()
                raise

        pool = self._thread_pool()
        futures = [pool.submit(guarded, chunk) for chunk in chunks]
        try:
            wait(futures, return_when=FIRST_EXCEPTION)
        finally:
            failed.set()  # an interrupted caller drops the rest too
            wait(futures)
        for future in futures:
            if future.exception() is not None:
                raise future.exception()

    def _thread_pool(self) -> ThreadPoolExecutor:
        """The threads compute() runs its chunks on, started once: new threads for every call cost a
        tracker's 190-keypoint frames about 2 ms of 15 (docs/RESULTS.md, Speed). A forked process gets its
        own, since a fork copies no threads. No lock: two calls that race here each get a working pool."""
        if self._pool is None or self._pool[1] != os.getpid():
            self._pool = (ThreadPoolExecutor(self.workers, thread_name_prefix="MRDescExtractor"), os.getpid())
        return self._pool[0]

    def patch_sampler(self, gray: np.ndarray) -> PatchSampler:
        """The sampler :meth:`compute` cuts support regions with, on an (H, W) float32 grey image."""
        return PatchSampler(
            gray, self.support, self.oriented, self.patch_size, self.max_anisotropy, self.shape_iterations
        )

    def detectAndCompute(
        self,
        image: np.ndarray,
        mask: np.ndarray | None = None,
        descriptors: np.ndarray | None = None,
        useProvidedKeypoints: bool = False,
        keypoints: Sequence[cv2.KeyPoint] | None = None,
    ) -> tuple[tuple[cv2.KeyPoint, ...], np.ndarray]:
        """Detect keypoints (or take ``keypoints`` when ``useProvidedKeypoints``) and describe them."""
        if not useProvidedKeypoints:
            keypoints = self.detect(image, mask)
        return self.compute(image, keypoints, descriptors)

    @staticmethod
    def _detector_image(image: np.ndarray) -> np.ndarray:
        """OpenCV detectors want 8-bit images: other depths go through the grey path of :meth:`compute`
        (scaled by their peak), so a float image in [0, 255] or 12-bit data in uint16 is detected as
        its 8-bit rendering would be."""
        if isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.size:
            return image
        return (to_gray_float(image) * 255.0 + 0.5).clip(0, 255).astype(np.uint8)

    def __repr__(self) -> str:
        return (
            f"MRDescExtractor(model={self._session.path.name!r}, version={self.model_info.version!r}, "
            f"support={self.support}, oriented={self.oriented}, two_regions={self.two_regions}, "
            f"providers={self.providers})"
        )
