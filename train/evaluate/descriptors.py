"""Descriptor registries for evaluation, by name: keypoint describers ``describe(image, keypoints) -> (N, D)``,
or (N, K, D) with K geometry hypotheses a keypoint (``mrdesc-hypotheses``, ``mrdesc-tilted``; matched by the
least distance) (:func:`make`, homography and reconstruction evaluation) and patch describers
``describe(patches) -> (N, D)`` (:func:`make_patches`, patch-pair evaluation).

Adding a descriptor is one factory decorated with :func:`register` (and :func:`register_patches`); each
factory takes the options it needs from ``model_path``, ``refiner_path``, ``support``, ``max_anisotropy``,
``shape_iterations``, ``weights_dir`` and ignores the others. torch and onnxruntime are imported by the
factories that need them, so that the registry itself loads without the ``train`` extra.
"""

from __future__ import annotations

import argparse
import contextlib
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from train.features import rootsift as root_of

if TYPE_CHECKING:
    from cvmrdesc import MRDescExtractor

# grey uint8 (H, W) image and N keypoints -> (N, D) or (N, K, D) descriptors, row i for keypoint i
Describe = Callable[[np.ndarray, Sequence[cv2.KeyPoint]], np.ndarray]
# (N, S, S) uint8 patches, each one whole support region -> (N, D) float32 descriptors
DescribePatches = Callable[[np.ndarray], np.ndarray]

REGISTRY: dict[str, Callable[..., Describe]] = {}
PATCH_REGISTRY: dict[str, Callable[..., DescribePatches]] = {}
NORMS: dict[str, int] = {"teblid": cv2.NORM_HAMMING}  # descriptors matched with another norm than L2
WEIGHTS = {"tfeat": "tfeat-liberty.params", "hardtfeat": "hardtfeat.pth"}  # file names in --weights-dir
# set in the first session, no measurement recorded; on sceaux's square patches 9 gives both TFeat networks a
# lower FPR95 (docs/MODEL.md, Quality), and graf, test data, cannot choose it: left as it was
TFEAT_SUPPORT = 12.0
# OpenCV's window scale for SIFT keypoints in VGG's and TEBLID's documentation (VGG's default 6.25 is KAZE's, SURF's)
SIFT_WINDOW = 6.75


def norm_of(name: str) -> int:
    """The OpenCV norm to match descriptor ``name`` with."""
    return NORMS.get(name, cv2.NORM_L2)


def register(name: str, registry: dict = REGISTRY) -> Callable:
    """Decorator: the factory becomes ``make(name, ...)``'s (or ``registry``'s)."""

    def wrap(factory: Callable) -> Callable:
        registry[name] = factory
        return factory

    return wrap


def register_patches(name: str) -> Callable:
    """Decorator: the factory becomes ``make_patches(name, ...)``'s."""
    return register(name, PATCH_REGISTRY)


def make(name: str, **options) -> Describe:
    """The keypoint describer registered as ``name``; options go to its factory.

    Raises:
        KeyError: unknown name. FileNotFoundError: its weights are missing. ValueError: unloadable weights.
    """
    if name not in REGISTRY:
        raise KeyError(f"unknown descriptor {name!r}; known: {sorted(REGISTRY)}")
    return REGISTRY[name](**options)


def make_available(names: Sequence[str], **options) -> dict[str, Describe]:
    """The keypoint describers of ``names`` that can be made; one whose weights are missing is skipped
    with a line saying why.

    Raises:
        ValueError: a weights file is corrupt or unsafe, or a model does not load (names the descriptor).
    """
    found = {}
    for name in names:
        try:
            found[name] = make(name, **options)
        except FileNotFoundError as error:
            print(f"{name}: skipped ({error})")
        except ValueError as error:
            raise ValueError(f"{name}: {error}") from None
    return found


def make_patches(name: str, **options) -> DescribePatches:
    """The patch describer registered as ``name``; options go to its factory (errors as :func:`make`)."""
    if name not in PATCH_REGISTRY:
        raise KeyError(f"unknown patch descriptor {name!r}; known: {sorted(PATCH_REGISTRY)}")
    return PATCH_REGISTRY[name](**options)


