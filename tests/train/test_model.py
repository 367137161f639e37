import numpy as np
import pytest
import torch
import torch.nn.functional as F

from train.model import DESCRIPTOR_SIZE, VIEW_SIZE, MRDescNet, resample_matrix


def test_resample_matrix_matches_torch_antialiased_bilinear():
    x = torch.rand(3, 1, 96, 96)
    down = torch.from_numpy(resample_matrix(96, 64))
    want = F.interpolate(x, size=64, mode="bilinear", antialias=True, align_corners=False)
    torch.testing.assert_close(down @ x @ down.T, want, atol=1e-5, rtol=0)
    up = torch.from_numpy(resample_matrix(32, 64))
    crop = x[..., 32:64, 32:64]
    want = F.interpolate(crop, size=64, mode="bilinear", align_corners=False)
    torch.testing.assert_close(up @ crop @ up.T, want, atol=1e-5, rtol=0)
    np.testing.assert_allclose(resample_matrix(96, 64).sum(1), 1.0, rtol=1e-6)


def test_views_cover_whole_centre_and_fine_regions():
    net = MRDescNet()
    ramp = torch.arange(96.0)[None, None, None, :].expand(2, 1, 96, 96)  # value = column index
    whole, centre, fine = net.views(ramp).split(2)
    assert whole.shape == centre.shape == fine.shape == (2, 1, VIEW_SIZE, VIEW_SIZE)
    assert whole[0, 0, 0, 0] < 2 and whole[0, 0, 0, -1] > 93  # spans all 96 columns
    assert centre[0, 0, 0, 0] == 16 and centre[0, 0, 0, -1] == 79
    assert 31.9 < fine[0, 0, 0, 0] < 32.5 and 62.5 < fine[0, 0, 0, -1] < 63.1


def test_forward_shape_dtype_and_intensity_invariance():
    net = MRDescNet().eval()
    x = torch.rand(5, 1, 96, 96)
    with torch.no_grad():
        y = net(x)
        assert y.shape == (5, DESCRIPTOR_SIZE) and y.dtype == torch.float32
        torch.testing.assert_close(net(3 * x + 0.5), y, atol=1e-4, rtol=1e-4)
        assert torch.isfinite(net(torch.zeros(1, 1, 96, 96))).all()  # flat patch: no division by zero


def test_banks_share_weights_and_head_sees_4096_features():
    net = MRDescNet()
    assert net.fc.in_features == 64 * 8 * 8
    convs = [m for m in net.bank if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 3 and convs[0].in_channels == 1
    assert [m.out_channels for m in net.head if isinstance(m, torch.nn.Conv2d)] == [128, 64]


@pytest.mark.parametrize("shape", [(2, 96, 96), (2, 3, 96, 96), (2, 1, 64, 64)])
def test_forward_rejects_bad_shapes(shape):
    with pytest.raises(ValueError, match="patches must be"):
        MRDescNet()(torch.zeros(shape))


def test_unit_length_descriptors_and_their_architecture_round_trip():
    from train.model import Architecture, from_architecture

    spec = Architecture(unit_length=True)
    assert spec.to_dict()["unit_length"] is True and from_architecture(spec.to_dict()).spec == spec
    assert Architecture().unit_length is False  # the shipped network's
    with pytest.raises(ValueError, match="unit_length must be true or false"):
        Architecture(unit_length="false")
    net = from_architecture(spec.to_dict()).eval()
    with torch.no_grad():
        norms = net(torch.rand(5, 1, 96, 96) * 255).norm(dim=1)
        plain = MRDescNet().eval()(torch.rand(5, 1, 96, 96) * 255).norm(dim=1)
    torch.testing.assert_close(norms, torch.ones(5))
    assert not torch.allclose(plain, torch.ones(5), atol=0.05)  # only the option makes them unit length


def test_small_views_are_the_same_regions_at_32_pixels():
    from train.model import Architecture

    net = MRDescNet(Architecture(view_size=32, first_conv=(3, 1)))
    ramp = torch.arange(96.0)[None, None, None, :].expand(2, 1, 96, 96)  # value = column index
    whole, centre, fine = net.views(ramp).split(2)
    assert whole.shape == centre.shape == fine.shape == (2, 1, 32, 32)
    assert whole[0, 0, 0, 0] < 2 and whole[0, 0, 0, -1] > 93  # all 96 columns, a third of the pixels
    assert 16 < centre[0, 0, 0, 0] < 17.5 and 78 < centre[0, 0, 0, -1] < 79  # the centre 64, halved
    torch.testing.assert_close(fine, ramp[:, :, 32:64, 32:64])  # the centre 32 as it is
    assert net.fc.in_features == 64 * 8 * 8  # 32 x 32 from the first conv, pooled twice, as the default's
    with torch.no_grad():
        assert net.eval()(torch.rand(3, 1, 96, 96)).shape == (3, DESCRIPTOR_SIZE)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"first_conv": (4, 1)}, "first_conv must be an odd kernel"),
        ({"first_conv": (3, 3)}, "first_conv must be an odd kernel"),
        ({"view_size": 30}, "view_size must be 8 to 96 and a multiple of 8"),
        ({"view_size": 36, "first_conv": (3, 1)}, None),
        ({"view_size": 128}, "view_size must be 8 to 96"),
        ({"view_size": 32.0}, "view_size must be a whole number"),
        ({"view_size": True}, "view_size must be a whole number"),
        ({"first_conv": (3,)}, "first_conv must be 2 whole numbers"),
        ({"first_conv": (3.7, 1)}, "first_conv must be 2 whole numbers"),
        ({"first_conv": (3, True)}, "first_conv must be 2 whole numbers"),
        ({"first_conv": 3}, "first_conv must be 2 whole numbers"),
    ],
)
def test_view_size_and_first_conv_are_checked(change, message):
    from train.model import Architecture, from_architecture

    if message is None:
        spec = Architecture(**change)
        assert from_architecture(spec.to_dict()).spec == spec and spec.feature_side == 9
    else:
        with pytest.raises(ValueError, match=message):
            Architecture(**change)


def test_checkpoints_without_the_view_options_get_the_shipped_views():
    from train.model import Architecture, from_architecture

    recorded = {k: v for k, v in Architecture().to_dict().items() if k not in ("view_size", "first_conv")}
    assert from_architecture(recorded).spec == Architecture()
