"""TFeat (Balntas et al., BMVC 2016), written from its published description, for comparison.

Two weight layouts are read: the authors' Liberty model (``features.1/4``, ``descr.0``: instance norm,
conv 7x7 32, tanh, max-pool 2, conv 6x6 64, tanh, linear 4096 -> 128, tanh) and HardTFeat from
ducha-aiki/affnet (``features.0/3``, ``classifier.1``: the same trunk trained with the HardNet loss,
per-patch standardised input, a final 8x8 convolution and L2-normalised output). Input: 32x32 patches.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from train.checkpoint import CheckpointError, load_weights

PATCH_SIZE = 32


class TFeat(nn.Module):
    """(B, 1, 32, 32) float32 patches -> (B, 128) descriptors; ``hard`` selects the HardTFeat layout."""

    def __init__(self, hard: bool = False):
        super().__init__()
        self.hard = hard
        trunk = [nn.Conv2d(1, 32, 7), nn.Tanh(), nn.MaxPool2d(2), nn.Conv2d(32, 64, 6), nn.Tanh()]
        if hard:
            self.features = nn.Sequential(*trunk)
            self.classifier = nn.Sequential(nn.Dropout(0.1), nn.Conv2d(64, 128, 8))
        else:
            self.features = nn.Sequential(nn.InstanceNorm2d(1, affine=False), *trunk)
            self.descr = nn.Sequential(nn.Linear(64 * 8 * 8, 128), nn.Tanh())

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        if patches.ndim != 4 or patches.shape[1:] != (1, PATCH_SIZE, PATCH_SIZE):
            raise ValueError(f"patches must be (B, 1, 32, 32), got {tuple(patches.shape)}")
        if not self.hard:
            return self.descr(self.features(patches).flatten(1))
        flat = patches.flatten(1)
        x = (patches - flat.mean(1)[:, None, None, None]) / (flat.std(1)[:, None, None, None] + 1e-7)
        return nn.functional.normalize(self.classifier(self.features(x)).flatten(1), dim=1)

    @classmethod
    def load(cls, path: str | Path) -> TFeat:
        """A TFeat or HardTFeat model (eval mode) from a weights file; the layout is told by its keys.

        The file is read weights-only (nothing in it is run): a state dict, or a dict with ``state_dict``.

        Raises:
            CheckpointError: the file is missing, unsafe or not TFeat weights (the message names it).
        """
        state = load_weights(path)
        state = state.get("state_dict", state)
        if not isinstance(state, dict) or not any(k in state for k in ("classifier.1.weight", "descr.0.weight")):
            raise CheckpointError(f"{path}: no TFeat or HardTFeat weights (descr.0 or classifier.1) in it")
        hard = "classifier.1.weight" in state
        model = cls(hard)
        model.load_state_dict(
            {k: v for k, v in state.items() if k.split(".")[0] in ("features", "classifier", "descr")}
        )
        return model.eval()