def weights_path(weights_dir: str | None, name: str) -> str:
    """``weights_dir/WEIGHTS[name]``, or a FileNotFoundError naming what is missing."""
    file = WEIGHTS[name]
    if not weights_dir or not (Path(weights_dir) / file).is_file():
        raise FileNotFoundError(f"{file} not found in --weights-dir {weights_dir!r}")
    return str(Path(weights_dir) / file)


def _compute(feature: cv2.Feature2D) -> Describe:
    def describe(image: np.ndarray, keypoints) -> np.ndarray:
        kept, desc = feature.compute(image, keypoints)
        if len(kept) != len(keypoints):
            raise RuntimeError(f"{feature.getDefaultName()} dropped keypoints ({len(kept)} of {len(keypoints)})")
        return desc

    return describe


PATCH_OPTIONS = ("support", "max_anisotropy", "shape_iterations")  # MRDesc's, None: the model's


def _patch_options(options: dict) -> dict:
    return {key: options.get(key) for key in PATCH_OPTIONS}


def describer_options(args: argparse.Namespace) -> dict:
    """The keypoint describers' options from a command's ``--model``, ``--refiner`` and :data:`PATCH_OPTIONS`
    (``--weights-dir`` aside).

    Raises:
        ValueError: ``--model`` or ``--refiner`` is not a file (a missing one would otherwise skip its describer,
            as missing ``--weights-dir`` weights do), or ``--refiner`` without a describer of :data:`REFINING`.
    """
    for option, path in (("--model", args.model), ("--refiner", args.refiner)):
        if path is not None and not Path(path).is_file():
            raise ValueError(f"{option} {path}: {'not a file' if Path(path).exists() else 'no such file'}")
    if args.refiner is not None and not set(REFINING) & set(args.descriptors):
        raise ValueError(f"--refiner is run by {', '.join(REFINING)} only: add one to --descriptors")
    patches = {key: getattr(args, key) for key in PATCH_OPTIONS}
    return {"model_path": args.model, "refiner_path": args.refiner, **patches}


REFINING = ("mrdesc-refined", "mrdesc-hypotheses", "mrdesc-tilted")  # the describers that run the geometry refiner


def _extractor(
    precision: str,
    model_path: str | None,
    variant: str,
    options: dict,
    refine_geometry: bool = False,
    refiner_path: str | None = None,
    two_regions: bool = False,
) -> MRDescExtractor:
    """An MRDesc extractor at a fixed ``precision``, whatever the providers, so figures do not depend on the
    machine (int8 unfused where its fused kernels saturate), with the :data:`PATCH_OPTIONS` of ``options``."""
    from cvmrdesc import MRDescExtractor

    with _unfused_int8_quietly():
        return MRDescExtractor.create(
            model_path=model_path,
            precision=precision,
            variant=variant,
            refine_geometry=refine_geometry,
            refiner_path=refiner_path,
            two_regions=two_regions,
            **_patch_options(options),
        )


@register("mrdesc")
def mrdesc(model_path: str | None = None, variant: str = "standard", **options) -> Describe:
    return _compute(_extractor("fp32", model_path, variant, options))


@register("mrdesc-two-regions")
def mrdesc_two_regions(model_path: str | None = None, **options) -> Describe:
    """``mrdesc`` with ``two_regions=True``: each keypoint's affine and square regions, (N, 256)."""
    return _compute(_extractor("fp32", model_path, "standard", options, two_regions=True))


@register("mrdesc-refined")
def mrdesc_refined(model_path: str | None = None, refiner_path: str | None = None, **options) -> Describe:
    """``mrdesc`` with the geometry refiner (``--refiner``, the shipped one by default) correcting each
    keypoint's angle and size first (the matching reads only the points, which the refiner keeps)."""
    return _compute(
        _extractor("fp32", model_path, "standard", options, refine_geometry=True, refiner_path=refiner_path)
    )


def _hypotheses(model_path: str | None, refiner_path: str | None, options: dict, **tilts: int) -> Describe:
    """(N, 2 + tilts, 128) descriptors of :meth:`cvmrdesc.MRDescExtractor.compute_hypotheses` (the refiner:
    ``--refiner``, the shipped one by default; ``tilts``: its own default when not given), matched by the
    least of their distances."""
    extractor = _extractor("fp32", model_path, "standard", options, refine_geometry=True, refiner_path=refiner_path)

    def describe(image: np.ndarray, keypoints) -> np.ndarray:
        return extractor.compute_hypotheses(image, keypoints, **tilts)[1]

    return describe


