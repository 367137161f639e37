import pytest
import torch

from train.evaluate.tfeat import TFeat


@pytest.mark.parametrize("hard", [False, True])
def test_tfeat_layouts_round_trip(tmp_path, hard):
    model = TFeat(hard).eval()
    path = tmp_path / "w.pth"
    torch.save({"state_dict": model.state_dict()} if hard else model.state_dict(), path)
    loaded = TFeat.load(path)
    assert loaded.hard == hard
    x = torch.rand(3, 1, 32, 32)
    with torch.no_grad():
        y = loaded(x)
        torch.testing.assert_close(y, model(x))
    assert y.shape == (3, 128)
    if hard:
        torch.testing.assert_close(y.norm(dim=1), torch.ones(3))


def test_tfeat_rejects_wrong_patch_size():
    with pytest.raises(ValueError, match="32, 32"):
        TFeat()(torch.zeros(1, 1, 64, 64))


def test_crafted_weights_file_is_refused_and_not_run(tmp_path):
    from tests.helpers import crafted_torch_file
    from train.checkpoint import CheckpointError

    marker = tmp_path / "marker"
    path = crafted_torch_file(tmp_path / "hardtfeat.pth", marker, "state_dict", epoch=3)
    with pytest.raises(CheckpointError, match="hardtfeat.pth"):
        TFeat.load(path)
    assert not marker.exists()
    # and through the registry the evaluation tools use
    from train.evaluate.descriptors import make

    with pytest.raises(CheckpointError, match="hardtfeat.pth"):
        make("hardtfeat", weights_dir=str(tmp_path))
    assert not marker.exists()


def test_tfeat_load_names_a_file_without_tfeat_weights(tmp_path):
    from train.checkpoint import CheckpointError

    torch.save({"other": torch.zeros(2)}, tmp_path / "w.pth")
    with pytest.raises(CheckpointError, match="w.pth"):
        TFeat.load(tmp_path / "w.pth")
    (tmp_path / "junk.pth").write_text("not a torch file")
    with pytest.raises(CheckpointError, match="junk.pth"):
        TFeat.load(tmp_path / "junk.pth")


@pytest.mark.parametrize("name", ["tfeat", "hardtfeat"])
def test_affine_tfeat_reads_the_regions_mrdesc_reads_in_the_run(tmp_path, name):
    import cv2
    import numpy as np
    from skimage import data

    from cvmrdesc import MRDescExtractor
    from train.evaluate.descriptors import WEIGHTS, make

    hard = name == "hardtfeat"
    weights = TFeat(hard).state_dict()
    torch.save({"state_dict": weights} if hard else weights, tmp_path / WEIGHTS[name])
    image = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2GRAY)
    tilted = cv2.resize(image, (512, 256), interpolation=cv2.INTER_AREA)  # squashed 2:1: anisotropic regions
    keypoints = cv2.SIFT_create(200).detect(tilted, None)
    square = make(name, weights_dir=str(tmp_path))
    affine = make(f"{name}-affine", weights_dir=str(tmp_path))
    mrdesc = MRDescExtractor.create()
    assert (affine.max_anisotropy, affine.shape_iterations) == (mrdesc.max_anisotropy, mrdesc.shape_iterations)
    assert mrdesc.max_anisotropy > 1 and square.max_anisotropy == 1.0
    apart = np.linalg.norm(square(tilted, keypoints) - affine(tilted, keypoints), axis=1)
    assert np.median(apart) > 0.1 * np.median(np.linalg.norm(square(tilted, keypoints), axis=1))  # other regions
    # the run's own region options reach the baseline as they reach mrdesc
    capped = make(f"{name}-affine", weights_dir=str(tmp_path), max_anisotropy=2.0, shape_iterations=2)
    assert (capped.max_anisotropy, capped.shape_iterations) == (2.0, 2)


def test_vgg_uses_the_window_opencv_gives_for_sift_keypoints():
    import cv2
    import numpy as np
    from skimage import data

    from train.evaluate.descriptors import make

    image = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2GRAY)
    keypoints = cv2.SIFT_create(100).detect(image, None)
    described = make("vgg")(image, keypoints)
    _, expected = cv2.xfeatures2d.VGG_create(scale_factor=6.75).compute(image, keypoints)
    _, default_window = cv2.xfeatures2d.VGG_create().compute(image, keypoints)
    assert np.array_equal(described, expected) and not np.array_equal(described, default_window)


def test_tfeat_in_onnxruntime_describes_as_in_torch(tmp_path):
    import cv2
    from skimage import data

    from train.evaluate.descriptors import make
    from train.evaluate.tfeat_onnx import OnnxTFeat

    torch.manual_seed(0)
    torch.save(TFeat().state_dict(), tmp_path / "tfeat-liberty.params")
    image = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2GRAY)
    keypoints = cv2.SIFT_create(300).detect(image, None)
    in_torch = make("tfeat", weights_dir=str(tmp_path))
    expected = in_torch(image, keypoints)
    described = OnnxTFeat(in_torch, threads=1)(image, keypoints)
    assert described.shape == expected.shape == (len(keypoints), 128)
    torch.testing.assert_close(torch.from_numpy(described), torch.from_numpy(expected), atol=1e-5, rtol=0)
