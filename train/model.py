"""The multi-resolution descriptor network (Mitra et al., "Improved Descriptors for Patch Matching
and Reconstruction"): the one definition of the architecture and its defaults, used by training,
export and evaluation.

Everything from raw patch to descriptor happens inside ``forward``, so the exported ONNX graph holds
the intensity normalisation and the three views too and training and inference cannot drift apart.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch
from torch import nn

from cvmrdesc.patches import PATCH_SIZE

VIEW_SIZE = 64
DESCRIPTOR_SIZE = 128


def resample_matrix(src: int, dst: int) -> np.ndarray:
    """(dst, src) linear resampling matrix, pixel centres aligned (``align_corners=False``).

    Downsampling uses a triangle filter widened by the scale factor (the antialiased bilinear of PIL
    and ``F.interpolate(antialias=True)``); upsampling is plain bilinear. Applied as ``M @ X @ M.T``
    it resizes an image with two matrix products, which exports to any ONNX opset.
    """
    scale = src / dst
    support = max(scale, 1.0)
    centres = (np.arange(dst) + 0.5) * scale - 0.5
    taps = np.arange(src)[None, :] - centres[:, None]
    weights = np.clip(1.0 - np.abs(taps) / support, 0.0, None)
    if scale < 1.0:  # upsampling: replicate the edge pixel, like bilinear interpolation does
        edge = np.clip(centres, 0, src - 1)
        weights = np.clip(1.0 - np.abs(np.arange(src)[None, :] - edge[:, None]), 0.0, None)
    return (weights / weights.sum(axis=1, keepdims=True)).astype(np.float32)


def _conv(cin: int, cout: int, kernel: int, stride: int = 1) -> list[nn.Module]:
    return [
        nn.Conv2d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    ]


@dataclass(frozen=True)
class Architecture:
    """The constructor arguments of :class:`MRDescNet`; the defaults are the shipped network's, the "lean"
    bank of 0.2.0 and later (0.1.0 pooled after conv 2 and 3 and had a 3x3 first head convolution).

    Attributes:
        bank_channels: output channels of the three bank convolutions.
        pool_after: the two bank convolutions (1-based) followed by max pooling. ``(2, 3)`` runs the
            second conv at 32x32 and the third at 16x16; ``(1, 2)`` runs them at 16x16 and 8x8, a
            third of the multiply-adds.
        head_channels: output channels of the two convolutions after concatenation.
        head_kernels: kernel sizes of those two convolutions.
        unit_length: descriptors scaled to unit Euclidean length (for the triplet loss; the contrastive
            loss's margin of 2 needs unbounded ones).
    """

    bank_channels: tuple[int, int, int] = field(
        default=(16, 32, 32), metadata={"help": "output channels of the three bank convolutions"}
    )
    pool_after: tuple[int, int] = field(
        default=(1, 2), metadata={"help": "the two bank convolutions (1-based) followed by 2x2 max pooling"}
    )
    head_channels: tuple[int, int] = field(
        default=(128, 64), metadata={"help": "output channels of the two convolutions after concatenation"}
    )
    head_kernels: tuple[int, int] = field(default=(1, 3), metadata={"help": "kernel sizes of those two convolutions"})
    unit_length: bool = field(default=False, metadata={"help": "descriptors of unit length (the triplet loss's)"})

    def __post_init__(self):
        for f in fields(self):  # tuples whatever was given (lists from JSON and checkpoints)
            value = getattr(self, f.name)
            if isinstance(f.default, bool):
                if not isinstance(value, bool):
                    raise ValueError(f"{f.name} must be true or false, got {value!r}")
            else:
                object.__setattr__(self, f.name, tuple(int(v) for v in value))
        if len(set(self.pool_after)) != 2 or not set(self.pool_after) <= {1, 2, 3}:
            raise ValueError(f"pool_after must name two of the bank convolutions 1, 2, 3; got {self.pool_after}")

    def to_dict(self) -> dict:
        """Lists of ints and a bool, as stored in checkpoints and the ONNX metadata ``cvmrdesc.architecture``."""
        return {key: value if isinstance(value, bool) else list(value) for key, value in asdict(self).items()}


def from_architecture(architecture: Mapping) -> MRDescNet:
    """The network an architecture dictionary (checkpoint, ONNX metadata) describes, freshly initialised.

    Raises:
        ValueError: unknown keys or invalid values (the message names them).
    """
    known = {f.name for f in fields(Architecture)}
    unknown = set(architecture) - known
    if unknown:
        raise ValueError(f"unknown architecture keys {sorted(unknown)}; known: {sorted(known)}")
    return MRDescNet(Architecture(**architecture))


class MRDescNet(nn.Module):
    """Multi-resolution Siamese branch: 96x96 patch -> 128-D descriptor. ``MRDescNet()`` is the shipped network.

    Three 64x64 views of the patch (whole patch downsampled, centre 64 crop, centre 32 crop upsampled)
    go through one convolutional bank with shared weights: three conv layers, the first with stride 2
    (64 -> 32; striding instead of pooling after it keeps the receptive field for a quarter of its
    memory traffic, measured 1.3x faster in onnxruntime on 2 cores), and two 2x2 max poolings down to
    8x8. The three 8x8 maps are concatenated along channels and passed through two conv layers (128 and
    64 features), flattened (64 x 8 x 8 = 4096) and a fully connected layer to ``DESCRIPTOR_SIZE``.

    Args:
        architecture: layer sizes and pooling positions (:class:`Architecture`).
    """

    def __init__(self, architecture: Architecture = Architecture()):
        super().__init__()
        self.spec = architecture
        c1, c2, c3 = architecture.bank_channels
        h1, h2 = architecture.head_channels
        layers: list[nn.Module] = []
        for index, (cin, cout, kernel, stride) in enumerate(((1, c1, 5, 2), (c1, c2, 3, 1), (c2, c3, 3, 1)), start=1):
            layers += _conv(cin, cout, kernel, stride)
            if index in architecture.pool_after:
                layers.append(nn.MaxPool2d(2))
        self.bank = nn.Sequential(*layers)
        k1, k2 = architecture.head_kernels
        self.head = nn.Sequential(*_conv(3 * c3, h1, k1), *_conv(h1, h2, k2), nn.Flatten())
        self.fc = nn.Linear(h2 * (VIEW_SIZE // 8) ** 2, DESCRIPTOR_SIZE)
        self.register_buffer("down", torch.from_numpy(resample_matrix(PATCH_SIZE, VIEW_SIZE)), persistent=False)
        self.register_buffer("up", torch.from_numpy(resample_matrix(VIEW_SIZE // 2, VIEW_SIZE)), persistent=False)

    def architecture(self) -> dict:
        """The architecture as stored in checkpoints and ONNX metadata (:meth:`Architecture.to_dict`)."""
        return self.spec.to_dict()

    @staticmethod
    def normalize(patches: torch.Tensor) -> torch.Tensor:
        """Per-patch zero mean, unit variance: removes affine brightness changes. (B, 1, H, W)."""
        mean = patches.mean(dim=(2, 3), keepdim=True)
        var = patches.var(dim=(2, 3), keepdim=True, unbiased=False)
        return (patches - mean) * torch.rsqrt(var + 1e-6)

    def views(self, patches: torch.Tensor) -> torch.Tensor:
        """The three 64x64 views of normalised (B, 1, 96, 96) patches, stacked as (3B, 1, 64, 64)."""
        lo, hi = (PATCH_SIZE - VIEW_SIZE) // 2, (PATCH_SIZE + VIEW_SIZE) // 2
        q_lo, q_hi = (PATCH_SIZE - VIEW_SIZE // 2) // 2, (PATCH_SIZE + VIEW_SIZE // 2) // 2
        whole = self.down @ patches @ self.down.T
        centre = patches[:, :, lo:hi, lo:hi]
        fine = self.up @ patches[:, :, q_lo:q_hi, q_lo:q_hi] @ self.up.T
        return torch.cat([whole, centre, fine], dim=0)

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        """Describe patches.

        Args:
            patches: (B, 1, 96, 96) float32 grey patches, any intensity scale (normalised here).

        Returns:
            (B, 128) float32 descriptors. Unless ``unit_length``, not normalised: the contrastive loss
            puts matching pairs at Euclidean distance near 0 and non-matching ones beyond its margin (2).
        """
        if patches.ndim != 4 or patches.shape[1:] != (1, PATCH_SIZE, PATCH_SIZE):
            raise ValueError(f"patches must be (B, 1, {PATCH_SIZE}, {PATCH_SIZE}), got {tuple(patches.shape)}")
        features = self.bank(self.views(self.normalize(patches)))  # (3B, c3, 8, 8), view-major
        features = features.unflatten(0, (3, -1)).transpose(0, 1).flatten(1, 2)  # (B, 3 * c3, 8, 8)
        descriptors = self.fc(self.head(features))
        return nn.functional.normalize(descriptors, dim=1) if self.spec.unit_length else descriptors
