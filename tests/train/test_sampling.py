import json

import numpy as np
import pytest

from train.data.ps import PSScene, track_pairs, write_ps
from train.losses import MARGIN
from train.sampling import (
    STRATA,
    MinedSampler,
    PatchStore,
    bucket_negatives,
    perturb,
    stratified_draw,
)


def write_scene(folder, kind: str, points: int, per_point: int, images: int, seed: int) -> PSScene:
    """A scene whose patch k is filled with its point id (so a patch tells which point it shows)."""
    rng = np.random.default_rng(seed)
    pid = np.repeat(np.arange(points), per_point)
    image = np.tile(np.arange(per_point), points) % images if kind == "multi-view" else pid % images
    patches = np.broadcast_to((pid % 251).astype(np.uint8)[:, None, None], (len(pid), 96, 96)).copy()
    info = np.c_[pid, image, rng.uniform(0, 500, (len(pid), 2)), np.full(len(pid), 4.0), np.zeros(len(pid))]
    matches = np.concatenate([track_pairs(np.flatnonzero(pid == p)) for p in range(points)])
    scene = PSScene(patches, info, matches)
    write_ps(folder, scene)
    (folder / "scene.json").write_text(json.dumps({"kind": kind, "support": 9.0}))
    return scene


@pytest.fixture
def store(tmp_path):
    write_scene(tmp_path / "mv", "multi-view", points=200, per_point=3, images=5, seed=0)
    write_scene(tmp_path / "si", "single-image", points=300, per_point=2, images=10, seed=1)
    return PatchStore([tmp_path / "mv", tmp_path / "si"], multiview_share=0.5)


def test_store_indexes_scenes_globally(store):
    assert len(store) == 200 * 3 + 300 * 2
    assert len(store.matches) == 200 * 3 + 300
    # matching pairs show one point, and the patches come back in the asked order
    np.testing.assert_array_equal(store.point_ids[store.matches[:, 0]], store.point_ids[store.matches[:, 1]])
    index = np.array([700, 3, 650, 3])
    np.testing.assert_array_equal(store.patches(index)[:, 0, 0], store.point_ids[index] % (1 << 40) % 251)
    # half the matching weight on each kind, whatever their sizes
    multiview = store.kinds[store.match_scene] == "multi-view"
    assert store.match_weights[multiview].sum() == pytest.approx(0.5)
    # groups: one per multi-view scene, one per photo (image id) in single-image scenes
    assert len(np.unique(store.groups[:600])) == 1 and len(np.unique(store.groups[600:])) == 10


def test_may_pair_excludes_same_point_and_same_place(store):
    a = store.matches[:, 0]
    assert not store.may_pair(a, store.matches[:, 1]).any()
    store.xy[601] = store.xy[600]
    store.image_ids[601] = store.image_ids[600]
    assert not store.may_pair(np.array([600]), np.array([601]))[0]
    assert store.may_pair(np.array([0]), np.array([3]))[0]


def test_stratified_draw_keeps_the_ratio_in_every_batch_and_drops_outliers():
    rng = np.random.default_rng(0)
    distances = rng.uniform(0, 1.8 * MARGIN, 20_000)
    index = stratified_draw(distances, 100, rng)
    assert index.shape == (100, 16) and len(np.unique(index)) == index.size  # no repeats: strata are large
    for row in distances[index]:
        np.testing.assert_array_equal(np.histogram(row, bins=np.array(STRATA) * MARGIN)[0], [4, 4, 6, 2])
    assert distances[index].max() < STRATA[-1] * MARGIN


def test_stratified_draw_moves_quota_of_empty_stratum_to_nearest_and_takes_carried_first():
    rng = np.random.default_rng(0)
    distances = np.r_[np.full(50, 0.1), np.full(50, 2.0)]  # strata 1 and 3 only
    index = stratified_draw(distances, 10, rng, first=np.array([3, 60]))
    # quotas 4, 4, 6, 2: stratum 2 goes to stratum 1 (nearer than 3), stratum 4 to 3
    assert ((distances[index] == 0.1).sum(axis=1) == 8).all() and ((distances[index] == 2.0).sum(axis=1) == 8).all()
    assert {3, 60} <= set(index.ravel().tolist())


def test_bucket_negatives_come_from_the_nearest_half_of_the_group(store):
    rng = np.random.default_rng(0)
    pool = np.arange(600)  # the multi-view scene
    descriptors = np.zeros((600, 2), np.float32)
    descriptors[:, 0] = store.point_ids[pool]  # distance grows with the point id gap
    blocks = bucket_negatives(store, pool, descriptors, anchors=40, rng=rng, candidates=600)
    assert blocks.shape == (40, 6, 2)
    assert (blocks[:, :, 0] == blocks[:, :1, 0]).all()  # one anchor per block
    assert all(len(np.unique(b[:, 1])) == 6 for b in blocks)  # distinct partners
    pairs = blocks.reshape(-1, 2)
    assert store.may_pair(pairs[:, 0], pairs[:, 1]).all()
    gap = np.abs(store.point_ids[pairs[:, 0]] - store.point_ids[pairs[:, 1]])
    # 597 allowed partners per anchor: the nearest two quarters reach at most ~150 points away
    assert gap.max() <= 160


