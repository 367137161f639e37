import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from train.evaluate.pairs import read_brown, read_ps_pairs
from train.metrics import fpr_at_recall, pair_distances, roc_curve


def test_fpr95_of_a_hand_made_score_list():
    # 20 matching pairs at distances 0..19, 10 non-matching at 0.5, 2.5, ..., 18.5.
    distances = np.r_[np.arange(20.0), np.arange(10) * 2 + 0.5]
    matching = np.r_[np.ones(20, bool), np.zeros(10, bool)]
    # 95% recall = 19 matching pairs accepted: threshold 18, which lets 9 of the 10 non-matching through.
    assert fpr_at_recall(distances, matching) == pytest.approx(0.9)
    assert fpr_at_recall(distances, matching, recall=0.5) == pytest.approx(0.5)  # threshold 9: 0.5..8.5


def test_fpr95_perfect_separation_and_roc_ends():
    distances = np.r_[np.zeros(5), np.ones(5)]
    matching = np.r_[np.ones(5, bool), np.zeros(5, bool)]
    assert fpr_at_recall(distances, matching) == 0.0
    fpr, tpr = roc_curve(distances, matching)
    assert fpr[-1] == tpr[-1] == 1.0 and np.all(np.diff(tpr) >= 0)
    with pytest.raises(ValueError):
        roc_curve(distances, np.ones(10, bool))


def test_read_brown_layout(tmp_path):
    rng = np.random.default_rng(0)
    n = 300  # two sheets, the second partly filled
    patches = rng.integers(0, 255, (n, 64, 64), dtype=np.uint8)
    for s in range(2):
        sheet = np.zeros((16 * 64, 16 * 64), np.uint8)
        for k in range(256):
            if s * 256 + k < n:
                r, c = divmod(k, 16)
                sheet[r * 64 : (r + 1) * 64, c * 64 : (c + 1) * 64] = patches[s * 256 + k]
        cv2.imwrite(str(tmp_path / f"patches{s:04d}.bmp"), sheet)
    point_ids = np.arange(n) // 3
    np.savetxt(tmp_path / "info.txt", np.c_[point_ids, np.zeros(n, int)], fmt="%d")
    rows = [(0, 0, 0, 1, 0, 0, 0), (5, 1, 0, 299, 99, 0, 0), (297, 99, 0, 299, 99, 0, 0)]
    np.savetxt(tmp_path / "m50_3_3_0.txt", rows, fmt="%d")
    data = read_brown(tmp_path, "m50_3_3_0.txt")
    np.testing.assert_array_equal(data.patches, patches)
    np.testing.assert_array_equal(data.point_ids, point_ids)
    np.testing.assert_array_equal(data.pairs, [[0, 1], [5, 299], [297, 299]])
    np.testing.assert_array_equal(data.matching, [True, False, True])
    np.testing.assert_allclose(pair_distances(np.eye(300)[:, :4], np.array([[0, 1], [5, 6]])), [np.sqrt(2), 0])


