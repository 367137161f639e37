"""The multi-resolution descriptor network (Mitra et al., "Improved Descriptors for Patch Matching
and Reconstruction"): the one definition of the architecture and its defaults, used by training,
export and evaluation.

Everything from raw patch to descriptor happens inside ``forward``, so the exported ONNX graph holds
the intensity normalisation and the three views too and training and inference cannot drift apart.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch
from torch import nn

from cvmrdesc.patches import PATCH_SIZE

VIEW_SIZE = 64  # the shipped networks' views
VIEW_EXTENTS = (PATCH_SIZE, 2 * PATCH_SIZE // 3, PATCH_SIZE // 3)  # patch pixels the three views cover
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


def _whole(value: object) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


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
        view_size: side of the three views; 32 halves the first convolution's input for the same 32 x 32
            output with ``first_conv`` (3, 1), and the views cost half as much to resample.
        first_conv: kernel size (odd) and stride (1 or 2) of the first bank convolution.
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
    view_size: int = field(
        default=VIEW_SIZE, metadata={"help": "side of the three views (96, 64 and 32 patch pixels, resampled to it)"}
    )
    first_conv: tuple[int, int] = field(
        default=(5, 2), metadata={"help": "kernel size and stride of the first bank convolution"}
    )

    def __post_init__(self):
        for f in fields(self):  # tuples whatever was given (lists from JSON and checkpoints)
            value = getattr(self, f.name)
            if isinstance(f.default, bool):
                if not isinstance(value, bool):
                    raise ValueError(f"{f.name} must be true or false, got {value!r}")
            elif isinstance(f.default, int):
                if not _whole(value):
                    raise ValueError(f"{f.name} must be a whole number, got {value!r}")
                object.__setattr__(self, f.name, int(value))
            else:
                if not (isinstance(value, (tuple, list)) and len(value) == len(f.default) and all(map(_whole, value))):
                    raise ValueError(f"{f.name} must be {len(f.default)} whole numbers, got {value!r}")
                object.__setattr__(self, f.name, tuple(int(v) for v in value))
        if len(set(self.pool_after)) != 2 or not set(self.pool_after) <= {1, 2, 3}:
            raise ValueError(f"pool_after must name two of the bank convolutions 1, 2, 3; got {self.pool_after}")
        kernel, stride = self.first_conv
        if kernel < 1 or kernel % 2 == 0 or stride not in (1, 2):
            raise ValueError(f"first_conv must be an odd kernel size and a stride of 1 or 2, got {self.first_conv}")
        if not 8 <= self.view_size <= PATCH_SIZE or self.view_size % (4 * stride):
            raise ValueError(
                f"view_size must be 8 to {PATCH_SIZE} and a multiple of {4 * stride} (stride {stride} and two "
                f"2x2 poolings), got {self.view_size}"
            )

    @property
    def feature_side(self) -> int:
        """Side of the bank's output maps: the views after the first stride and two 2x2 poolings."""
        return self.view_size // self.first_conv[1] // 4

    def to_dict(self) -> dict:
        """Lists of ints, ints and a bool, as stored in checkpoints and the ONNX metadata ``cvmrdesc.architecture``."""
        return {key: value if isinstance(value, (bool, int)) else list(value) for key, value in asdict(self).items()}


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
    (The shipped network's sizes; :class:`Architecture` changes them, the views' side included.)

    Args:
        architecture: layer sizes and pooling positions (:class:`Architecture`).
    """

    def __init__(self, architecture: Architecture = Architecture()):
        super().__init__()
        self.spec = architecture
        c1, c2, c3 = architecture.bank_channels
        h1, h2 = architecture.head_channels
        layers: list[nn.Module] = []
        first = (1, c1, *architecture.first_conv)
        for index, (cin, cout, kernel, stride) in enumerate((first, (c1, c2, 3, 1), (c2, c3, 3, 1)), start=1):
            layers += _conv(cin, cout, kernel, stride)
            if index in architecture.pool_after:
                layers.append(nn.MaxPool2d(2))
        self.bank = nn.Sequential(*layers)
        k1, k2 = architecture.head_kernels
        self.head = nn.Sequential(*_conv(3 * c3, h1, k1), *_conv(h1, h2, k2), nn.Flatten())
        self.fc = nn.Linear(h2 * architecture.feature_side**2, DESCRIPTOR_SIZE)
        size = architecture.view_size
        for extent in VIEW_EXTENTS:  # a view as large as its region is a plain crop
            if extent != size:
                resample = torch.from_numpy(resample_matrix(extent, size))
                self.register_buffer(f"resample{extent}", resample, persistent=False)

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
        """The three views of normalised (B, 1, 96, 96) patches: the whole patch, its centre 64 and its centre
        32 pixels, each resampled to V = ``view_size``, stacked view-major as (3B, 1, V, V)."""
        size, views = self.spec.view_size, []
        for extent in VIEW_EXTENTS:
            lo = (PATCH_SIZE - extent) // 2
            region = patches if extent == PATCH_SIZE else patches[:, :, lo : lo + extent, lo : lo + extent]
            resample = getattr(self, f"resample{extent}", None)
            views.append(region if extent == size else resample @ region @ resample.T)
        return torch.cat(views, dim=0)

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
        features = self.bank(self.views(self.normalize(patches)))  # (3B, c3, S, S), view-major
        features = features.unflatten(0, (3, -1)).transpose(0, 1).flatten(1, 2)  # (B, 3 * c3, S, S)
        descriptors = self.fc(self.head(features))
        return nn.functional.normalize(descriptors, dim=1) if self.spec.unit_length else descriptors
