"""The training losses on in-batch distances: contrastive (Hadsell et al.; margin 2 as in Mitra et al.),
HardNet's triplet margin loss (Mishchuk et al.; margin 1 on unit-length descriptors), HyNet's triplet loss
on its hybrid similarity (Tian et al. 2020; margin 1.2) and SOSNet's second-order similarity
regularisation beside them (Tian et al. 2019), and a distillation term towards a teacher's descriptors."""

from __future__ import annotations

import torch

MARGIN = 2.0
TRIPLET_MARGIN = 1.0
HYBRID_MARGIN = 1.2  # HyNet's
HYBRID_ALPHA = 2.0  # HyNet's weight of the inner product in its hybrid similarity
MARGINS = {"contrastive": MARGIN, "triplet": TRIPLET_MARGIN, "hybrid": HYBRID_MARGIN}  # by ``TrainConfig.loss``
TRIPLET_LOSSES = ("triplet", "hybrid")  # by ``TrainConfig.loss``: alpha 0 (HardNet's) and the hybrid's own
DEFAULT_LOSS = "contrastive"  # the paper's, and the only loss of checkpoints from before the choice
SOS_NEIGHBOURS = 8  # SOSNet's k


def contrastive_loss(positive: torch.Tensor, negative: torch.Tensor, margin: float = MARGIN) -> torch.Tensor:
    """Mean over all pairs of ``d^2`` (matching) and ``max(0, margin - d)^2`` (non-matching).

    Args:
        positive: (P,) Euclidean distances of matching pairs.
        negative: (Q,) distances of non-matching pairs.
    """
    terms = torch.cat([positive.pow(2), (margin - negative).clamp(min=0).pow(2)])
    return terms.mean()


def triplet_margin_loss(
    positive: torch.Tensor, negatives: torch.Tensor, margin: float = TRIPLET_MARGIN, alpha: float = 0.0
) -> torch.Tensor:
    """Mean over matching pairs of ``max(0, margin + t(d_i) - t(n_i))``, ``t(d) = d + alpha d^2 / 2`` and
    ``n_i`` the nearest of pair i's three non-matching partners from :func:`hardest_negatives`. HardNet's
    loss takes the nearest of the two anchor-positive kinds; the anchor-anchor kind is kept here, as in the
    contrastive recipe.

    ``alpha`` 0 is HardNet's loss. For unit rows ``d^2 / 2 = 1 - s``, ``s`` their inner product, so
    ``alpha`` > 0 is HyNet's hybrid of the L2 distance and the inner product (its 2 with margin 1.2): the
    gradient ``1 + alpha d`` weighs the distant (negative) side more than the near one.

    Args:
        positive: (P,) distances of matching pairs.
        negatives: (3P,) :func:`hardest_negatives`' distances; a pair whose three are +inf (no allowed
            partner) is left out of the mean.
        margin: in units of ``t``.
        alpha: >= 0.
    """
    if negatives.shape != (3 * len(positive),):
        raise ValueError(f"negatives must be (3P,) = ({3 * len(positive)},), got {tuple(negatives.shape)}")
    nearest = negatives.view(3, -1).min(dim=0).values
    paired = torch.isfinite(nearest)

    def t(distance: torch.Tensor) -> torch.Tensor:
        return distance + alpha * distance.pow(2) / 2

    return (margin + t(positive[paired]) - t(nearest[paired])).clamp(min=0).mean()


def distillation_loss(student: torch.Tensor, teacher: torch.Tensor) -> torch.Tensor:
    """Mean over patches of the squared Euclidean distance from each (N, D) student descriptor to the
    teacher's of the same patch: the student learns the teacher's whole descriptor space, not only the
    in-batch ordering the triplet loss sees."""
    if student.shape != teacher.shape:
        shapes = f"{tuple(student.shape)} and {tuple(teacher.shape)}"
        raise ValueError(f"student and teacher descriptors must have one shape, got {shapes}")
    return (student - teacher).pow(2).sum(1).mean()