def test_pairs_cli_on_generated_phototour(tmp_path, capsys):
    from skimage import data as skdata

    from tests.helpers import train_command

    gray = cv2.cvtColor(skdata.astronaut(), cv2.COLOR_RGB2GRAY)
    rng = np.random.default_rng(1)
    centres = rng.uniform(80, 430, (40, 2))
    patches = []
    for x, y in centres:  # two views per point: the crop and a slightly rotated, brighter crop
        for angle, gain in ((0, 1.0), (6, 1.2)):
            A = cv2.getRotationMatrix2D((float(x), float(y)), angle, 1.0)
            A[:, 2] += (32 - x, 32 - y)
            patches.append(np.clip(cv2.warpAffine(gray, A, (64, 64)) * gain, 0, 255).astype(np.uint8))
    sheet = np.zeros((1024, 1024), np.uint8)
    for k, patch in enumerate(patches):
        r, c = divmod(k, 16)
        sheet[r * 64 : (r + 1) * 64, c * 64 : (c + 1) * 64] = patch
    cv2.imwrite(str(tmp_path / "patches0000.bmp"), sheet)
    np.savetxt(tmp_path / "info.txt", np.c_[np.arange(80) // 2, np.zeros(80, int)], fmt="%d")
    rows = [(2 * i, i, 0, 2 * i + 1, i, 0, 0) for i in range(40)] + [
        (2 * i, i, 0, 2 * ((i + 7) % 40) + 1, (i + 7) % 40, 0, 0) for i in range(40)
    ]
    np.savetxt(tmp_path / "m50_80_80_0.txt", rows, fmt="%d")
    train_command(
        [
            "evaluate",
            "pairs",
            str(tmp_path),
            "--pairs",
            "m50_80_80_0.txt",
            "--descriptors",
            "mrdesc",
            "sift",
            "--out",
            str(tmp_path / "o"),
        ]
    )
    import json

    fpr95 = json.loads((tmp_path / "o" / "results.json").read_text())["fpr95"]
    assert fpr95["mrdesc"] < 0.5 and fpr95["sift"] < 0.5  # both separate easy pairs far better than chance
    assert (tmp_path / "o" / "roc.png").stat().st_size > 1000
    assert "| mrdesc |" in capsys.readouterr().out


@given(
    st.lists(st.tuples(st.integers(0, 1000), st.booleans()), min_size=2, max_size=200).filter(
        lambda rows: 0 < sum(m for _, m in rows) < len(rows)
    )
)
def test_fpr95_is_a_rate_and_ignores_monotonic_rescaling(rows):
    distances = np.array([d for d, _ in rows], np.float64)  # integers: the rescaling below is exact
    matching = np.array([m for _, m in rows])
    fpr = fpr_at_recall(distances, matching)
    assert 0.0 <= fpr <= 1.0
    assert fpr_at_recall(3 * distances + 7, matching) == fpr


def _ps_scene(folder, patches: np.ndarray, flip_labels: bool = False) -> None:
    """A PS scene of ``patches`` in pairs (2i, 2i + 1) of one point, with as many non-matching test pairs."""
    from train.data.ps import PSScene, write_ps

    count = len(patches) // 2
    info = np.c_[np.arange(2 * count) // 2, np.zeros((2 * count, 5))]
    matches = np.c_[2 * np.arange(count), 2 * np.arange(count) + 1]
    negatives = np.c_[2 * np.arange(count), 2 * ((np.arange(count) + 3) % count) + 1]
    test_pairs = np.r_[np.c_[matches, np.ones(count, int)], np.c_[negatives, np.zeros(count, int)]]
    if flip_labels:
        test_pairs[:, 2] = 1 - test_pairs[:, 2]
    write_ps(folder, PSScene(patches, info, matches, test_pairs))


def test_pairs_cli_scores_two_cuts_side_by_side(tmp_path, capsys):
    import json

    from skimage import data as skdata

    from cvmrdesc.patches import PatchSampler, keypoint_geometry, to_gray_float
    from tests.helpers import train_command
    from train.data.ps import to_uint8
    from train.evaluate.descriptors import make_patches

    gray = cv2.cvtColor(skdata.astronaut(), cv2.COLOR_RGB2GRAY)
    geometry = np.repeat(keypoint_geometry(cv2.SIFT_create(40).detect(gray, None))[:40], 2, axis=0)
    geometry[1::2, 3] += 25  # each point's second view turned, so that some pairs are hard
    cuts = {cap: to_uint8(PatchSampler(to_gray_float(gray), 9, max_anisotropy=cap)(geometry)) for cap in (3, 1)}
    _ps_scene(tmp_path / "affine", cuts[3])
    _ps_scene(tmp_path / "square", cuts[1])
    out = tmp_path / "o"
    train_command(
        ["evaluate", "pairs", str(tmp_path / "affine"), "--other-cut", str(tmp_path / "square")]
        + ["--descriptors", "mrdesc", "--out", str(out)]
    )
    report = json.loads((out / "results.json").read_text())
    assert set(report["fpr95"]) == {"mrdesc", "mrdesc+square"} and report["other_cut"] == str(tmp_path / "square")
    # the same figure from the two cuts' descriptors put side by side here
    describe, scene = make_patches("mrdesc"), read_ps_pairs(tmp_path / "affine")
    both = np.concatenate([describe(cuts[3]), describe(cuts[1])], axis=1) / np.sqrt(2)
    expected = fpr_at_recall(pair_distances(both, scene.pairs), scene.matching)
    assert report["fpr95"]["mrdesc+square"] == pytest.approx(expected, abs=1e-6)
    assert "| mrdesc+square |" in capsys.readouterr().out
    _ps_scene(tmp_path / "other", cuts[1], flip_labels=True)  # not a recut of the scene
    for argv in (["--other-cut", str(tmp_path / "other")], ["--other-cut", str(tmp_path / "missing")]):
        with pytest.raises(SystemExit):
            train_command(["evaluate", "pairs", str(tmp_path / "affine"), *argv])
        assert "--other-cut" in capsys.readouterr().err
