import pytest
import torch

from train.losses import (
    HYBRID_ALPHA,
    HYBRID_MARGIN,
    contrastive_loss,
    distillation_loss,
    hardest_negatives,
    pairwise_distance,
    second_order_regulariser,
    triplet_margin_loss,
)


def test_contrastive_loss_known_values():
    positive = torch.tensor([0.0, 1.0])
    negative = torch.tensor([0.5, 2.0, 3.0])  # margin 2: (1.5)^2, 0, 0
    assert torch.isclose(contrastive_loss(positive, negative), torch.tensor((0 + 1 + 2.25) / 5))


def test_hardest_negatives_respects_mask():
    a = torch.tensor([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0]])
    b = torch.tensor([[0.0, 0.1], [1.0, 0.1], [10.0, 0.1]])
    allowed = ~torch.eye(3, dtype=torch.bool)
    allowed[0, 1] = allowed[1, 0] = False  # e.g. the same 3D point
    d = hardest_negatives(a, b, allowed)
    assert d.shape == (9,)
    expected_ab = pairwise_distance(a, b)[[0, 1, 2], [2, 2, 1]]
    torch.testing.assert_close(d[:3], expected_ab)
    assert torch.all(d > 8)  # nothing closer is allowed


def test_negatives_carry_gradient():
    a = torch.randn(4, 8, requires_grad=True)
    b = torch.randn(4, 8)
    loss = contrastive_loss((a - b).norm(dim=1), hardest_negatives(a, b, ~torch.eye(4, dtype=torch.bool)))
    loss.backward()
    assert torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0


def test_triplet_margin_loss_takes_each_pairs_nearest_partner_and_leaves_out_pairs_without_one():
    positive = torch.tensor([0.2, 0.5, 0.1])
    inf = torch.inf
    # hardest_negatives' layout: the three kinds one after another, pair by pair within each kind
    negatives = torch.tensor([1.5, 2.0, inf, 1.7, 0.9, inf, 3.0, 1.1, inf])
    # nearest partners 1.5, 0.9 and none: terms max(0, 1 + 0.2 - 1.5) = 0 and 1 + 0.5 - 0.9 = 0.6
    assert torch.isclose(triplet_margin_loss(positive, negatives), torch.tensor(0.6 / 2))
    with pytest.raises(ValueError, match=r"\(3P,\) = \(9,\)"):
        triplet_margin_loss(positive, negatives[:6])


def test_hybrid_triplet_loss_by_hand_and_its_heavier_push_on_the_far_side():
    positive = torch.tensor([0.2, 0.5, 0.1], requires_grad=True)
    inf = torch.inf
    negatives = torch.tensor([1.5, 2.0, inf, 1.7, 0.9, inf, 3.0, 1.1, inf], requires_grad=True)
    # t(d) = d + d^2 at alpha 2: pair 0 gives 1.2 + 0.24 - 3.75 < 0, pair 1 gives 1.2 + 0.75 - 1.71 = 0.24
    loss = triplet_margin_loss(positive, negatives, HYBRID_MARGIN, HYBRID_ALPHA)
    assert torch.isclose(loss, torch.tensor(0.24 / 2))
    loss.backward()
    # HardNet's loss moves d and n alike (1/2 each here); the hybrid by 1 + 2d: 2 / 2 and 2.8 / 2
    assert positive.grad[1].item() == pytest.approx(1.0) and negatives.grad[4].item() == pytest.approx(-1.4)
    assert positive.grad[[0, 2]].abs().sum() == 0 and negatives.grad[[0, 1, 2, 3, 5, 6, 7, 8]].abs().sum() == 0


def test_second_order_term_by_hand_and_zero_for_a_rigid_copy():
    a = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
    allowed = ~torch.eye(3, dtype=torch.bool)
    moved = a @ torch.tensor([[0.0, -1.0], [1.0, 0.0]]) + torch.tensor([5.0, 5.0])  # rotated and shifted
    assert second_order_regulariser(a, moved, allowed).item() == pytest.approx(0.0, abs=1e-5)
    b = torch.tensor([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]])  # b_1 one unit further from b_0 and b_2
    # row 0: |a0-a1| - |b0-b1| = 1 - 2; row 1: that and |a1-a2| - |b1-b2| = sqrt(5) - sqrt(8); row 2: the latter
    d12 = 5**0.5 - 8**0.5
    rows = [1.0, (1 + d12**2) ** 0.5, abs(d12)]
    assert second_order_regulariser(a, b, allowed).item() == pytest.approx(sum(rows) / 3, rel=1e-5)


def test_second_order_term_counts_only_allowed_near_neighbours():
    a = torch.tensor([[0.0], [1.0], [10.0]])
    b = torch.tensor([[0.0], [1.0], [30.0]])  # only the far point moved
    allowed = ~torch.eye(3, dtype=torch.bool)
    assert second_order_regulariser(a, b, allowed, neighbours=1).item() == pytest.approx(20 / 3, rel=1e-5)
    allowed[2, :] = False  # the far pair may not pair with anyone: rows 0 and 1 see only each other
    allowed[:, 2] = False
    assert second_order_regulariser(a, b, allowed, neighbours=2).item() == pytest.approx(0.0, abs=1e-5)


def test_second_order_term_carries_gradient():
    a = torch.randn(16, 8, requires_grad=True)
    b = torch.randn(16, 8)
    second_order_regulariser(a, b, ~torch.eye(16, dtype=torch.bool)).backward()
    assert torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0


def test_chosen_distances_are_exact_with_bounded_gradients_for_close_large_rows():
    # rows of norm 6 (contrastive descriptors) 1e-3 apart, where |x|^2 + |y|^2 - 2xy cancels
    x = (6 * torch.nn.functional.normalize(torch.randn(32, 128), dim=1)).requires_grad_()
    y = x.detach() + 1e-3 * torch.nn.functional.normalize(torch.randn(32, 128), dim=1)
    allowed = torch.ones(32, 32, dtype=torch.bool)  # let every pair count, so each row chooses its twin
    chosen = hardest_negatives(x, y, allowed)[:32]
    torch.testing.assert_close(chosen, torch.full((32,), 1e-3), rtol=1e-3, atol=0)
    chosen.sum().backward()
    assert x.grad.norm(dim=1).max() < 1.01  # a distance's gradient is a unit vector


def test_pairwise_distance_agrees_with_the_difference_form_and_has_finite_gradient_at_zero():
    x = torch.nn.functional.normalize(torch.randn(64, 128), dim=1).requires_grad_()
    y = torch.cat([x.detach()[:8], torch.nn.functional.normalize(torch.randn(56, 128), dim=1)])  # 8 at distance 0
    d = pairwise_distance(x, y)
    torch.testing.assert_close(d, torch.cdist(x.detach(), y), atol=1e-3, rtol=1e-5)
    assert d.diagonal()[:8].max() < 1e-3
    d.sum().backward()
    assert torch.isfinite(x.grad).all()


def test_distillation_loss_is_the_mean_squared_distance_to_the_teachers_rows():
    student, teacher = torch.zeros(2, 4), torch.tensor([[1.0, 0, 0, 0], [0, 0, 3, 4]])
    assert distillation_loss(student, teacher).item() == pytest.approx((1 + 25) / 2)
    assert distillation_loss(teacher, teacher).item() == 0
    with pytest.raises(ValueError, match=r"one shape, got \(2, 4\) and \(4, 2\)"):
        distillation_loss(student, teacher.T)
