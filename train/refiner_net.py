"""The geometry refiner network: one keypoint's affine-normalised region -> corrections of its orientation
and size (trained by :mod:`train.refiner`, run by :class:`cvmrdesc.refiner.GeometryRefiner`)."""

from __future__ import annotations

import torch
from torch import nn

REFINER_PATCH = 32  # input side in pixels
MAX_LOG_SIZE = 0.7  # bound of the log-size correction: a size changes by at most 2x either way
_CHANNELS = (16, 16, 32, 32, 64)
_STRIDES = (1, 2, 1, 2, 1)


class RefinerNet(nn.Module):
    """(B, 1, 32, 32) float32 patches in [0, 1] -> (B, 3) float32: a (cos, sin) pair, not unit length, whose
    angle is the turn (radians, in the affine-normalised frame) and the log-size correction, within
    +-``MAX_LOG_SIZE``.

    Five 3x3 convolutions with batch norm and ReLU (16, 16, 32, 32, 64 channels, stride 2 at the second and
    fourth), then an 8x8 one to the three outputs: 3.7 M multiply-adds per patch, a quarter of 0.5.0's 13.8 M.
    Each patch is normalised to zero mean and unit deviation first, inside the graph.

    Args:
        width: factor on every convolution's channels (rounded); the multiply-adds grow with its square.
    """

    def __init__(self, width: float = 1.0):
        super().__init__()
        if not 0 < width < float("inf"):
            raise ValueError(f"width must be > 0 and finite, got {width}")
        layers, cin = [], 1
        for cout, stride in zip((max(1, round(c * width)) for c in _CHANNELS), _STRIDES):
            layers += [nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]
            cin = cout
        self.features = nn.Sequential(*layers)
        self.head = nn.Conv2d(cin, 3, REFINER_PATCH // 4)

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        if patches.ndim != 4 or tuple(patches.shape[1:]) != (1, REFINER_PATCH, REFINER_PATCH):
            raise ValueError(f"patches must be (B, 1, {REFINER_PATCH}, {REFINER_PATCH}), got {tuple(patches.shape)}")
        mean = patches.mean((2, 3), keepdim=True)
        deviation = patches.std((2, 3), keepdim=True) + 1e-3  # flat patches: no division by zero
        out = self.head(self.features((patches - mean) / deviation)).flatten(1)
        return torch.cat([out[:, :2], MAX_LOG_SIZE * torch.tanh(out[:, 2:])], 1)


def corrections(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 3) network outputs -> (B,) turns in radians and (B,) log-size corrections."""
    return torch.atan2(out[:, 1], out[:, 0]), out[:, 2]