@register("mrdesc-hypotheses")
def mrdesc_hypotheses(model_path: str | None = None, refiner_path: str | None = None, **options) -> Describe:
    """``mrdesc`` at two geometries a keypoint, its own and the refined one: (N, 2, 128)."""
    return _hypotheses(model_path, refiner_path, options, tilts=0)


@register("mrdesc-tilted")
def mrdesc_tilted(model_path: str | None = None, refiner_path: str | None = None, **options) -> Describe:
    """``mrdesc-hypotheses`` and the refined region tilted as compute_hypotheses does by default:
    (N, 2 + tilts, 128)."""
    return _hypotheses(model_path, refiner_path, options)


@register("mrdesc-fast")
def mrdesc_fast(model_path: str | None = None, **options) -> Describe:
    """The shipped fast network (``variant="fast"``), fp32 like ``mrdesc``; ``--model`` goes to ``mrdesc``."""
    return mrdesc(**options, variant="fast")


@contextlib.contextmanager
def _unfused_int8_quietly() -> Iterator[None]:
    """Silences the runtime's warning that int8 runs unfused on this CPU: slower, but its figures are the
    unsaturated ones (those of a VNNI CPU for 0.5.0's int8), which is what an evaluation wants."""
    from cvmrdesc.runtime import UnfusedInt8Warning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnfusedInt8Warning)
        yield


@register("mrdesc-int8")
def mrdesc_int8(model_path: str | None = None, variant: str = "standard", **options) -> Describe:
    """The statically quantized sibling (``precision="int8"``): the shipped one, or the ``model_path`` model.
    Where the CPU's fused int8 kernels saturate it runs unfused (:func:`cvmrdesc.runtime.unfused_int8`)."""
    return _compute(_extractor("int8", model_path, variant, options))


@register("mrdesc-fast-int8")
def mrdesc_fast_int8(model_path: str | None = None, **options) -> Describe:
    """The fast network's int8 file, as ``mrdesc-int8``; ``--model`` goes to ``mrdesc-int8``."""
    return mrdesc_int8(**options, variant="fast")


@register("mrdesc-openvino")
def mrdesc_openvino(**options) -> Describe:
    """The shipped fp32 model on OpenVINO at its own arithmetic (bfloat16 on CPUs with AMX)."""
    from cvmrdesc import MRDescExtractor

    return _compute(MRDescExtractor.create(backend="openvino", **_patch_options(options)))


@register("sift")
def sift(**_) -> Describe:
    return _compute(cv2.SIFT_create())


@register("rootsift")
def rootsift(**_) -> Describe:
    """Arandjelovic and Zisserman's RootSIFT (:func:`train.features.rootsift`)."""
    compute = _compute(cv2.SIFT_create())
    return lambda image, keypoints: root_of(compute(image, keypoints))


def _tfeat(name: str, weights_dir: str | None):
    from train.evaluate.tfeat import TFeat

    return TFeat.load(weights_path(weights_dir, name))


def _tfeat_describer(name: str, weights_dir: str | None, regions_of: dict | None = None) -> Describe:
    """TFeat's or HardTFeat's network on 32x32 patches of side 12 x kp.size: square regions, or with
    ``regions_of`` (the ``mrdesc`` describer's options) the affine-normalised regions that MRDesc reads in
    this run (its model's cap and shape iterations, or the run's own)."""
    from train.describe import TorchDescriber
    from train.evaluate.tfeat import PATCH_SIZE

    regions = {}
    if regions_of is not None:
        mrdesc = _extractor("fp32", regions_of.get("model_path"), "standard", regions_of)
        regions = {"max_anisotropy": mrdesc.max_anisotropy, "shape_iterations": mrdesc.shape_iterations}
    return TorchDescriber(_tfeat(name, weights_dir), TFEAT_SUPPORT, patch_size=PATCH_SIZE, **regions)


@register("tfeat")
def tfeat(weights_dir: str | None = None, **_) -> Describe:
    """TFeat trained on Liberty, 32x32 patches of side 12 x kp.size."""
    return _tfeat_describer("tfeat", weights_dir)


@register("hardtfeat")
def hardtfeat(weights_dir: str | None = None, **_) -> Describe:
    """HardTFeat (ducha-aiki/affnet), 32x32 patches of side 12 x kp.size."""
    return _tfeat_describer("hardtfeat", weights_dir)


