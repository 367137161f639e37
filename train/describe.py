"""Describe OpenCV keypoints with a torch MRDescNet: the training-side twin of the ONNX runtime path,
cutting patches with the same sampler (:mod:`cvmrdesc.patches`)."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import torch
from torch import nn

from cvmrdesc.patches import PATCH_SIZE, SHAPE_ITERATIONS, PatchSampler, keypoint_geometry, to_gray_float
from train.model import DESCRIPTOR_SIZE


class TorchDescriber:
    """``describer(image, keypoints) -> (N, 128) float32`` with a torch patch network in eval mode.

    Args:
        model: the network, (B, 1, P, P) -> (B, 128) (put into eval mode for each call, restored afterwards).
        support: support-region side in units of ``kp.size``.
        batch_size: patches per forward pass.
        oriented: rectify patches by ``kp.angle``.
        patch_size: P, the side of the network's input patch.
        device: torch device of ``model``.
        max_anisotropy: affine shape normalisation of the patches (see :class:`cvmrdesc.patches.PatchSampler`).
        shape_iterations: Baumberg iterations of that shape estimate.
    """

    def __init__(
        self,
        model: nn.Module,
        support: float,
        batch_size: int = 256,
        oriented: bool = True,
        patch_size: int = PATCH_SIZE,
        device: str = "cpu",
        max_anisotropy: float = 1.0,
        shape_iterations: int = SHAPE_ITERATIONS,
    ):
        self.model, self.support, self.batch_size, self.oriented = model, support, batch_size, oriented
        self.patch_size, self.device, self.max_anisotropy = patch_size, device, max_anisotropy
        self.shape_iterations = shape_iterations

    @torch.no_grad()
    def __call__(self, image: np.ndarray, keypoints: Sequence[cv2.KeyPoint]) -> np.ndarray:
        return self.describe_geometry(image, keypoint_geometry(keypoints))

    @torch.no_grad()
    def describe_geometry(self, image: np.ndarray, geometry: np.ndarray) -> np.ndarray:
        return describe_patches(self.model, self.patches(image, geometry), self.batch_size, self.device)

    def patches(self, image: np.ndarray, geometry: np.ndarray) -> np.ndarray:
        """(N, P, P) float32 patches of the regions of ``geometry`` (N, 4), as this describer cuts them."""
        sampler = PatchSampler(
            to_gray_float(image),
            self.support,
            self.oriented,
            self.patch_size,
            self.max_anisotropy,
            self.shape_iterations,
        )
        return sampler(geometry)


@torch.no_grad()
def describe_patches(model: nn.Module, patches: np.ndarray, batch_size: int = 256, device: str = "cpu") -> np.ndarray:
    """(N, P, P) float32 patches -> (N, D) float32 descriptors in batches of ``batch_size``, ``model`` in eval
    mode (then restored); D is the model's output size (128 for an empty input)."""
    was_training = model.training
    model.eval()
    chunks = [
        model(torch.from_numpy(np.ascontiguousarray(patches[start : start + batch_size]))[:, None].to(device))
        .cpu()
        .numpy()
        for start in range(0, len(patches), batch_size)
    ]
    model.train(was_training)
    return np.concatenate(chunks) if chunks else np.zeros((0, DESCRIPTOR_SIZE), np.float32)
