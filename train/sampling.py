"""Training batches from PS scenes: the paper's mined epochs and the hardest-in-batch alternative.

Mitra et al.'s recipe (:class:`MinedSampler`): every epoch re-describes a pool of patches with the
current network and builds ``batches`` batches of 16 matching + 48 non-matching pairs.

- Matching pairs are stratified by their current distance into [0, 0.4m], [0.4m, 0.8m], [0.8m, 1.2m]
  and [1.2m, 1.6m] (m the contrastive margin) and drawn 4:4:6:2; pairs beyond 1.6m are left out
  (mostly SfM outliers) unless nothing else is left.
- Non-matching pairs: for each anchor of a subset S of the pool, the other patches of its group
  (same multi-view scene, or same photograph for single-image scenes; never the anchor's own 3D point
  nor the same place in the same image) are split into 4 equal-count buckets by distance to the
  anchor, and 6 partners are drawn from the two nearest buckets, 4:2.
- Pairs the network got wrong in training (matching beyond m/2, non-matching within m/2) are carried
  into the next epoch, up to ``carry_fraction`` of it.

The alternative (:class:`HardestInBatchSampler`): batches of random matching pairs whose non-matching
partners are the hardest ones in the batch, found by the loss (:func:`train.losses.hardest_negatives`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cvmrdesc.matching import squared_distances
from train.data.ps import PSScene, SceneInfo, read_ps
from train.losses import MARGIN

# the batch compositions of ``python -m train train --sampling``, described as the ONNX metadata records them
SAMPLINGS = {
    "hardest": "hardest non-matching partners in each batch of random matching pairs",
    "mined": "Mitra et al.: per-epoch distance-stratified matching pairs (4:4:6:2) and bucketed non-matching ones",
}

STRATA = (0.0, 0.4, 0.8, 1.2, 1.6)  # in units of the margin
STRATA_RATIO = (4, 4, 6, 2)
NEGATIVES_PER_ANCHOR = (4, 2)  # from the nearest and the second-nearest distance bucket
SAME_PLACE_PX = 3.0


@dataclass
class Batch:
    """Global patch indices of one batch: (P, 2) matching and (Q, 2) non-matching pairs."""

    matching: np.ndarray
    non_matching: np.ndarray


class PatchStore:
    """The patches of several PS scenes under one global index.

    Attributes:
        point_ids: (N,) int64 3D point of each patch, unique over scenes.
        groups: (N,) int64 where non-matching partners come from: the scene for multi-view scenes,
            the photograph for single-image ones (``scene.json`` ``kind``).
        image_ids: (N,) int64 image of each patch, unique over scenes. xy: (N, 2) float32 keypoint position.
        matches: (M, 2) int64 matching pairs. match_weights: (M,) sampling weights summing to 1, so that
            multi-view scenes give ``multiview_share`` of the matching pairs when both kinds are present
            (scenes of one kind alone share all the weight).
        cuts: per scene, its patch arrays: its own first, then those of its ``other_cuts``.

    Args:
        folders: the PS scenes.
        multiview_share: see ``match_weights``.
        other_cuts: scenes holding the same keypoints as one of ``folders`` (the same ``info.txt``) cut another
            way (``python -m train recut``, or a photo scene built again at another geometry); with a generator,
            :meth:`patches` reads each patch from a cut drawn at random, so the two patches of a pair may be
            cut differently.

    Raises:
        ValueError: no scenes, no matching pairs, or an other cut whose keypoints are no scene's.
    """

    def __init__(self, folders: list[str | Path], multiview_share: float = 0.5, other_cuts: list[str | Path] = ()):
        self.scenes = [read_ps(f) for f in folders]
        if not self.scenes:
            raise ValueError("no training scenes given")
        self.cuts = [[scene.patches] for scene in self.scenes]
        for folder in other_cuts:
            cut = read_ps(folder)
            self.cuts[cut_of(self.scenes, cut, folder)].append(cut.patches)
        kinds = [SceneInfo.read(f).kind for f in folders]
        sizes = [len(s.patches) for s in self.scenes]
        self.offsets = np.r_[0, np.cumsum(sizes)]
        point_ids, groups, image_ids, matches, weights = [], [], [], [], []
        multiview_matches = sum(len(s.matches) for s, k in zip(self.scenes, kinds) if k == "multi-view")
        single_matches = sum(len(s.matches) for s, k in zip(self.scenes, kinds) if k != "multi-view")
        if not multiview_matches + single_matches:
            raise ValueError(f"no matching pairs in the training scenes {[str(f) for f in folders]}")
        # the share applies only when both kinds are present; one kind alone gets all the weight
        share = multiview_share if multiview_matches and single_matches else float(multiview_matches > 0)
        for i, (scene, kind) in enumerate(zip(self.scenes, kinds)):
            pid, image = scene.point_ids, scene.info[:, 1].astype(np.int64)
            point_ids.append(pid + (i << 40))
            image_ids.append(image + (i << 40))
            groups.append(image + (i << 40) if kind == "single-image" else np.full(len(pid), i << 40))
            matches.append(scene.matches + self.offsets[i])
            total = max(multiview_matches if kind == "multi-view" else single_matches, 1)
            weights.append(np.full(len(scene.matches), (share if kind == "multi-view" else 1 - share) / total))
        self.point_ids = np.concatenate(point_ids)
        self.groups = np.concatenate(groups)
        self.image_ids = np.concatenate(image_ids)
        self.xy = np.concatenate([s.info[:, 2:4] for s in self.scenes]).astype(np.float32)
        self.matches = np.concatenate(matches)
        self.kinds = np.array(kinds)
        self.match_scene = np.concatenate([np.full(len(sc.matches), i) for i, sc in enumerate(self.scenes)])
        self.multiview_share = multiview_share
        w = np.concatenate(weights)
        self.match_weights = w / w.sum()

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def patches(self, index: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """(K, S, S) uint8 patches at global ``index`` (any order, repeats allowed); each from a cut of its
        scene drawn by ``rng`` where the scene has other cuts, else (no ``rng``) from the scene's own."""
        index = np.asarray(index, np.int64)
        scene = np.searchsorted(self.offsets, index, side="right") - 1
        out = np.empty((len(index), *self.scenes[0].patches.shape[1:]), np.uint8)
        for s in np.unique(scene):
            rows = np.flatnonzero(scene == s)
            cuts = len(self.cuts[s])  # drawn only where there is a choice: runs without other cuts keep their batches
            cut = rng.integers(cuts, size=len(rows)) if rng is not None and cuts > 1 else np.zeros(len(rows), int)
            for c in np.unique(cut):
                part = rows[cut == c]
                local = index[part] - self.offsets[s]
                order = np.argsort(local)  # sorted reads from the memory map
                out[part[order]] = self.cuts[s][c][local[order]]
        return out

    def may_pair(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Whether patches a[k], b[k] (broadcastable index arrays) may form a non-matching pair."""
        same_place = (self.image_ids[a] == self.image_ids[b]) & (
            np.linalg.norm(self.xy[a] - self.xy[b], axis=-1) < SAME_PLACE_PX
        )
        return (self.point_ids[a] != self.point_ids[b]) & ~same_place


def cut_of(scenes: list[PSScene], cut: PSScene, folder: str | Path) -> int:
    """The index of the scene whose keypoints (``info.txt`` rows) ``cut`` (read from ``folder``) holds.

    Raises:
        ValueError: none of ``scenes`` has them.
    """
    same = [i for i, scene in enumerate(scenes) if np.array_equal(scene.info, cut.info)]
    if not same:
        raise ValueError(f"{folder}: its keypoints (info.txt) are those of none of the training scenes")
    return same[0]


def perturb(patches: np.ndarray, rng: np.random.Generator, max_angle: float = np.pi / 8) -> np.ndarray:
    """The paper's perturbation: rotation U(-max_angle, max_angle) and zoom U(1.0, 1.1) about the centre.

    (K, S, S) uint8 -> (K, S, S) float32 in [0, 1]; mirrored borders, as the sampler does.
    """
    size = patches.shape[-1]
    centre = ((size - 1) / 2, (size - 1) / 2)
    out = np.empty(patches.shape, np.float32)
    for k, (angle, zoom) in enumerate(
        zip(rng.uniform(-max_angle, max_angle, len(patches)), rng.uniform(1.0, 1.1, len(patches)))
    ):
        M = cv2.getRotationMatrix2D(centre, float(np.degrees(angle)), float(zoom))
        out[k] = cv2.warpAffine(patches[k], M, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    return out * np.float32(1 / 255)


Describe = Callable[[np.ndarray], np.ndarray]  # (K, S, S) float32 patches in [0, 1] -> (K, D) descriptors


class HardestInBatchSampler:
    """Batches of ``size`` random matching pairs (weighted by the store's match weights)."""

    def __init__(self, store: PatchStore, size: int = 64):
        self.store, self.size = store, size

    def batch(self, rng: np.random.Generator) -> Batch:
        pick = rng.choice(len(self.store.matches), self.size, p=self.store.match_weights)
        return Batch(self.store.matches[pick], np.zeros((0, 2), np.int64))


class MinedSampler:
    """Mitra et al.'s per-epoch mining (module docstring).

    Args:
        store: the training patches.
        batches: batches per epoch (the paper: 1,000).
        matching: matching pairs per batch (16); anchors: anchors per batch (8, x 6 partners = 48).
        pool: patches re-described per epoch (more pairs to choose from, at the cost of description).
        carry_fraction: largest share of an epoch's pairs taken from the previous epoch's mistakes.
    """

    def __init__(
        self,
        store: PatchStore,
        batches: int = 1000,
        matching: int = 16,
        anchors: int = 8,
        pool: int = 30_000,
        carry_fraction: float = 0.25,
    ):
        self.store, self.batches, self.matching, self.anchors = store, batches, matching, anchors
        self.pool, self.carry_fraction = pool, carry_fraction
        self.carried_matching = np.zeros((0, 2), np.int64)
        self.carried_non_matching = np.zeros((0, 2), np.int64)

    def record_mistakes(
        self, matching: np.ndarray, d_matching: np.ndarray, non_matching: np.ndarray, d_non: np.ndarray
    ) -> None:
        """Remember the pairs of a trained batch that fell on the wrong side of m/2, for the next epoch."""
        self.carried_matching = np.concatenate([self.carried_matching, matching[d_matching > MARGIN / 2]])
        self.carried_non_matching = np.concatenate([self.carried_non_matching, non_matching[d_non < MARGIN / 2]])

    def _pool(self, rng: np.random.Generator) -> np.ndarray:
        """Sorted global indices of this epoch's pool (about ``pool`` patches) and the carried pairs.

        Multi-view scenes contribute both patches of weighted random matching pairs; single-image
        scenes contribute whole photographs, so every anchor has its photo's other patches as partners.
        """
        store = self.store
        multiview = store.kinds[store.match_scene] == "multi-view"
        share = store.multiview_share if multiview.any() and (~multiview).any() else float(multiview.any())
        parts = [self.carried_matching.ravel(), self.carried_non_matching.ravel()]
        if share > 0:
            w = np.where(multiview, store.match_weights, 0.0)
            pick = rng.choice(len(store.matches), int(share * self.pool) // 2, p=w / w.sum())
            parts.append(store.matches[pick].ravel())
        if share < 1:
            photos = np.unique(store.groups[store.matches[~multiview, 0]])
            per_photo = np.isin(store.groups, photos).sum() / len(photos)
            count = min(len(photos), max(1, int((1 - share) * self.pool / per_photo)))
            parts.append(np.flatnonzero(np.isin(store.groups, rng.choice(photos, count, replace=False))))
        return np.unique(np.concatenate(parts)).astype(np.int64)

    def epoch(self, describe: Describe, rng: np.random.Generator) -> list[Batch]:
        """Mine one epoch of batches with the current network (``describe``): each batch holds the
        strata 4:4:6:2 and ``anchors`` anchors with 6 partners each."""
        store = self.store
        pool = self._pool(rng)
        descriptors = describe(perturb_free(store.patches(pool)))
        position = np.full(len(store), -1, np.int64)
        position[pool] = np.arange(len(pool))

        # matching pairs inside the pool, stratified by current distance; carried ones drawn first
        inside = (position[store.matches[:, 0]] >= 0) & (position[store.matches[:, 1]] >= 0)
        matches = store.matches[inside]
        d = np.linalg.norm(descriptors[position[matches[:, 0]]] - descriptors[position[matches[:, 1]]], axis=1)
        carried = self._take(self.carried_matching, rng, int(self.carry_fraction * self.batches * self.matching))
        keys = matches[:, 0] * len(store) + matches[:, 1]
        first = np.flatnonzero(np.isin(keys, carried[:, 0] * len(store) + carried[:, 1]))
        matching = matches[stratified_draw(d, self.batches, rng, self.matching, first)]

        # non-matching: blocks of 6 bucketed partners per anchor, within the anchor's group
        per_anchor = sum(NEGATIVES_PER_ANCHOR)
        blocks = self.batches * self.anchors
        carried = self._take(self.carried_non_matching, rng, int(self.carry_fraction * blocks) * per_anchor)
        carried = carried[: len(carried) // per_anchor * per_anchor].reshape(-1, per_anchor, 2)
        mined = bucket_negatives(store, pool, descriptors, blocks - len(carried), rng)
        non_matching = np.concatenate([carried, mined])[rng.permutation(blocks)]
        non_matching = non_matching.reshape(self.batches, self.anchors * per_anchor, 2)
        self.carried_matching = np.zeros((0, 2), np.int64)
        self.carried_non_matching = np.zeros((0, 2), np.int64)
        return [Batch(m, n) for m, n in zip(matching, non_matching)]

    @staticmethod
    def _take(pairs: np.ndarray, rng: np.random.Generator, limit: int) -> np.ndarray:
        return pairs[rng.permutation(len(pairs))[:limit]]


def perturb_free(patches: np.ndarray) -> np.ndarray:
    """uint8 patches as float32 in [0, 1], unperturbed (what mining and validation describe)."""
    return patches.astype(np.float32) * np.float32(1 / 255)


def stratified_draw(
    distances: np.ndarray, batches: int, rng: np.random.Generator, per_batch: int = 16, first: np.ndarray | None = None
) -> np.ndarray:
    """(batches, per_batch) indices into ``distances``; every row takes the strata ``STRATA`` x margin in
    ``STRATA_RATIO`` (4:4:6:2 of 16).

    An empty stratum's share goes to the nearest non-empty one; pairs beyond the last stratum are used
    only when every stratum is empty. Indices in ``first`` (carried pairs) are taken first within their
    stratum; the rest are drawn without replacement where the stratum is large enough.
    """
    edges = np.array(STRATA) * MARGIN
    stratum = np.searchsorted(edges, distances, side="right") - 1  # len(STRATA) - 1 = beyond
    bins = [np.flatnonzero(stratum == k) for k in range(len(STRATA_RATIO))]
    if not any(len(b) for b in bins):
        bins = [np.arange(len(distances))] + [np.zeros(0, np.int64)] * (len(STRATA_RATIO) - 1)
    quotas = np.floor(np.array(STRATA_RATIO) / sum(STRATA_RATIO) * per_batch).astype(int)
    quotas[np.argmax(STRATA_RATIO)] += per_batch - quotas.sum()
    filled = [k for k, b in enumerate(bins) if len(b)]
    effective = np.zeros(len(bins), int)
    for k, quota in enumerate(quotas):
        effective[k if len(bins[k]) else min(filled, key=lambda j: abs(j - k))] += quota
    first = np.zeros(0, np.int64) if first is None else np.asarray(first, np.int64)
    columns = []
    for k, quota in enumerate(effective):
        if quota == 0:
            continue
        need = quota * batches
        prior = rng.permutation(first[np.isin(first, bins[k])])[:need]
        rest = np.setdiff1d(bins[k], prior)
        rest = rest if len(rest) else bins[k]
        draw = np.concatenate([prior, rng.choice(rest, need - len(prior), replace=need - len(prior) > len(rest))])
        columns.append(rng.permutation(draw).reshape(batches, quota))
    return np.concatenate(columns, axis=1)


def bucket_negatives(
    store: PatchStore,
    pool: np.ndarray,
    descriptors: np.ndarray,
    anchors: int,
    rng: np.random.Generator,
    candidates: int = 512,
    min_partners: int = 16,
) -> np.ndarray:
    """(anchors, 6, 2) non-matching pairs, one block per anchor: up to ``candidates`` allowed partners of
    the anchor's group are split into 4 equal-count distance buckets and 4 + 2 distinct partners are drawn
    from the nearest two. Anchors are drawn from the pool until ``anchors`` of them have at least
    ``min_partners`` allowed partners (at least 4 per bucket).
    """
    groups = store.groups[pool]
    out: list[np.ndarray] = []
    found = 0
    for _ in range(10):  # rounds of fresh anchors, for pools where some anchors lack partners
        chosen = rng.choice(len(pool), 2 * (anchors - found), replace=2 * (anchors - found) > len(pool))
        for g in np.unique(groups[chosen]):
            members = np.flatnonzero(groups == g)
            if len(members) > candidates:
                members = rng.choice(members, candidates, replace=False)
            rows = chosen[groups[chosen] == g]
            d = np.sqrt(np.maximum(squared_distances(descriptors[rows], descriptors[members]), 0.0))
            allowed = store.may_pair(pool[rows][:, None], pool[members][None, :])
            order = np.argsort(np.where(allowed, d, np.inf), axis=1)
            valid = allowed.sum(axis=1)
            for r in np.flatnonzero(valid >= min_partners):
                quarter = valid[r] // 4
                near = rng.choice(quarter, NEGATIVES_PER_ANCHOR[0], replace=False)
                second = quarter + rng.choice(quarter, NEGATIVES_PER_ANCHOR[1], replace=False)
                partners = pool[members[order[r, np.concatenate([near, second])]]]
                out.append(np.c_[np.full(len(partners), pool[rows[r]]), partners])
        found = len(out)
        if found >= anchors:
            break
    if found < anchors:
        raise ValueError(f"only {found} of {anchors} anchors have {min_partners} allowed partners in the pool")
    blocks = np.stack(out)
    return blocks[rng.permutation(len(blocks))[:anchors]]
