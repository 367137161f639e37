"""Descriptor registry for evaluation: name -> factory of ``describe(image, keypoints) -> (N, D)``.

Adding a descriptor is one function decorated with :func:`register`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from train.evaluate.homography import Describe

REGISTRY: dict[str, Callable[..., Describe]] = {}
NORMS: dict[str, int] = {}  # descriptors matched with another norm than L2


def norm_of(name: str) -> int:
    """The OpenCV norm to match descriptor ``name`` with."""
    return NORMS.get(name, cv2.NORM_L2)


def register(name: str):
    def wrap(factory: Callable[..., Describe]) -> Callable[..., Describe]:
        REGISTRY[name] = factory
        return factory

    return wrap


def make(name: str, **options) -> Describe:
    """The describe function registered as ``name``; options go to its factory."""
    if name not in REGISTRY:
        raise KeyError(f"unknown descriptor {name!r}; known: {sorted(REGISTRY)}")
    return REGISTRY[name](**options)


def _compute(feature: cv2.Feature2D) -> Describe:
    def describe(image: np.ndarray, keypoints) -> np.ndarray:
        kept, desc = feature.compute(image, keypoints)
        if len(kept) != len(keypoints):
            raise RuntimeError(f"{feature.getDefaultName()} dropped keypoints ({len(kept)} of {len(keypoints)})")
        return desc

    return describe


@register("mrdesc")
def mrdesc(
    model_path: str | None = None, support: float | None = None, max_anisotropy: float | None = None, **_
) -> Describe:
    from cvmrdesc import MRDescExtractor

    # fp32 whatever the providers, so that figures do not depend on the machine
    extractor = MRDescExtractor.create(
        model_path=model_path, support=support, precision="fp32", max_anisotropy=max_anisotropy
    )
    return _compute(extractor)


@register("mrdesc-int8")
def mrdesc_int8(support: float | None = None, max_anisotropy: float | None = None, **_) -> Describe:
    """The shipped statically quantized sibling (``precision="int8"``)."""
    from cvmrdesc import MRDescExtractor

    return _compute(MRDescExtractor.create(precision="int8", support=support, max_anisotropy=max_anisotropy))


@register("sift")
def sift(**_) -> Describe:
    return _compute(cv2.SIFT_create())


@register("rootsift")
def rootsift(**_) -> Describe:
    """Arandjelovic and Zisserman's RootSIFT: L1-normalise SIFT, then take the square root."""
    compute = _compute(cv2.SIFT_create())

    def describe(image: np.ndarray, keypoints) -> np.ndarray:
        desc = compute(image, keypoints)
        return np.sqrt(desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)).astype(np.float32)

    return describe


def weights_path(weights_dir: str | None, name: str) -> str:
    if not weights_dir or not (Path(weights_dir) / name).is_file():
        raise FileNotFoundError(f"{name} not found in --weights-dir {weights_dir!r}")
    return str(Path(weights_dir) / name)


@register("tfeat")
def tfeat(weights_dir: str | None = None, **_) -> Describe:
    """TFeat trained on Liberty, 32x32 patches of side 12 x kp.size (the best factor measured for it)."""
    from train.describe import TorchDescriber
    from train.evaluate.tfeat import PATCH_SIZE, TFeat

    return TorchDescriber(TFeat.load(weights_path(weights_dir, "tfeat-liberty.params")), 12.0, patch_size=PATCH_SIZE)


@register("hardtfeat")
def hardtfeat(weights_dir: str | None = None, **_) -> Describe:
    from train.describe import TorchDescriber
    from train.evaluate.tfeat import PATCH_SIZE, TFeat

    return TorchDescriber(TFeat.load(weights_path(weights_dir, "hardtfeat.pth")), 12.0, patch_size=PATCH_SIZE)


@register("vgg")
def vgg(**_) -> Describe:
    return _compute(cv2.xfeatures2d.VGG_create())


@register("teblid")
def teblid(**_) -> Describe:
    """TEBLID (Suarez et al. 2021), 256-bit binary, matched with the Hamming norm; window for SIFT keypoints."""
    return _compute(cv2.xfeatures2d.TEBLID_create(6.75))


NORMS["teblid"] = cv2.NORM_HAMMING