@register("tfeat-affine")
def tfeat_affine(weights_dir: str | None = None, **options) -> Describe:
    """TFeat on the affine-normalised regions MRDesc reads: a baseline given MRDesc's own region geometry."""
    return _tfeat_describer("tfeat", weights_dir, options)


@register("hardtfeat-affine")
def hardtfeat_affine(weights_dir: str | None = None, **options) -> Describe:
    """HardTFeat on the affine-normalised regions MRDesc reads."""
    return _tfeat_describer("hardtfeat", weights_dir, options)


def vgg_for_sift() -> cv2.Feature2D:
    """OpenCV's VGG-120 with the window its documentation gives for SIFT keypoints."""
    return cv2.xfeatures2d.VGG_create(scale_factor=SIFT_WINDOW)


@register("vgg")
def vgg(**_) -> Describe:
    """OpenCV's VGG-120 (:func:`vgg_for_sift`)."""
    return _compute(vgg_for_sift())


@register("teblid")
def teblid(**_) -> Describe:
    """TEBLID (Suarez et al. 2021), 256-bit binary, matched with the Hamming norm; window for SIFT keypoints."""
    return _compute(cv2.xfeatures2d.TEBLID_create(SIFT_WINDOW))


def _resized(patches: np.ndarray, size: int, interpolation: int) -> np.ndarray:
    """(N, S, S) uint8 -> (N, size, size) float32 in [0, 1]."""
    small = np.stack([cv2.resize(p, (size, size), interpolation=interpolation) for p in patches])
    return small.astype(np.float32) / 255


def _session_patches(precision: str, model_path: str | None, variant: str = "standard") -> DescribePatches:
    from cvmrdesc.runtime import DescriptorSession

    with _unfused_int8_quietly():
        session = DescriptorSession(model_path, precision=precision, variant=variant)
    return lambda patches: session.run_batched(_resized(patches, session.info.patch_size, cv2.INTER_LINEAR), 256)


@register_patches("mrdesc")
def mrdesc_patches(model_path: str | None = None, **_) -> DescribePatches:
    """The fp32 model on patches resampled to its 96 x 96 input."""
    return _session_patches("fp32", model_path)


@register_patches("mrdesc-fast")
def mrdesc_fast_patches(**_) -> DescribePatches:
    """The shipped fast network, fp32, on patches resampled to its 96 x 96 input."""
    return _session_patches("fp32", None, "fast")


@register_patches("mrdesc-int8")
def mrdesc_int8_patches(model_path: str | None = None, **_) -> DescribePatches:
    """The int8 sibling of the (shipped or ``model_path``) model on patches resampled to 96 x 96."""
    return _session_patches("int8", model_path)


@register_patches("mrdesc-fast-int8")
def mrdesc_fast_int8_patches(**_) -> DescribePatches:
    """The shipped fast network's int8 file on patches resampled to 96 x 96."""
    return _session_patches("int8", None, "fast")


def _tfeat_patches(name: str, weights_dir: str | None) -> DescribePatches:
    from train.describe import describe_patches
    from train.evaluate.tfeat import PATCH_SIZE

    model = _tfeat(name, weights_dir)
    return lambda patches: describe_patches(model, _resized(patches, PATCH_SIZE, cv2.INTER_AREA))


@register_patches("tfeat")
def tfeat_patches(weights_dir: str | None = None, **_) -> DescribePatches:
    """TFeat on patches shrunk to 32 x 32."""
    return _tfeat_patches("tfeat", weights_dir)


@register_patches("hardtfeat")
def hardtfeat_patches(weights_dir: str | None = None, **_) -> DescribePatches:
    """HardTFeat on patches shrunk to 32 x 32."""
    return _tfeat_patches("hardtfeat", weights_dir)


@register_patches("sift")
def sift_patches(**_) -> DescribePatches:
    """SIFT of a keypoint at the patch centre whose 4 x 4 histogram grid (6 x kp.size wide) spans the patch."""
    detector = cv2.SIFT_create()

    def describe(patches: np.ndarray) -> np.ndarray:
        side = patches.shape[1]
        centre = [cv2.KeyPoint((side - 1) / 2, (side - 1) / 2, side / 6.0, 0)]
        return np.concatenate([detector.compute(p, centre)[1] for p in patches])

    return describe
