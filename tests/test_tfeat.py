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
