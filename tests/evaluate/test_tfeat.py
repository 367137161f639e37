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
