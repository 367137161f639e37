import json

import numpy as np
import pytest
from skimage import data as skdata

from cvmrdesc.patches import PatchSampler, to_gray_float
from tests.helpers import train_command
from train.data.ps import PSScene, read_ps, write_ps
from train.evaluate.pairs import read_ps_pairs


def small_scene(n_points: int = 30) -> PSScene:
    """Two patches per point, cut from two brightness versions of a photo at nearby scales."""
    gray = to_gray_float(np.ascontiguousarray(skdata.camera()))
    rng = np.random.default_rng(0)
    xy = rng.uniform(100, 400, (n_points, 2))
    rows, patches = [], []
    for image_id, (gain, scale) in enumerate(((1.0, 4.0), (0.8, 4.3))):
        geometry = np.c_[xy, np.full(n_points, scale), np.zeros(n_points)]
        patches.append((np.clip(PatchSampler(gray, 9.0)(geometry) * gain, 0, 1) * 255).astype(np.uint8))
        rows.append(np.c_[np.arange(n_points), np.full(n_points, image_id), geometry])
    info = np.concatenate(rows)
    matching = np.c_[np.arange(n_points), np.arange(n_points) + n_points]
    non_matching = np.c_[np.arange(n_points), (np.arange(n_points) + 5) % n_points + n_points]
    test = np.r_[np.c_[matching, np.ones(n_points, int)], np.c_[non_matching, np.zeros(n_points, int)]]
    return PSScene(np.concatenate(patches), info, matching, test)


def test_ps_round_trip_is_memory_mapped(tmp_path):
    scene = small_scene()
    write_ps(tmp_path / "s", scene)
    back = read_ps(tmp_path / "s")
    assert isinstance(back.patches, np.memmap) and back.patches.shape == (60, 96, 96)
    np.testing.assert_array_equal(back.patches, scene.patches)
    np.testing.assert_allclose(back.info, scene.info, atol=1e-3)
    np.testing.assert_array_equal(back.matches, scene.matches)
    np.testing.assert_array_equal(back.test_pairs, scene.test_pairs)
    np.testing.assert_array_equal(back.point_ids, np.r_[np.arange(30), np.arange(30)])
    pairs = read_ps_pairs(tmp_path / "s")
    assert pairs.matching.sum() == 30 and len(pairs.pairs) == 60


def test_ps_rejects_inconsistent_scene(tmp_path):
    scene = small_scene()
    with pytest.raises(ValueError):
        write_ps(tmp_path, PSScene(scene.patches.astype(np.float32), scene.info, scene.matches))
    with pytest.raises(FileNotFoundError):
        read_ps(tmp_path / "missing")


def test_pairs_cli_on_a_ps_scene(tmp_path):
    write_ps(tmp_path / "s", small_scene())
    train_command(
        ["evaluate", "pairs", str(tmp_path / "s"), "--descriptors", "mrdesc", "sift", "--out", str(tmp_path / "o")]
    )
    fpr95 = json.loads((tmp_path / "o" / "results.json").read_text())["fpr95"]
    assert fpr95["mrdesc"] < 0.5 and fpr95["sift"] < 0.5


def test_evaluation_refuses_an_existing_output_without_overwrite(tmp_path, capsys):
    write_ps(tmp_path / "s", small_scene())
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "results.json").write_text("earlier results")
    command = ["evaluate", "pairs", str(tmp_path / "s"), "--descriptors", "sift", "--out", str(tmp_path / "o")]
    with pytest.raises(SystemExit) as exit_info:
        train_command(command)
    assert exit_info.value.code == 2 and "--overwrite" in capsys.readouterr().err
    assert (tmp_path / "o" / "results.json").read_text() == "earlier results"
    train_command([*command, "--overwrite"])
    assert "sift" in json.loads((tmp_path / "o" / "results.json").read_text())["fpr95"]


@pytest.mark.parametrize(
    "file, content, says",
    [
        ("test_pairs.txt", "0 1 1\n5 250 0\n", "patch index 250"),
        ("test_pairs.txt", "0 1 2\n", "labels"),
        ("matches.txt", "0 60\n", "patch index 60"),
        ("info.txt", "1 0 10 10 4 0\n", "1 info rows"),
        ("info.txt", "1 0 10\n", "columns"),
    ],
)
def test_read_ps_names_the_file_that_disagrees_with_the_patches(tmp_path, file, content, says):
    write_ps(tmp_path / "s", small_scene())  # 60 patches
    (tmp_path / "s" / file).write_text(content)
    with pytest.raises(ValueError, match=says) as error:
        read_ps(tmp_path / "s")
    assert file in str(error.value)


def test_pairs_cli_refuses_a_scene_with_stale_test_pairs(tmp_path, capsys):
    scene = small_scene()
    write_ps(tmp_path / "s", scene)
    # test pairs left from an earlier, larger scene in the same folder
    np.savetxt(tmp_path / "s" / "test_pairs.txt", np.c_[np.arange(40), np.arange(40) + 100, np.ones(40, int)], fmt="%d")
    with pytest.raises(SystemExit) as exit_info:
        train_command(["evaluate", "pairs", str(tmp_path / "s"), "--descriptors", "sift"])
    assert exit_info.value.code == 2 and "test_pairs.txt" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        train_command(["evaluate", "pairs", str(tmp_path / "missing"), "--descriptors", "sift"])
    assert exit_info.value.code == 2 and "missing" in capsys.readouterr().err