def test_mined_epoch_composition_and_carried_mistakes(store):
    rng = np.random.default_rng(0)
    sampler = MinedSampler(store, batches=20, pool=800)

    def describe(patches):  # matching pairs spread over all strata: patches of a point differ by index
        describe.calls += 1
        return (np.arange(len(patches)) % 7 * 0.5)[:, None].astype(np.float32) * np.ones((1, 8), np.float32) / 8**0.5

    describe.calls = 0
    batches = sampler.epoch(describe, rng)
    assert len(batches) == 20 and describe.calls == 1
    assert all(len(b.matching) == 16 and len(b.non_matching) == 48 for b in batches)
    for b in batches:
        np.testing.assert_array_equal(store.point_ids[b.matching[:, 0]], store.point_ids[b.matching[:, 1]])
        assert len(np.unique(b.non_matching[:, 0])) <= 8  # 8 anchors x 6 partners
        assert store.may_pair(b.non_matching[:, 0], b.non_matching[:, 1]).all()
        assert (store.groups[b.non_matching[:, 0]] == store.groups[b.non_matching[:, 1]]).all()

    wrong_m, wrong_n = batches[0].matching[:3], batches[0].non_matching[:6]
    d_m = np.r_[np.full(3, 1.5), np.zeros(13)]
    d_n = np.r_[np.zeros(6), np.full(42, 3.0)]
    sampler.record_mistakes(batches[0].matching, d_m, batches[0].non_matching, d_n)
    following = sampler.epoch(describe, rng)
    m2 = np.concatenate([b.matching for b in following])
    n2 = np.concatenate([b.non_matching for b in following])
    for pair in wrong_m:
        assert (m2 == pair).all(axis=1).any()
    for pair in wrong_n:
        assert (n2 == pair).all(axis=1).any()


def test_perturb_identity_and_range():
    rng = np.random.default_rng(0)
    patch = np.zeros((1, 96, 96), np.uint8)
    patch[0, :, 60:] = 255  # a vertical edge right of the centre
    out = perturb(np.repeat(patch, 64, axis=0), rng)
    assert out.dtype == np.float32 and out.shape == (64, 96, 96) and 0 <= out.min() and out.max() <= 1
    # rotation of at most 22.5 degrees and zoom of at most 1.1 keep the centre dark, the right border bright
    assert (out[:, 48, 40] < 0.05).all() and (out[:, 48, 90] > 0.95).all()
    assert np.abs(out - patch / 255.0).max() > 0.5  # and they do perturb


@pytest.mark.parametrize("kind", ["single-image", "multi-view"])
def test_one_kind_of_scene_alone_gets_all_the_sampling_weight(tmp_path, kind):
    from train.sampling import HardestInBatchSampler

    write_scene(tmp_path / "a", kind, points=150, per_point=2, images=5, seed=0)
    write_scene(tmp_path / "b", kind, points=100, per_point=3, images=5, seed=1)
    store = PatchStore([tmp_path / "a", tmp_path / "b"], multiview_share=0.5)
    assert np.isfinite(store.match_weights).all() and store.match_weights.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(store.match_weights, 1 / len(store.matches))  # one kind: uniform over its pairs
    rng = np.random.default_rng(0)
    batch = HardestInBatchSampler(store, 32).batch(rng)
    np.testing.assert_array_equal(store.point_ids[batch.matching[:, 0]], store.point_ids[batch.matching[:, 1]])

    def describe(patches):
        return np.random.default_rng(len(patches)).normal(size=(len(patches), 8)).astype(np.float32)

    batches = MinedSampler(store, batches=5, pool=400).epoch(describe, rng)
    assert len(batches) == 5 and all(len(b.matching) == 16 and len(b.non_matching) == 48 for b in batches)


def test_store_refuses_scenes_without_matching_pairs(tmp_path):
    write_scene(tmp_path / "a", "single-image", points=20, per_point=1, images=2, seed=0)
    with pytest.raises(ValueError, match="no matching pairs"):
        PatchStore([tmp_path / "a"])


def test_other_cuts_give_each_patch_a_random_cut_of_its_own_keypoint(tmp_path):
    scene = write_scene(tmp_path / "mv", "multi-view", points=50, per_point=3, images=5, seed=0)
    write_scene(tmp_path / "si", "single-image", points=40, per_point=2, images=4, seed=1)
    # the same keypoints cut another way: here each patch's grey level plus 100
    write_ps(tmp_path / "mv-cut", PSScene(scene.patches + 100, scene.info, scene.matches))
    (tmp_path / "mv-cut" / "scene.json").write_text(json.dumps({"kind": "multi-view", "support": 9.0}))
    store = PatchStore([tmp_path / "si", tmp_path / "mv"], other_cuts=[tmp_path / "mv-cut"])
    index = np.r_[np.arange(80, 230), np.arange(10)]  # the multi-view scene's patches, then ten photo patches
    own = store.patches(index)
    np.testing.assert_array_equal(own, store.patches(index))  # no generator: always the scene's own cut
    mixed = store.patches(index, np.random.default_rng(0))
    shifted = mixed[:150, 0, 0] != own[:150, 0, 0]
    np.testing.assert_array_equal(mixed[:150][shifted], own[:150][shifted] + 100)  # the other cut, same keypoint
    assert 40 < shifted.sum() < 110  # either cut, about half each
    np.testing.assert_array_equal(mixed[150:], own[150:])  # a scene without other cuts reads its own


def test_an_other_cut_of_unknown_keypoints_is_refused(tmp_path):
    write_scene(tmp_path / "a", "multi-view", points=50, per_point=3, images=5, seed=0)
    write_scene(tmp_path / "b", "multi-view", points=50, per_point=3, images=5, seed=1)  # other positions
    with pytest.raises(ValueError, match="b: its keypoints .* none of the training scenes"):
        PatchStore([tmp_path / "a"], other_cuts=[tmp_path / "b"])


def test_scenes_without_other_cuts_draw_nothing_so_their_runs_keep_their_batches(store):
    rng = np.random.default_rng(1)
    before = rng.bit_generator.state
    np.testing.assert_array_equal(store.patches(np.arange(0, 1200, 7), rng), store.patches(np.arange(0, 1200, 7)))
    assert rng.bit_generator.state == before