def pairwise_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(N, M) Euclidean distances between rows of (N, D) ``x`` and (M, D) ``y``; finite gradient at 0.

    From ``|x|^2 + |y|^2 - 2 x.y``: one matrix product instead of an (N, M, D) difference tensor, 60-90x
    faster forward and backward for 1,024 x 1,024 pairs of 128-D rows on one CPU thread (the
    difference form took 2 s, a third of a training step's time). It cancels for rows close together
    (5e-4 off for unit rows 1e-3 apart, 8e-3 for rows of norm 6-10), so the losses only choose partners
    with it and take the chosen distances from :func:`gathered_distance`.
    """
    squared = (x * x).sum(1)[:, None] + (y * y).sum(1)[None] - 2 * x @ y.T
    return squared.clamp(min=0).add(1e-12).sqrt()


def allowed_distance(x: torch.Tensor, y: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """:func:`pairwise_distance` with +inf where ``allowed`` bars the pair, without gradient: for choosing
    partners, whose distances :func:`gathered_distance` then takes exactly."""
    with torch.no_grad():
        return torch.where(allowed, pairwise_distance(x, y), torch.inf)


def gathered_distance(x: torch.Tensor, y: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """(N, K) exact distances ``|x_i - y_index[i, k]|`` for (N, D) ``x``, (M, D) ``y`` and (N, K) ``index``."""
    return (x[:, None, :] - y[index]).pow(2).sum(-1).add(1e-12).sqrt()


def hardest_negatives(anchor: torch.Tensor, positive: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """Three non-matching distances per matching pair, the hardest of each kind in the batch.

    For pair i (anchor a_i, positive b_i): the closest b_j to a_i, the closest a_j to b_i, and the
    closest a_j to a_i, over the j that ``allowed[i, j]`` permits (another 3D point, not at the same
    place of the same image).

    Args:
        anchor, positive: (P, D) descriptors of the two sides of P matching pairs.
        allowed: (P, P) bool; the diagonal must be False.

    Returns:
        (3P,) distances; +inf where a pair has no allowed j (drop those before the loss).
    """
    out = []
    for x, y in ((anchor, positive), (positive, anchor), (anchor, anchor)):
        nearest, index = allowed_distance(x, y, allowed).min(dim=1)
        exact = gathered_distance(x, y, index[:, None])[:, 0]
        out.append(torch.where(torch.isfinite(nearest), exact, nearest))
    return torch.cat(out)


def second_order_regulariser(
    anchor: torch.Tensor, positive: torch.Tensor, allowed: torch.Tensor, neighbours: int = SOS_NEIGHBOURS
) -> torch.Tensor:
    """SOSNet's second-order similarity term: the mean over pairs i of
    ``sqrt(sum_j (|a_i - a_j| - |b_i - b_j|)^2)``, j over the ``neighbours`` nearest anchors of a_i and
    nearest positives of b_i that ``allowed[i, j]`` permits. Zero when the positives are placed among
    themselves as the anchors are among theirs.

    Args:
        anchor, positive: (P, D) descriptors of the two sides of P matching pairs.
        allowed: (P, P) bool; the diagonal must be False.
    """
    k = min(neighbours, len(anchor) - 1)
    if k < 1:
        return anchor.new_zeros(())
    chosen = [allowed_distance(x, x, allowed).topk(k, dim=1, largest=False).indices for x in (anchor, positive)]
    index = torch.cat(chosen, dim=1)  # (P, 2k): a_i's nearest anchors, then b_i's nearest positives
    counted = allowed.gather(1, index)  # rows with fewer than k allowed partners picked barred ones
    counted[:, k:] &= ~(chosen[1][:, :, None] == chosen[0][:, None, :]).any(-1)  # each j once
    gap = gathered_distance(anchor, anchor, index) - gathered_distance(positive, positive, index)
    return (gap * counted).pow(2).sum(1).add(1e-12).sqrt().mean()
